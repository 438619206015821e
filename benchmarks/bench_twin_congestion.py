"""How congested is the twin city? Mean time loss by time-of-day interval at given demand levels.

The twin is meant to be congested in its peaks: the demo preset must have a mean time
loss per trip in the AM peak (7-10 h) and in the PM peak (15-19 h) at least twice the
midday (10-15 h) value, without gridlock (throughput of each day ≥ 99 %, few teleports)
and with each day's SUMO run well under a minute. This builds the twin at each level
(``--levels``, with ``--days`` days each) and, with ``--demo``, the demo preset itself,
and reports per interval: trips a day, mean time loss, travel time and depart delay,
throughput; the two peak-to-midday ratios; per day: throughput, teleports, SUMO wall time.

Run::

    .venv/bin/python benchmarks/bench_twin_congestion.py --levels 30000 36000 42000 --days 1 --demo

Writes ``benchmarks/results/twin_congestion.json`` and prints a Markdown table per run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration import io  # noqa: E402
from calibration.twin import TwinSpec, build_twin  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "twin_congestion.json"


def measure(spec: TwinSpec, label: str, *, workers: int) -> dict[str, Any]:
    """Return the congestion figures of the twin built from ``spec`` (in a scratch folder)."""
    with tempfile.TemporaryDirectory(prefix="bench-twin-") as tmp:
        start = time.perf_counter()
        try:
            result = build_twin(spec, Path(tmp), workers=workers)
        except Exception as exc:  # a level that gridlocks past the timeout is a result too
            return {"label": label, "trips_per_day": spec.trips_per_day, "n_days": spec.n_days,
                    "failed": f"{type(exc).__name__}: {str(exc).splitlines()[0]}",
                    "wall_time_s": time.perf_counter() - start}
    congestion = dict(result.congestion)
    congestion.pop("hourly", None)
    days = congestion["days"]
    return {
        "label": label,
        "trips_per_day": spec.trips_per_day,
        "n_days": spec.n_days,
        "seed": spec.seed,
        "true_parameters": spec.true_parameters,
        "wall_time_s": result.wall_time_s,
        "sumo_wall_time_s_per_day": [d["wall_time_s"] for d in days],
        "min_day_throughput": min(d["throughput"] for d in days),
        "max_day_teleports": max(d["teleports"] for d in days),
        "meets_requirement": bool(
            congestion["ratio_am_peak_to_midday"] >= 2 and congestion["ratio_pm_peak_to_midday"] >= 2
            and min(d["throughput"] for d in days) >= 0.99),
        **congestion,
    }


def markdown(run: dict[str, Any]) -> str:
    """Return a run's figures as a Markdown table."""
    if "failed" in run:
        return f"**{run['label']}** ({run['trips_per_day']:,.0f} trips/day): failed — {run['failed']}\n"
    lines = [
        f"**{run['label']}**: {run['trips_per_day']:,.0f} trips/day, {run['n_days']} day(s), "
        f"seed {run['seed']}",
        "",
        "| interval | trips/day | mean time loss (s) | mean travel time (s) | mean depart delay (s) "
        "| throughput |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for row in run["intervals"]:
        lines.append(
            f"| {row['begin_h']:02d}-{row['end_h']:02d} h | {row['trips_per_day']:,.0f} | "
            f"{row['mean_time_loss_s']:.1f} | {row['mean_travel_time_s']:.1f} | "
            f"{row['mean_depart_delay_s']:.1f} | {row['throughput']:.2%} |")
    walls = run["sumo_wall_time_s_per_day"]
    lines += [
        "",
        f"AM peak / midday time loss: **{run['ratio_am_peak_to_midday']:.2f}**; "
        f"PM peak / midday: **{run['ratio_pm_peak_to_midday']:.2f}**; "
        f"lowest day throughput {run['min_day_throughput']:.2%}; "
        f"most teleports in a day {run['max_day_teleports']:.0f}; "
        f"SUMO wall time per day {min(walls):.1f}-{max(walls):.1f} s; "
        f"whole build {run['wall_time_s']:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=float, nargs="*", default=[],
                        help="trips per day to try (demo preset otherwise)")
    parser.add_argument("--days", type=int, default=1, help="days per level")
    parser.add_argument("--seed", type=int, help="seed of the levels' twins (the demo's by default)")
    parser.add_argument("--timeout", type=float,
                        help="SUMO wall-clock limit per day for the levels, s (a gridlock fails fast)")
    parser.add_argument("--demo", action="store_true", help="also build the demo preset as it is")
    parser.add_argument("--workers", type=int, default=2, help="days simulated side by side")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    runs = []
    for level in args.levels:
        options = {"trips_per_day": level, "n_days": args.days}
        options |= {} if args.seed is None else {"seed": args.seed}
        options |= {} if args.timeout is None else {"timeout_s": args.timeout}
        spec = TwinSpec.demo(**options)
        runs.append(measure(spec, f"level {level:,.0f}", workers=args.workers))
        print(markdown(runs[-1]), flush=True)
    if args.demo:
        runs.append(measure(TwinSpec.demo(), "demo preset", workers=args.workers))
        print(markdown(runs[-1]), flush=True)
    io.write_json(args.out, {
        "benchmark": "twin_congestion",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "command": " ".join(["benchmarks/bench_twin_congestion.py", *(argv or sys.argv[1:])]),
        "runs": runs,
    })
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
