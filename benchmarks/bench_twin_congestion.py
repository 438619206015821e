"""How congested is the twin city? Mean time loss by time-of-day interval at given demand levels.

The twin is meant to be congested in its peaks: the demo preset must have a mean time
loss per trip in the AM peak (7-10 h) and in the PM peak (15-19 h) at least twice the
midday (10-15 h) value, without gridlock (throughput of each day ≥ 99 %, few teleports)
and with each day's SUMO run well under a minute. The jam preset must in addition hold
the queues a GPS trace sees: ≥ 5 % of the probe trips below 5 mph from their scheduled
departure and a mean insertion delay ≥ 30 s, every trip arriving. This builds the twin
at each level (``--levels``, with ``--days`` days each, on the ``--preset`` city) and,
with ``--demo`` / ``--jam``, the presets themselves, and reports per interval: trips a
day, mean time loss, insertion (depart) delay, share of trips below 5 mph, travel time,
teleports, throughput; the two peak-to-midday ratios; per day: throughput, teleports,
SUMO wall time.

Run::

    .venv/bin/python benchmarks/bench_twin_congestion.py --levels 30000 36000 42000 --days 1 --demo
    .venv/bin/python benchmarks/bench_twin_congestion.py --preset jam --levels 52000 56000 --days 2

Writes ``benchmarks/results/twin_congestion.json`` and prints a Markdown table per run.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration import io  # noqa: E402
from twincity.spec import TwinSpec, outside_model_class  # noqa: E402
from twincity.twin import build_twin  # noqa: E402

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
    day = congestion["day"]
    lowest_throughput = min(d["throughput"] for d in days)
    peaks_congested = bool(
        congestion["ratio_am_peak_to_midday"] >= 2 and congestion["ratio_pm_peak_to_midday"] >= 2
        and lowest_throughput >= 0.99)
    # "No gridlock": every day ran to its end and lost at most 0.1 % of its trips (a few
    # teleported vehicles that did not arrive; a gridlock loses thousands or never ends).
    jam_queues_clear = bool(day["slow_probe_share"] >= 0.05 and day["mean_depart_delay_s"] >= 30
                            and lowest_throughput >= 0.999)
    return {
        "label": label,
        "trips_per_day": spec.trips_per_day,
        "n_days": spec.n_days,
        "seed": spec.seed,
        "true_parameters": spec.true_parameters,
        "truck_share": spec.truck_share,
        "microscopic": spec.microscopic,
        "outside_model_class": outside_model_class(spec),
        "wall_time_s": result.wall_time_s,
        "sumo_wall_time_s_per_day": [d["wall_time_s"] for d in days],
        "min_day_throughput": lowest_throughput,
        "max_day_teleports": max(d["teleports"] for d in days),
        "slow_probe_share": day["slow_probe_share"],
        "slow_trip_share": day["slow_trip_share"],
        "mean_depart_delay_s": day["mean_depart_delay_s"],
        "meets_requirement": peaks_congested,
        "meets_jam_requirement": peaks_congested and jam_queues_clear,
        # The same with the peaks' time loss counted from the scheduled departure, as a probe
        # trip is (the wait to get on included): the convention of the loss and the tables.
        "meets_jam_requirement_from_schedule": bool(
            congestion["ratio_am_peak_to_midday_from_schedule"] >= 2
            and congestion["ratio_pm_peak_to_midday_from_schedule"] >= 2 and jam_queues_clear),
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
        "| interval | trips/day | mean time loss (s) | mean depart delay (s) | below 5 mph "
        "| probes below 5 mph | mean travel time from schedule (s) | teleports/day | throughput |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in [*run["intervals"], run["day"] | {"begin_h": 0, "end_h": 24}]:
        lines.append(
            f"| {row['begin_h']:02d}-{row['end_h']:02d} h | {row['trips_per_day']:,.0f} | "
            f"{row['mean_time_loss_s']:.1f} | {row['mean_depart_delay_s']:.1f} | "
            f"{row['slow_trip_share']:.1%} | {row['slow_probe_share']:.1%} | "
            f"{row['mean_travel_time_from_schedule_s']:.1f} | {row['teleports']:.1f} | "
            f"{row['throughput']:.2%} |")
    walls = run["sumo_wall_time_s_per_day"]
    lines += [
        "",
        f"AM peak / midday time loss: **{run['ratio_am_peak_to_midday']:.2f}**; "
        f"PM peak / midday: **{run['ratio_pm_peak_to_midday']:.2f}** (with the insertion wait, "
        f"from the scheduled departure: AM {run['ratio_am_peak_to_midday_from_schedule']:.2f}, "
        f"PM {run['ratio_pm_peak_to_midday_from_schedule']:.2f}); "
        f"lowest day throughput {run['min_day_throughput']:.2%}; "
        f"most teleports in a day {run['max_day_teleports']:.0f}; "
        f"SUMO wall time per day {min(walls):.1f}-{max(walls):.1f} s; "
        f"whole build {run['wall_time_s']:.0f} s; demo targets met: {run['meets_requirement']}, "
        f"jam targets met: {run['meets_jam_requirement']} (on-road time loss), "
        f"{run['meets_jam_requirement_from_schedule']} (from the scheduled departure).",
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
    parser.add_argument("--preset", choices=["demo", "jam"], default="demo",
                        help="the city the levels are tried on (its other settings)")
    parser.add_argument("--demo", action="store_true", help="also build the demo preset as it is")
    parser.add_argument("--jam", action="store_true", help="also build the jam preset as it is")
    parser.add_argument("--workers", type=int, default=2, help="days simulated side by side")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    runs = []
    for level in args.levels:
        options = {"trips_per_day": level, "n_days": args.days}
        options |= {} if args.seed is None else {"seed": args.seed}
        options |= {} if args.timeout is None else {"timeout_s": args.timeout}
        spec = TwinSpec.preset(args.preset, **options)
        runs.append(measure(spec, f"{args.preset} at {level:,.0f}", workers=args.workers))
        print(markdown(runs[-1]), flush=True)
    for name in [n for n in ("demo", "jam") if getattr(args, n)]:
        runs.append(measure(TwinSpec.preset(name), f"{name} preset", workers=args.workers))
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
