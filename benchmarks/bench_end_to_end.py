"""End to end on the demo twin: what `make demo` does, timed, and the comparison it ends with.

Builds the demo twin and calibrates it with the same two commands as `make demo`, in a
fresh folder with an empty cache, and writes ``benchmarks/results/end_to_end.json``:
per scenario (``method``, ``baseline1``, ``baseline2``, ``floor``, ``floor_typical_day``)
the throughput, travel-time MSE, MAPE, share within 15 % and GEH share on the counted
links, the mean travel time of each main interval against the observed one, the
issue's targets as ratios, and the wall time of the whole demo (``demo_s``).

    .venv/bin/python benchmarks/bench_end_to_end.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAJCAL = [sys.executable, "-m", "flows.cli"]
DEFAULT_OUTPUT = ROOT / "benchmarks" / "results" / "end_to_end.json"
NAMES = {"Calibrated": "method", "Baseline 1": "baseline1", "Baseline 2": "baseline2", "Floor": "floor",
         "Floor (typical day)": "floor_typical_day"}


def _run(args: list[str], env: dict) -> float:
    start = time.perf_counter()
    done = subprocess.run([*TRAJCAL, *args], cwd=ROOT, env=env, text=True, capture_output=True)
    if done.returncode:
        sys.exit(f"trajcal {' '.join(args)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


def scenario_figures(row: dict) -> dict:
    """The issue's per-scenario keys, plus the mean travel time of each main interval."""
    main = [r for r in row["by_interval"] if r["main"]]
    return {
        "throughput": row["throughput"],
        "tt_mse_s2": row["mse_s2"],
        "tt_mape": row["mape"],
        "within15_share": row["within_15pct"],
        "geh_counted_share": row["geh_share_below_5"],
        "trips_compared": row["n_compared"],
        "mean_tt_error_by_interval": {
            r["label"]: (r["mean_simulated_s"] / r["mean_observed_s"] - 1) if r["mean_observed_s"] else None
            for r in main
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, default=None, help="folder for the twin (default: a temp dir)")
    parser.add_argument("--probe-length-bias", type=float, default=None,
                        help="build the twin with probes that over-represent long trips (trajcal twin option)")
    parser.add_argument("--probe-seed", type=int, default=None,
                        help="draw other probes from the same demo city (trajcal twin option)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args()

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-e2e-"))
    env = dict(os.environ, PYTHONPATH=str(ROOT), PREFECT_HOME=str(work / "prefect-home"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    twin_options = []
    if args.probe_length_bias is not None:
        twin_options += ["--probe-length-bias", str(args.probe_length_bias)]
    if args.probe_seed is not None:
        twin_options += ["--probe-seed", str(args.probe_seed)]
    twin_s = _run(["twin", "--preset", "demo", "--out", str(work / "twin"), *twin_options], env)
    calibrate_s = _run(["calibrate", "--config", str(work / "twin" / "config.yaml")], env)

    run = work / "twin" / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    spsa = json.loads((run / "supply" / "calibrated_parameters.json").read_text())
    scenarios = {NAMES.get(name, name): scenario_figures(row) for name, row in metrics["scenarios"].items()}
    mse = {name: s["tt_mse_s2"] for name, s in scenarios.items()}
    ratios = {
        "method_over_floor": mse["method"] / mse["floor"],
        "method_over_baseline1": mse["method"] / mse["baseline1"],
        "method_over_baseline2": mse["method"] / mse["baseline2"],
    }
    if "floor_typical_day" in mse:
        ratios["method_over_floor_typical_day"] = mse["method"] / mse["floor_typical_day"]
        ratios["floor_typical_day_over_floor"] = mse["floor_typical_day"] / mse["floor"]
    figures = {
        **scenarios,
        "ratios": ratios,
        "typical_day_floor_mse_by_day": metrics.get("typical_day_floor_mse_by_day", {}),
        "spsa_iterations": spsa["iterations"],
        "spsa_status": spsa["status"],
        "demo_s": twin_s + calibrate_s,
        "twin_s": twin_s,
        "calibrate_s": calibrate_s,
        "probe_length_bias": args.probe_length_bias or 0.0,
        "probe_seed": args.probe_seed,
        "command": " ".join(["python benchmarks/bench_end_to_end.py", *twin_options]
                            + ([f"--output {args.output}"] if args.output != DEFAULT_OUTPUT else [])),
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
