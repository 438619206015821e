"""One SUMO evaluation at the paper's city size: wall time and peak memory, with and without rerouting.

On the city ``benchmarks/scale_city.py`` builds (3,024 edges, 280,000 trips a day), one
evaluation as SPSA makes it (``supply.evaluate_parameters``: a full-weekday SUMO meso run
of the day's demand, its trip table read back and the travel-time loss against that
day's probe trips), run one at a time:

* ``without_rerouting``: SUMO's defaults (no rerouting device), the start of a calibration;
* ``with_rerouting``: 30 % of the vehicles rerouting on entering and every 300 s en route
  (the twin's truth), which the screening keeps where rerouting matters.

Then, with ``--levers``, the cheapest speed levers of the rerouting run side by side with
a repeat of the plain rerouting run (same demand, same seed; SUMO's own wall and CPU time
and the evaluation's): two routing threads, and the edge-speed adaptation every 10 s instead
of every second (an evaluation already writes only the tripinfo and statistics it reads).

The demand is the truth's day 0 route file (the city's 280,000 trips, 8 % trucks), the
same number of vehicles as the calibration's estimated demand; the probes are that day's.

Run (one SUMO at a time, niced; tens of minutes on a shared machine)::

    nice -n 10 .venv/bin/python benchmarks/bench_scale_sumo.py --city /tmp/trajcal-scale/city
    nice -n 10 .venv/bin/python benchmarks/bench_scale_sumo.py --city /tmp/trajcal-scale/city --levers

Merges ``sumo_eval_s`` {with_rerouting, without_rerouting}, ``peak_rss_mb`` and the runs'
details into ``benchmarks/results/scale_end_to_end.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from scale_city import RESULTS, merge_results  # noqa: E402

from calibration import supply  # noqa: E402
from calibration.simulation import run_simulation, sumo_version  # noqa: E402

REROUTING = {"rerouting_probability": 0.3, "rerouting_period": 300.0}
# Each lever: SUMO options added to the rerouting run.
LEVERS: dict[str, list[str]] = {
    "routing_threads_2": ["--device.rerouting.threads", "2"],
    "adaptation_interval_10s": ["--device.rerouting.adaptation-interval", "10"],
}
# Output volume is no lever left here: an evaluation already writes only its tripinfo and
# statistics (``record_routes=False``: no vehroutes), both of which it reads.


def city_inputs(city: Path) -> tuple[Path, Path, pd.DataFrame]:
    """Return the city's network, day 0's route file and day 0's tagged probe trips (O_k)."""
    net_file = city / "input" / "network.net.xml"
    route_file = city / "truth" / "routes" / "day0.rou.xml"
    for path in (net_file, route_file, city / "input" / "trips.parquet"):
        if not path.exists():
            msg = f"{path} is missing: build the city first (benchmarks/scale_city.py --out {city})."
            raise SystemExit(msg)
    trips = pd.read_parquet(city / "input" / "trips.parquet")
    day0 = trips[pd.to_datetime(trips["date"]) == pd.to_datetime(trips["date"]).min()]
    return net_file, route_file, supply.observed_travel_times(day0)


def evaluation(values: dict, net_file: Path, route_file: Path, observed: pd.DataFrame, *, seed: int,
               timeout_s: float) -> dict[str, Any]:
    """Return the figures of one SPSA-style evaluation (SUMO run, read-back and loss)."""
    start = time.perf_counter()
    result = supply.evaluate_parameters(values, net_file=net_file, route_files=[route_file], observed=observed,
                                        seed=seed, timeout_s=timeout_s)
    return {"eval_s": time.perf_counter() - start, "loss_s2": result.loss} | {
        k: result.info.get(k) for k in ("wall_time_s", "gridlocked", "n_compared", "throughput")
    } | _last_sumo_usage()


_usage: list[Any] = []


def _last_sumo_usage() -> dict[str, float]:
    usage = _usage[-1]
    return {"sumo_wall_s": usage.wall_s, "sumo_cpu_s": usage.cpu_s, "peak_rss_mb": usage.peak_rss_mb}


def lever_run(options: list[str], net_file: Path, route_file: Path, observed: pd.DataFrame, *, seed: int,
              timeout_s: float) -> dict[str, Any]:
    """Return the figures of a rerouting run with extra SUMO options (SUMO, read-back and loss)."""
    start = time.perf_counter()
    sim = run_simulation(net_file, [route_file], parameters=REROUTING, seed=seed, timeout_s=timeout_s,
                         record_routes=False, max_teleports=supply.MAX_TELEPORTS, extra_options=options)
    loss = supply.travel_time_loss(sim, observed)
    return {"eval_s": time.perf_counter() - start, "loss_s2": loss.loss_s2, "options": options,
            "throughput": sim.throughput, "teleports": sim.summary.get("teleports")} | _last_sumo_usage()


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the evaluations one at a time and merge their figures into the results."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", type=Path, default=Path("/tmp/trajcal-scale/city"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout-s", type=float, default=7200.0)
    parser.add_argument("--levers", action="store_true", help="also the speed levers beside a repeat")
    parser.add_argument("--skip-plain", action="store_true", help="only the levers (the two plain runs done)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    from calibration import profiling

    profiling.add_child_listener(_usage.append)
    net_file, route_file, observed = city_inputs(args.city.resolve())
    common = {"seed": args.seed, "timeout_s": args.timeout_s}
    figures: dict[str, Any] = {}
    if not args.skip_plain:
        runs = {}
        for name, values in (("without_rerouting", {}), ("with_rerouting", REROUTING)):
            print(f"{name}: running ...", flush=True)
            runs[name] = evaluation(values, net_file, route_file, observed, **common)
            print(f"  {name}: {runs[name]}", flush=True)
        figures |= {
            "sumo_eval_s": {name: run["eval_s"] for name, run in runs.items()},
            "peak_rss_mb": max(run["peak_rss_mb"] for run in runs.values()),
            "sumo_eval": {
                "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "command": "nice -n 10 .venv/bin/python benchmarks/bench_scale_sumo.py "
                           + " ".join(argv or sys.argv[1:]),
                "what": "one evaluation as SPSA makes it (supply.evaluate_parameters) of the truth's day 0 "
                        "(all its trips), one SUMO at a time; peak_rss_mb is that SUMO process's (os.wait4)",
                "sumo_version": sumo_version(), "load_average_at_end": os.getloadavg(),
                "rerouting": REROUTING, "runs": runs,
                "rerouting_cost_ratio": runs["with_rerouting"]["eval_s"] / runs["without_rerouting"]["eval_s"],
            },
        }
    if args.levers:
        levers = {"reference": lever_run([], net_file, route_file, observed, **common)}
        print(f"  reference: {levers['reference']}", flush=True)
        for name, options in LEVERS.items():
            levers[name] = lever_run(options, net_file, route_file, observed, **common)
            print(f"  {name}: {levers[name]}", flush=True)
        reference = levers["reference"]
        figures["sumo_levers"] = {
            "what": "the rerouting run with each lever, beside a repeat of it without (same demand and seed)",
            "load_average_at_end": os.getloadavg(), "runs": levers,
            "eval_s_ratio_to_reference": {n: r["eval_s"] / reference["eval_s"] for n, r in levers.items()},
            "sumo_cpu_s_ratio_to_reference": {n: r["sumo_cpu_s"] / reference["sumo_cpu_s"] for n, r in levers.items()},
        }
    merge_results(args.results, figures)
    return figures


if __name__ == "__main__":
    main()
