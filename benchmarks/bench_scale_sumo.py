"""One SUMO evaluation at the paper's city size: wall time and peak memory, with and without rerouting.

On the city ``benchmarks/scale_city.py`` builds (3,024 edges, 280,000 trips a day), one
evaluation as SPSA makes it (``supply.evaluate_parameters``: a full-weekday SUMO meso run
of the day's demand, its trip table read back and the travel-time loss against that
day's probe trips), run one at a time:

* ``without_rerouting``: SUMO's defaults (no rerouting device), the start of a calibration;
* ``with_rerouting``: 30 % of the vehicles rerouting on entering and every 300 s en route
  (the twin's truth), which the screening keeps where rerouting matters.

and the cheapest speed levers of the rerouting run beside it (same demand, same seed): two
routing threads, and the edge-speed adaptation every 10 s instead of every second (an
evaluation already writes only the tripinfo and statistics it reads, so output volume is no
lever left).

By default the four run side by side, at once, so that they share whatever else loads the
machine; SUMO's CPU time (``os.wait4``) is then the figure to compare and to expect as the
wall time on a core of its own (meso is single-threaded). ``--one-at-a-time`` runs them in
turn, the way to time wall clock on a quiet machine.

The demand is the truth's day 0 route file (the city's 280,000 trips, 8 % trucks), the
same number of vehicles as the calibration's estimated demand; the probes are that day's.

Run (niced; tens of minutes on a shared machine)::

    nice -n 10 .venv/bin/python benchmarks/bench_scale_sumo.py --city /tmp/trajcal-scale/city

The loss is computed when the city's probes are there (``input/trips.parquet``), else left
out: the route file is enough to time SUMO. Merges ``sumo_eval_s`` {with_rerouting,
without_rerouting} (wall), ``sumo_eval_cpu_s``, ``peak_rss_mb`` and the runs' details into
``benchmarks/results/scale_end_to_end.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from scale_city import RESULTS, merge_results  # noqa: E402

from calibration import supply  # noqa: E402
from calibration.simulation import run_simulation, sumo_version  # noqa: E402

REROUTING = {"rerouting_probability": 0.3, "rerouting_period": 300.0}
# name: (parameters, extra SUMO options)
CASES: dict[str, tuple[dict[str, float], list[str]]] = {
    "without_rerouting": ({}, []),
    "with_rerouting": (REROUTING, []),
    "routing_threads_2": (REROUTING, ["--device.rerouting.threads", "2"]),
    "adaptation_interval_10s": (REROUTING, ["--device.rerouting.adaptation-interval", "10"]),
}


def city_inputs(city: Path) -> tuple[Path, Path, Path]:
    """Return the city's network, day 0's route file and its probe trips file (which may not exist yet)."""
    net_file = city / "input" / "network.net.xml"
    route_file = city / "truth" / "routes" / "day0.rou.xml"
    for path in (net_file, route_file):
        if not path.exists():
            msg = f"{path} is missing: build the city first (benchmarks/scale_city.py --out {city})."
            raise SystemExit(msg)
    return net_file, route_file, city / "input" / "trips.parquet"


def day0_observed(trips_file: Path) -> pd.DataFrame | None:
    """Return day 0's tagged probe trips (O_k), None while the city has no probes yet."""
    if not trips_file.exists():
        return None
    trips = pd.read_parquet(trips_file)
    dates = pd.to_datetime(trips["date"])
    return supply.observed_travel_times(trips[dates == dates.min()])


def evaluate(name: str, net_file: Path, route_file: Path, trips_file: Path, *, seed: int,
             timeout_s: float) -> dict[str, Any]:
    """Return the figures of one evaluation as ``supply.evaluate_parameters`` makes it (SUMO, read-back, loss)."""
    values, options = CASES[name]
    start = time.perf_counter()
    sim = run_simulation(net_file, [route_file], parameters=values, seed=seed, timeout_s=timeout_s,
                         record_routes=False, max_teleports=supply.MAX_TELEPORTS, extra_options=options)
    observed = day0_observed(trips_file)
    loss = supply.travel_time_loss(sim, observed).loss_s2 if observed is not None else None
    run = {"eval_s": time.perf_counter() - start, "loss_s2": loss, "parameters": values, "options": options,
           "vehicles": sim.summary.get("loaded"), "throughput": sim.throughput,
           "teleports": sim.summary.get("teleports"), "gridlocked": sim.summary.get("gridlocked"),
           "sumo_wall_s": sim.summary["wall_time_s"], "sumo_cpu_s": sim.summary["cpu_time_s"],
           "peak_rss_mb": sim.summary["peak_rss_mb"], "peak_rss_source": "VmHWM"}
    print(f"  {name}: {run}", flush=True)
    return run


def _earlier_runs(results: Path) -> dict[str, dict[str, Any]]:
    """Return the cases recorded in ``results`` before; a peak RSS not read from VmHWM is dropped.

    Before ``peak_rss_source`` was recorded the peak came from wait4's ``ru_maxrss``, which
    counts the copy of this process's pages a forked child starts with (here ~250 MB, the
    size of SUMO's own): no SUMO figure.
    """
    if not results.exists():
        return {}
    runs = json.loads(results.read_text()).get("sumo_eval", {}).get("runs", {})
    for run in runs.values():
        if run.get("peak_rss_source") != "VmHWM":
            run["peak_rss_mb"] = None
            run["peak_rss_source"] = "not measured (wait4 ru_maxrss, which counts the parent's pages)"
    return runs


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the evaluations and merge their figures into the results."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", type=Path, default=Path("/tmp/trajcal-scale/city"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout-s", type=float, default=14_400.0)
    parser.add_argument("--one-at-a-time", action="store_true", help="run the cases in turn, not side by side")
    parser.add_argument("--cases", nargs="*", choices=list(CASES), default=list(CASES),
                        help="cases to run (none: only merge what is recorded)")
    parser.add_argument("--merge-from", type=Path, action="append", default=[],
                        help="results of another run of this benchmark whose cases replace these")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    net_file, route_file, trips_file = city_inputs(args.city.resolve())
    common = {"seed": args.seed, "timeout_s": args.timeout_s}
    load_at_start = os.getloadavg()
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    with ThreadPoolExecutor(1 if args.one_at_a_time else max(len(args.cases), 1)) as pool:
        futures = {name: pool.submit(evaluate, name, net_file, route_file, trips_file, **common)
                   for name in args.cases}
        runs = {name: future.result() for name, future in futures.items()}
    # Cases run earlier stay, a case run again replaces its earlier figures.
    earlier = _earlier_runs(args.results)
    for other in args.merge_from:
        earlier |= _earlier_runs(other)
    runs = earlier | runs
    figures: dict[str, Any] = {}
    plain = [n for n in ("with_rerouting", "without_rerouting") if n in runs]
    if plain:
        figures["sumo_eval_s"] = {n: runs[n]["eval_s"] for n in plain}
        figures["sumo_eval_cpu_s"] = {n: runs[n]["sumo_cpu_s"] for n in plain}
        peaks = [runs[n].get("peak_rss_mb") for n in plain]
        if len(plain) == 2 and None not in peaks:  # the larger of the two, or nothing
            figures["peak_rss_mb"] = max(peaks)
    reference = runs.get("with_rerouting")
    figures["sumo_eval"] = {
        "started": started,
        "command": "nice -n 10 .venv/bin/python benchmarks/bench_scale_sumo.py " + " ".join(argv or sys.argv[1:]),
        "what": "one evaluation as SPSA makes it (SUMO meso run of the truth's day 0, all its trips; its tripinfo "
                "read back; the loss against day 0's probes when they exist), per case; peak_rss_mb is the SUMO "
                "program's own high-water mark (VmHWM). eval_s is wall time under the load below; sumo_cpu_s "
                "(os.wait4) is what a core of its own would take",
        "side_by_side": not args.one_at_a_time, "sumo_version": sumo_version(),
        "load_average_at_start": load_at_start, "load_average_at_end": os.getloadavg(),
        "rerouting": REROUTING, "runs": runs,
        "cpu_ratio_to_with_rerouting": ({n: r["sumo_cpu_s"] / reference["sumo_cpu_s"] for n, r in runs.items()}
                                        if reference else None),
    }
    merge_results(args.results, figures)
    return figures


if __name__ == "__main__":
    main()
