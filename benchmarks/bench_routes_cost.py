"""What recording the routes costs one SUMO run: SUMO's own time and the reading of its vehroute file.

The access term of SPSA's loss (``supply.access_wait_weight``) needs each vehicle's first-edge
exit, so every run then writes its vehroute output with exit times and reads it back. This
runs a calibrated scenario with and without routes, in pairs side by side (two at a time, as
SPSA's ± runs are), alternating which comes first, and splits each run's wall time into SUMO's
(``summary["wall_time_s"]``) and the rest (reading tripinfo, and vehroutes when recorded).

    .venv/bin/python benchmarks/bench_routes_cost.py --twin <work>/jam/seed3/twin --pairs 3

Writes (merges into) ``benchmarks/results/routes_cost.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_congestion import _config, _write_json, run_files  # noqa: E402

from calibration.simulation import run_simulation  # noqa: E402

DEFAULT_OUTPUT = ROOT / "benchmarks" / "results" / "routes_cost.json"


def one_run(net: Path, routes: Path, theta: dict, seed: int, record_routes: bool) -> dict[str, float]:
    start = time.perf_counter()
    sim = run_simulation(net, [routes], parameters=theta, seed=seed, record_routes=record_routes, timeout_s=3600.0)
    total_s = time.perf_counter() - start
    return {"total_s": total_s, "sumo_s": sim.summary["wall_time_s"], "cpu_s": sim.summary["cpu_time_s"],
            "reading_s": total_s - sim.summary["wall_time_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--twin", type=Path, required=True, help="a calibrated twin (its run/ folder)")
    parser.add_argument("--pairs", type=int, default=3, help="pairs of side-by-side runs per setting")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args()
    files = run_files(args.twin / "run")
    theta = files["parameters"]
    seed = int(_config(args.twin)["seed"])
    runs: dict[str, list[dict[str, float]]] = {"without": [], "with": []}
    order = [False, True]
    with ThreadPoolExecutor(max_workers=2) as pool:
        for p in range(args.pairs):
            for record in (order if p % 2 == 0 else order[::-1]):
                futures = [pool.submit(one_run, files["net"], files["routes"], theta, s, record)
                           for s in (seed + 2 * p, seed + 2 * p + 1)]
                pair = [f.result() for f in futures]
                runs["with" if record else "without"].extend(pair)
                print(f"pair {p + 1}/{args.pairs}, routes {'on' if record else 'off'}: "
                      + ", ".join(f"{r['total_s']:.1f} s (SUMO {r['sumo_s']:.1f})" for r in pair), flush=True)
    median = {k: {m: statistics.median(r[m] for r in v) for m in ("total_s", "sumo_s", "cpu_s", "reading_s")}
              for k, v in runs.items()}
    result: dict[str, Any] = {
        "command": "python benchmarks/bench_routes_cost.py --twin <twin> --pairs " + str(args.pairs),
        "twin": str(args.twin), "measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "runs": runs, "median": median,
        "ratio_total": median["with"]["total_s"] / median["without"]["total_s"],
        "ratio_sumo": median["with"]["sumo_s"] / median["without"]["sumo_s"],
    }
    previous = json.loads(args.output.read_text()) if args.output.exists() else {}
    previous[args.twin.parent.parent.name + "/" + args.twin.parent.name] = result
    _write_json(args.output, previous)
    print(json.dumps({k: result[k] for k in ("median", "ratio_total", "ratio_sumo")}, indent=1))


if __name__ == "__main__":
    main()
