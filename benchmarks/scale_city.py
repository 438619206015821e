"""The paper's city size as a twin city: build it, and say how big and how congested it is.

Birmingham, the paper's city, has about 3,000 edges and 0.28 M trips a day. This builds a
twin city of that size with the twin machinery (``build_twin``), on a network generated
here rather than committed:

* a ``netgenerate`` grid of 28 × 28 signalised junctions, 150 m blocks, two lanes each way
  (3,024 drivable edges; with one lane the truth's AM peak gridlocked: 2,884 teleports by
  09:00 and 16 % of the 8-9 h trips below 5 mph), geo-referenced at Birmingham, Alabama (UTM 16N, the same
  ``<location>`` as ``bench_demand_scale.py``) so that it opens in QGIS and zoning works on
  longitude and latitude;
* 265,000 trips a day over 30 hidden zones with 5 access edges each, the twin's AM and PM
  peaks, its truth outside the model class (rerouting drivers, trucks, minor-link penalty).
  Up to 3 true routes join every pair of access edges of different zones: 60 zones of 10
  gave a million true paths (minutes of route search, a truth path table of 24 million
  rows), 30 of 5 give about 60,000;
* four weeks of weekdays (20 days) of probes at 7.5 %, 12 counted links. At 265,000
  trips every one of the 20 days clears (9 teleports a day, AM 1.15 × midday's time loss);
  at 280,000 the city is at its cliff: weekdays 10, 11 and 13 of the first 13 lock up in
  the AM peak (``scale_gridlock.py`` finds the weekdays that do at a demand level). SUMO
  stops such a day past ``--max-teleports`` and the twin simulates the next weekday in its
  place, recorded under ``build.congestion.dropped_days``.

Every day of the truth is a SUMO meso run of the whole day with 30 % rerouting drivers
(minutes each at this size), so ``--days`` builds fewer days for a first look; the city,
its routes and its first days are the same whatever ``--days`` is.

Run::

    nice -n 10 .venv/bin/python benchmarks/scale_city.py --out /tmp/trajcal-scale/city            # 20 days
    nice -n 10 .venv/bin/python benchmarks/scale_city.py --out /tmp/trajcal-scale/city --days 1   # one day

The city lands in ``--out`` (``input/``, ``truth/``, ``config.yaml`` for ``trajcal calibrate``);
the figures are merged into ``benchmarks/results/scale_end_to_end.json`` (``edges``,
``trips_per_day``, ``probe_days`` and ``build``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import resource
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_demand_scale import make_network  # noqa: E402  (the same geo-referenced grid)

from calibration.config import RunConfig, dump_config  # noqa: E402
from calibration.io import write_json, write_text  # noqa: E402
from calibration.network import read_network  # noqa: E402
from twincity import twin  # noqa: E402
from twincity.gps import GpsTraceSpec  # noqa: E402
from twincity.spec import DEMO_SEED, TwinSpec  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "scale_end_to_end.json"
# Signals at every junction: a uniform grid of priority junctions has no bottleneck that
# queues in the peaks, and the truth's signal penalty is what shapes a twin's congestion.
NETGENERATE_OPTIONS = ("--default.junctions.type", "traffic_light", "--tls.cycle.time", "90")


def build_parser() -> argparse.ArgumentParser:
    """Return the command line of the benchmark city."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/trajcal-scale/city"), help="folder of the city")
    parser.add_argument("--grid-number", type=int, default=28, help="junctions per side")
    parser.add_argument("--block-m", type=float, default=150.0, help="block length, m")
    parser.add_argument("--lanes", type=int, default=2, help="lanes each way")
    parser.add_argument("--trips-per-day", type=float, default=265_000.0)
    parser.add_argument("--days", type=int, default=20, help="weekdays of probes (four weeks: 20)")
    parser.add_argument("--penetration-rate", type=float, default=0.075)
    parser.add_argument("--zones", type=int, default=30, help="hidden zones")
    parser.add_argument("--access-edges", type=int, default=5, help="origin/destination edges per zone")
    parser.add_argument("--count-links", type=int, default=12)
    parser.add_argument("--seed", type=int, default=DEMO_SEED)
    parser.add_argument("--gps", action="store_true", help="also write the probes' raw GPS (slow at this size)")
    parser.add_argument("--workers", type=int, default=1, help="days simulated side by side")
    parser.add_argument("--day-cache", type=Path,
                        help="keep each simulated day here and take it from there on a later build "
                             "(trajcal twin --day-cache): more days re-simulate only the new ones")
    parser.add_argument("--timeout-s", type=float, default=7200.0, help="wall-clock limit of one day's SUMO run")
    parser.add_argument("--max-teleports", type=int, default=2000,
                        help="a day past this many teleports is gridlocked, dropped and replaced by the next "
                             "weekday (a day that clears has about 9 at 265,000 trips, 50 at 280,000; 0: no limit)")
    parser.add_argument("--results", type=Path, default=RESULTS, help="JSON the figures are merged into")
    return parser


def spec_for(args: argparse.Namespace, network: Path) -> TwinSpec:
    """Return the twin specification of the benchmark city."""
    return TwinSpec(
        network=network, trips_per_day=args.trips_per_day, n_days=args.days,
        penetration_rate=args.penetration_rate, n_zones=args.zones, access_edges_per_zone=args.access_edges,
        n_count_links=args.count_links, seed=args.seed, timeout_s=args.timeout_s,
        max_teleports=args.max_teleports or None,
        gps=GpsTraceSpec(enabled=args.gps),
    )


def congestion_figures(congestion: dict[str, Any]) -> dict[str, Any]:
    """Return the truth's congestion by interval and over the day: slow probes, insertion delay, teleports."""
    keys = ("trips_per_day", "mean_time_loss_s", "mean_depart_delay_s", "slow_probe_share", "slow_trip_share",
            "teleports", "throughput")
    return {
        "day": {k: congestion["day"][k] for k in keys},
        "intervals": [{"begin_h": i["begin_h"], "end_h": i["end_h"]} | {k: i[k] for k in keys}
                      for i in congestion["intervals"]],
        "ratio_am_peak_to_midday": congestion["ratio_am_peak_to_midday"],
        "ratio_pm_peak_to_midday": congestion["ratio_pm_peak_to_midday"],
        "sumo_day_s": [d["wall_time_s"] for d in congestion["days"]],
        "dropped_days": congestion["dropped_days"],
    }


def merge_results(path: Path, figures: dict[str, Any]) -> dict[str, Any]:
    """Merge ``figures`` into the JSON at ``path`` (other keys kept) and return the whole."""
    current = json.loads(path.read_text()) if path.exists() else {"benchmark": "scale_end_to_end"}
    current.update(figures)
    write_json(path, current)
    return current


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Build the city, print and record its size, build cost and congestion."""
    args = build_parser().parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    start = time.perf_counter()
    network = make_network(out, grid_number=args.grid_number, grid_length_m=args.block_m, lanes=args.lanes,
                           options=NETGENERATE_OPTIONS)
    network_s = time.perf_counter() - start
    edges = len(read_network(network).edges)
    print(f"network: {edges} drivable edges in {network_s:.1f} s ({network})", flush=True)

    spec = spec_for(args, network)
    result = twin.build_twin(spec, out, workers=args.workers, day_cache=args.day_cache,
                             progress=lambda msg: print(f"  [twin] {msg}", flush=True))
    config = RunConfig(trips=Path("input/trips.parquet"), counts=Path("input/counts.parquet"),
                       network=Path("input/network.net.xml"), truth_dir=Path("truth"), output_dir=Path("run"),
                       result_storage=Path(".trajcal-cache"), city="birmingham-size-twin",
                       penetration_rate=spec.penetration_rate, seed=spec.seed)
    write_text(out / "config.yaml", dump_config(config))
    build_s = time.perf_counter() - start
    # SUMO's own CPU time over the days (getrusage's children peak RSS is no SUMO figure: a
    # forked child starts with a copy of this process's pages, 2 GB here).
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    figures = {
        "edges": edges,
        "trips_per_day": result.n_vehicles / spec.n_days,
        "probe_days": spec.n_days,
        "build": {
            "started": started,
            "command": "nice -n 10 .venv/bin/python benchmarks/scale_city.py " + " ".join(argv or sys.argv[1:]),
            "machine": f"{platform.machine()}, {platform.python_version()}",
            "build_s": build_s, "network_s": network_s, "days": spec.n_days, "workers": args.workers,
            "trips_simulated": result.n_vehicles, "probe_trips": result.n_probes,
            "abnormal_probes": result.n_abnormal,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "sumo_cpu_s": children.ru_utime + children.ru_stime,
            "spec": spec.model_dump(mode="json", exclude={"true_parameters", "truck_attributes"}),
            "congestion": congestion_figures(result.congestion),
        },
    }
    merge_results(args.results, figures)
    day = figures["build"]["congestion"]["day"]
    print(f"built in {build_s:.0f} s: {edges} edges, {figures['trips_per_day']:,.0f} trips a day, "
          f"{result.n_probes:,} probe trips over {spec.n_days} days; config {out / 'config.yaml'}")
    for row in figures["build"]["congestion"]["intervals"]:
        print(f"  {row['begin_h']:>2}-{row['end_h']:<2} h: {row['trips_per_day']:8.0f} trips/day, time loss "
              f"{row['mean_time_loss_s']:6.1f} s, insertion delay {row['mean_depart_delay_s']:6.1f} s, "
              f"slow probes {row['slow_probe_share']:5.1%}, teleports/day {row['teleports']:6.1f}")
    print(f"  day: slow probes {day['slow_probe_share']:.1%}, insertion delay {day['mean_depart_delay_s']:.1f} s, "
          f"teleports/day {day['teleports']:.0f}, throughput {day['throughput']:.2%}; figures in {args.results}")
    return figures


if __name__ == "__main__":
    main()
