"""Which weekdays of the scale city gridlock at a demand level: each day's truth simulated up to the AM's end.

The scale city (``scale_city.py``) sits near its capacity cliff: a weekday either clears
with a few dozen teleports or locks up in the AM peak (2,000 teleports by about 10:00).
Simulating whole days to find out costs a twin build; this runs each weekday's true demand
only up to ``--end-h`` (the AM peak ends at 10:00), two days side by side, with SUMO stopping
a day past ``--max-teleports``, and says which weekdays gridlocked. The city, its routes and
its days are those ``scale_city.py`` builds with the same ``--trips-per-day``. Merged into
``benchmarks/results/scale_end_to_end.json`` under ``gridlock_by_demand``::

    nice -n 5 .venv/bin/python benchmarks/scale_gridlock.py --city /tmp/trajcal-scale/city --trips-per-day 265000
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import scale_city  # noqa: E402

from calibration.network import read_network  # noqa: E402
from calibration.simulation import run_simulation  # noqa: E402
from calibration.units import HOUR_S  # noqa: E402
from twincity.city import draw_day, make_city, write_route_file  # noqa: E402
from twincity.spec import day_seed  # noqa: E402


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Simulate each weekday's AM at one demand level; print and record which gridlocked."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", type=Path, default=Path("/tmp/trajcal-scale/city"),
                        help="a city scale_city.py built (its input/network.net.xml)")
    parser.add_argument("--trips-per-day", type=float, default=280_000.0)
    parser.add_argument("--days", type=int, default=22, help="weekdays 1..N")
    parser.add_argument("--end-h", type=float, default=11.0, help="simulate up to this hour")
    parser.add_argument("--max-teleports", type=int, default=2000)
    parser.add_argument("--results", type=Path, default=scale_city.RESULTS)
    args = parser.parse_args(argv)

    network = args.city / "input" / "network.net.xml"
    spec = scale_city.spec_for(scale_city.build_parser().parse_args(
        ["--trips-per-day", str(args.trips_per_day), "--days", str(args.days)]), network)
    city = make_city(read_network(network), spec)
    path_edges = [" ".join(e) for e in city.paths["edges"]]
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")

    def simulate(day: int, folder: Path) -> dict[str, Any]:
        plan = draw_day(city, spec, day)
        route = write_route_file(folder / f"day{day}.rou.xml", plan, path_edges, spec.vehicle_types())
        start = time.perf_counter()
        result = run_simulation(network, [route], parameters=spec.true_parameters, seed=day_seed(spec.seed, day),
                                end_s=args.end_h * HOUR_S, max_teleports=args.max_teleports, timeout_s=3600.0,
                                record_routes=False)
        route.unlink()
        row = {"weekday": day + 1, "trips": len(plan), "teleports": int(result.summary["teleports"]),
               "gridlocked": bool(result.summary["gridlocked"]), "wall_s": round(time.perf_counter() - start, 1)}
        print(json.dumps(row), flush=True)
        return row

    with tempfile.TemporaryDirectory() as folder, ThreadPoolExecutor(2) as pool:
        rows = list(pool.map(lambda d: simulate(d, Path(folder)), range(args.days)))
    cleared = [r["teleports"] for r in rows if not r["gridlocked"]]
    level = {
        "started": started, "end_h": args.end_h, "max_teleports": args.max_teleports, "days": rows,
        "gridlocked_weekdays": [r["weekday"] for r in rows if r["gridlocked"]],
        "max_teleports_of_the_rest": max(cleared, default=None),
        "command": "nice -n 5 .venv/bin/python benchmarks/scale_gridlock.py " + " ".join(argv or sys.argv[1:]),
    }
    print(f"{args.trips_per_day:,.0f} trips a day: gridlocked weekdays {level['gridlocked_weekdays']}, "
          f"the others at most {level['max_teleports_of_the_rest']} teleports by {args.end_h:g} h")
    current = json.loads(args.results.read_text()) if args.results.exists() else {"benchmark": "scale_end_to_end"}
    current.setdefault("gridlock_by_demand", {})[f"{args.trips_per_day:.0f}"] = level
    args.results.write_text(json.dumps(current, indent=2) + "\n")
    return level


if __name__ == "__main__":
    main()
