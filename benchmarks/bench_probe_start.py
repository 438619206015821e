"""What a probe trip's start time does to the queues: up-sampled probes, three ways.

On a twin built by ``trajcal twin``, the probe trips of all its days, each on its true
route, are up-sampled to one weekday (every probe repeated 1/(penetration × days) times,
stochastically rounded) and simulated with the twin's true supply parameters:

* ``scheduled``: each copy departs at the trip's scheduled departure;
* ``insertion``: at SUMO's insertion time instead — where the twin's probe trips start: it
  records a trip from the moment the vehicle enters the network, after any wait for room
  on its first edge (SUMO's depart delay);
* ``scheduled_jitter``: scheduled, moved by up to ± ``--jitter-s`` (the method's default).

Each demand is drawn ``--draws`` times. Against a true day, the mean travel time (SUMO's
duration) of all trips per time-of-day interval shows how much queue each demand forms. Run::

    .venv/bin/trajcal twin --out demo/twin --preset demo
    .venv/bin/python benchmarks/bench_probe_start.py --twin demo/twin

Writes ``benchmarks/results/probe_start.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration.simulation import run_simulation  # noqa: E402

HOUR_S = 3600.0
BOUNDS_H = [0, 7, 10, 15, 19, 22, 24]
LABELS = ["0-7h", "7-10h", "10-15h", "15-19h", "19-22h", "22-24h"]


def mean_by_interval(trips: pd.DataFrame, scheduled_s: pd.Series) -> dict[str, float]:
    """Return the mean travel time of the arrived trips per interval of their scheduled departure."""
    interval = pd.cut(scheduled_s / HOUR_S, BOUNDS_H, right=False, labels=LABELS)
    arrived = trips["arrived"].to_numpy(bool)
    means = trips.loc[arrived, "travel_time_s"].groupby(interval[arrived], observed=True).mean()
    return {label: round(float(means.get(label, np.nan)), 2) for label in LABELS}


def write_routes(path: Path, depart_s: np.ndarray, edges: pd.Series) -> Path:
    order = np.argsort(depart_s, kind="stable")
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>"]
    for i in order:
        lines.append(f'    <vehicle id="x{i}" depart="{depart_s[i]:.2f}"><route edges="{" ".join(edges.iloc[i])}"/>'
                     "</vehicle>")
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--twin", type=Path, required=True, help="a twin built by `trajcal twin`")
    parser.add_argument("--seed", type=int, default=21, help="SUMO seed of every run")
    parser.add_argument("--jitter-s", type=float, default=300.0)
    parser.add_argument("--draws", type=int, default=3, help="up-sampling draws of each demand")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results" / "probe_start.json")
    args = parser.parse_args()

    twin = args.twin
    truth_parameters = json.loads((twin / "truth" / "parameters.json").read_text())
    parameters, spec = truth_parameters["true_parameters"], truth_parameters["spec"]
    net = twin / "input" / "network.net.xml"
    truth = pd.read_parquet(twin / "truth" / "trips.parquet")
    probes = truth[truth["is_probe"] & (truth["abnormal"] == "")].reset_index(drop=True)
    n_days = int(truth["day"].nunique())
    factor = 1.0 / (spec["penetration_rate"] * n_days)
    route_of = pd.read_parquet(twin / "input" / "trips.parquet").set_index("trip_id")["edges"]
    results: dict[str, dict] = {"scheduled": {}, "insertion": {}, "scheduled_jitter": {}}
    with tempfile.TemporaryDirectory(prefix="bench-probe-start-") as tmp:
        for draw in range(args.draws):  # each draw its own stochastic rounding and jitter
            rng = np.random.default_rng(draw)
            copies = np.floor(factor).astype(int) + (rng.random(len(probes)) < factor % 1)
            sample = probes.loc[probes.index.repeat(copies)].reset_index(drop=True)
            edges = sample["trip_id"].map(route_of)  # the true route, as the twin's input holds it
            scheduled = sample["scheduled_depart_s"].to_numpy(float)
            demands = {
                "scheduled": scheduled,
                "insertion": sample["depart_s"].to_numpy(float),
                "scheduled_jitter": np.clip(scheduled + rng.uniform(-args.jitter_s, args.jitter_s, len(sample)),
                                            0, None),
            }
            for name, depart in demands.items():
                routes = write_routes(Path(tmp) / f"{name}.rou.xml", depart, edges)
                sim = run_simulation(net, [routes], parameters=parameters, seed=args.seed, record_routes=False)
                trips = sim.trips.assign(vid=sim.trips["vehicle_id"].str[1:].astype(int)).sort_values("vid")
                means = mean_by_interval(trips.reset_index(drop=True), pd.Series(depart[trips["vid"].to_numpy()]))
                results[name][f"draw {draw}"] = {"vehicles": int(len(trips)), "throughput": sim.throughput,
                                                 "mean_travel_time_s": means}
                print(f"[bench-probe-start] draw {draw}, {name}: {means}", flush=True)
        day0 = truth[truth["day"] == 0].reset_index(drop=True)
        sim = run_simulation(net, [twin / "truth" / "routes" / "day0.rou.xml"], parameters=parameters,
                             seed=args.seed, record_routes=False)
        by_id = sim.trips.set_index("vehicle_id")
        day_trips = by_id.reindex(day0["vehicle_id"]).reset_index()
        day_trips["arrived"] = day_trips["arrived"].eq(True)
        results["true_day0"] = {"vehicles": int(len(day0)), "throughput": sim.throughput,
                                "mean_travel_time_s": mean_by_interval(day_trips, day0["scheduled_depart_s"])}
        print(f"[bench-probe-start] true day 0: {results['true_day0']['mean_travel_time_s']}", flush=True)
    document = {
        "benchmark": "probe_start",
        "command": " ".join(["python benchmarks/bench_probe_start.py", "--twin", str(twin)]
                            + ([f"--seed {args.seed}"] if args.seed != 21 else [])),
        "twin": {"root": str(twin), "n_days": n_days, "probe_trips": int(len(probes)),
                 "upsampling_factor": factor},
        "sumo_seed": args.seed, "jitter_s": args.jitter_s, "demands": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(document, indent=2) + "\n")
    print(f"[bench-probe-start] wrote {args.output}")


if __name__ == "__main__":
    main()
