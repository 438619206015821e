"""SPSA's evaluations on a local Dask cluster: wall time and speed-up against the number of workers.

Runs the supply calibration (``flows.supply.calibrate_supply``, real SUMO) of a finished run
folder — its simulated network, route file and observed travel times — with its evaluations
on a ``distributed.LocalCluster`` of 1, 2, 4, … worker processes (one thread each) through
prefect-dask's ``DaskTaskRunner``, each from an empty cache. ``--replications`` sets SPSA's
q: an iteration submits 2q evaluations at once, so more than 2q workers cannot help; the
gain estimation before the first iteration submits its runs at once too. A machine shows a
speed-up only up to its cores (``os.cpu_count()`` is recorded beside it). Merged into
``benchmarks/results/scale_end_to_end.json`` under ``dask``::

    .venv/bin/python benchmarks/bench_dask.py --run /tmp/bc2/demo/seed2/twin/run --workers 1 2 4
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

RESULTS = ROOT / "benchmarks" / "results" / "scale_end_to_end.json"


def run_files(run: Path) -> dict[str, Any]:
    """Return the network, route file, observed times and SPSA's parameters of a finished run folder."""
    from bench_congestion import run_files as calibrated_run

    files = calibrated_run(run)
    measured, parameters = set(files["measured"]), files["parameters"]
    return {**files, "observed": run / "supply" / "observed_travel_times.parquet",
            "names": [n for n in parameters if n not in measured], "fixed": {n: parameters[n] for n in measured}}


def one(workers: int, files: dict[str, Any], args: argparse.Namespace, cache: Path) -> dict[str, Any]:
    """Run the supply calibration with its evaluations on ``workers`` Dask workers; return its wall time."""
    import distributed

    from calibration.config import SimulationConfig, SupplyConfig
    from flows.supply import calibrate_supply
    from tasks.runners import evaluation_task_runner

    config = SupplyConfig(parameters=files["names"], max_iter=args.iterations, tol=0.0,
                          replications=args.replications, gain_replications=args.replications,
                          verify_replications=0)
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        flow = calibrate_supply.with_options(
            task_runner=evaluation_task_runner("dask", dask_address=cluster.scheduler_address),
            result_storage=cache)
        start = time.perf_counter()
        result = flow(files["net"], [files["routes"]], files["observed"], config,
                      SimulationConfig(workers=workers), seed=args.seed, fixed=files["fixed"])
        wall = time.perf_counter() - start
    return {"workers": workers, "wall_s": round(wall, 1), "evaluations": result.nfev,
            "loss_s2": result.fun}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a finished calibration's run folder")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--replications", type=int, default=2, help="SPSA's q (2q evaluations per iteration)")
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()

    from prefect.testing.utilities import prefect_test_harness

    os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    files = run_files(args.run)
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    load_start = os.getloadavg()
    runs = []
    with prefect_test_harness(server_startup_timeout=120), tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            record = one(workers, files, args, Path(tmp) / f"cache-{workers}")
            print(json.dumps(record), flush=True)
            runs.append(record)
    base = next((r["wall_s"] for r in runs if r["workers"] == 1), runs[0]["wall_s"])
    for record in runs:
        record["speedup"] = round(base / record["wall_s"], 2)
    dask = {
        "workers": [r["workers"] for r in runs], "calibrate_s": [r["wall_s"] for r in runs],
        "speedup": [r["speedup"] for r in runs], "runs": runs, "cpus": os.cpu_count(),
        "what": (f"the supply calibration of {args.run} ({len(files['names'])} parameters, {args.iterations} SPSA "
                 f"iterations at q = {args.replications}, gain estimation at once), evaluations on a "
                 "distributed.LocalCluster"),
        # one worker runs the evaluations one after another: its wall time per evaluation
        "evaluation_s_one_worker": statistics.median(r["wall_s"] / r["evaluations"] for r in runs if r["workers"] == 1)
        if any(r["workers"] == 1 for r in runs) else None,
        "started": started, "load_average_at_start": load_start, "load_average_at_end": os.getloadavg(),
        "command": "python benchmarks/bench_dask.py --run RUN --workers " + " ".join(map(str, args.workers))
                   + f" --iterations {args.iterations} --replications {args.replications}",
    }
    merged = json.loads(args.results.read_text()) if args.results.exists() else {"benchmark": "scale_end_to_end"}
    merged["dask"] = dask
    args.results.write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(dask, indent=2))


if __name__ == "__main__":
    main()
