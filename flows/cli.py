"""The ``trajcal`` command line: build a twin city, validate inputs, run the calibration flow."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from calibration._errors import TrajcalError


def _twin(args: argparse.Namespace) -> int:
    from calibration import twin
    from calibration.config import RunConfig, dump_config
    from calibration.io import write_text

    spec = twin.TwinSpec.small() if args.preset == "small" else twin.TwinSpec.demo()
    overrides = {k: v for k, v in {"trips_per_day": args.trips_per_day, "n_days": args.days,
                                   "seed": args.seed, "probe_seed": args.probe_seed,
                                   "probe_length_bias": args.probe_length_bias}.items()
                 if v is not None}
    spec = spec.model_copy(update=overrides) if overrides else spec
    out = Path(args.out)
    start = time.perf_counter()
    result = twin.build_twin(spec, out, workers=args.workers,
                             progress=lambda msg: print(f"  [twin] {msg}", flush=True))
    # A ready-to-run configuration beside the inputs, with paths relative to it.
    config = RunConfig(
        trips=Path("input/trips.parquet"), counts=Path("input/counts.parquet"),
        network=Path("input/network.net.xml"), output_dir=Path("run"),
        result_storage=Path(".trajcal-cache"), city=args.city,
        penetration_rate=spec.penetration_rate, seed=spec.seed,
    )
    write_text(out / "config.yaml", dump_config(config))
    if (out / "input" / "gps_points.parquet").exists():  # the same run from the probes' raw GPS
        write_text(out / "config_gps.yaml", dump_config(config.model_copy(
            update={"trips": Path("input/gps_points.parquet"), "output_dir": Path("run_gps")})))
    print(f"twin city written to {out} in {time.perf_counter() - start:.0f} s")
    print(f"  inputs: {out / 'input'}   truth: {out / 'truth'}   config: {out / 'config.yaml'}")
    print(f"  {result.n_vehicles} vehicles simulated, {result.n_probes} probe trips "
          f"({result.n_abnormal} abnormal)")
    for row in result.congestion.get("intervals", []):
        print(f"  {row['begin_h']:>2}-{row['end_h']:<2} h: {row['trips_per_day']:8.0f} trips/day, "
              f"mean time loss {row['mean_time_loss_s']:6.1f} s")
    return 0


def _load(args: argparse.Namespace):
    from calibration.config import load_config

    overrides = {"output_dir": str(Path(args.output).resolve())} if getattr(args, "output", None) else {}
    return load_config(Path(args.config), overrides)


def _validate(args: argparse.Namespace) -> int:
    from calibration import io, network

    config = _load(args)
    net = network.read_network(config.network) if not str(config.network).endswith(
        (".osm", ".osm.gz", ".osm.xml", ".osm.xml.gz")) else None
    known = set(net.edges.index) if net is not None else None
    from calibration import gps

    counts = io.read_counts(config.counts, known_edges=known)
    if gps.is_gps_points(config.trips):
        raw = gps.read_gps_table(config.trips, config.matching.gps_settings())
        trips_line = f"{len(raw):,} GPS fixes on {raw['date'].nunique()} days, to be map-matched ({config.trips})"
        if net is not None:
            valid = gps.validate_points(raw, gps.network_bounds_lonlat(net.edges["shape_lonlat"]),
                                        config.matching.gps_settings())
            trips_line += (f"\n          {valid.n_trips:,} trips valid, {len(valid.rejected):,} rejected "
                           f"{valid.rejected_counts() or ''}")
    else:
        trips = io.read_trips(config.trips, known_edges=known)
        trips_line = f"{len(trips)} on {trips['date'].nunique()} days ({config.trips})"
    print(f"configuration {args.config}: valid")
    print(f"  trips:  {trips_line}")
    print(f"  counts: {len(counts)} rows on {counts['edge_id'].nunique()} links ({config.counts})")
    if net is not None:
        print(f"  network: {len(net.edges)} drivable edges ({config.network})")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from flows.calibrate import calibrate

    config = _load(args)
    start = time.perf_counter()
    result = calibrate(config)
    print(f"\ncalibration finished in {time.perf_counter() - start:.0f} s; outputs in {config.output_dir}")
    outputs = result.get("outputs", {}) if isinstance(result, dict) else {}
    written = outputs.get("evaluation", {})
    if written:
        import pandas as pd

        from calibration.baselines import CALIBRATED
        from calibration.report import edge_error_summary
    if written.get("comparison_csv"):
        with pd.option_context("display.width", 160, "display.max_columns", 20):
            print("\n" + pd.read_csv(written["comparison_csv"]).to_string(index=False))
    if written.get("edge_errors"):
        edges = pd.read_parquet(written["edge_errors"])
        summary = edge_error_summary(edges[edges["scenario"] == CALIBRATED])
        if summary:
            print(f"\nwhere the calibrated model's travel-time error sits ({written['edge_errors']}):")
            print("\n".join(f"  {line}" for line in summary))
    if outputs.get("scenario"):
        print(f"\ncalibrated SUMO scenario: {outputs['scenario']}  (sumo-gui -c {outputs['scenario']})")
    if outputs.get("report"):
        print(f"report: {outputs['report']}")
    return 0


def _match(args: argparse.Namespace) -> int:
    import json

    from calibration.gps import is_gps_points
    from flows.matching import match

    config = _load(args)
    if not is_gps_points(config.trips):
        print(f"trajcal: {config.trips} holds map-matched trips already (it has an 'edges' column); "
              f"nothing to match.", file=sys.stderr)
        return 2
    start = time.perf_counter()
    result = match(config)
    summary = json.loads((Path(result["matching"]) / "matching.json").read_text())
    print(f"\nmatched {summary['trips_matched']:,} of {summary['trips_valid']:,} valid GPS trips "
          f"({summary['points']:,} fixes) in {time.perf_counter() - start:.0f} s")
    for stage in ("rejected_validation", "rejected_matching"):
        for reason, n in summary[stage].items():
            print(f"  {stage.split('_')[1]}: {n:,} trip(s): {reason}")
    print(f"matched trips: {result['trips']}")
    print(f"per-trip quality: {Path(result['matching']) / 'match_quality.parquet'}; rejected: "
          f"{Path(result['matching']) / 'rejected_trips.parquet'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``trajcal`` command."""
    parser = argparse.ArgumentParser(
        prog="trajcal",
        description="Calibrate a SUMO mesoscopic model from probe-vehicle trajectories and link counts.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    twin = sub.add_parser("twin", help="build a twin city with known truth on the bundled Adlershof network")
    twin.add_argument("--out", required=True, help="folder to write input/, truth/ and config.yaml into")
    twin.add_argument("--preset", choices=["small", "demo"], default="demo")
    twin.add_argument("--trips-per-day", type=int, help="full-scale trips on an average weekday")
    twin.add_argument("--days", type=int, help="weekdays to simulate")
    twin.add_argument("--seed", type=int)
    twin.add_argument("--probe-seed", type=int,
                      help="draw other probes from the same city (default: --seed)")
    twin.add_argument("--probe-length-bias", type=float,
                      help="probes over-represent long trips: chance ∝ (length/mean)^bias (default 0: uniform)")
    twin.add_argument("--city", default="adlershof-twin")
    twin.add_argument("--workers", type=int, default=2, help="days simulated side by side")
    twin.set_defaults(func=_twin)

    validate = sub.add_parser("validate", help="check a configuration and its input files")
    validate.add_argument("--config", required=True)
    validate.set_defaults(func=_validate)

    match = sub.add_parser("match", help="map-match the configuration's raw GPS points; write the trip table")
    match.add_argument("--config", required=True, help="YAML run configuration whose trips are GPS points")
    match.add_argument("--output", help="override the configuration's output_dir")
    match.set_defaults(func=_match)

    cal = sub.add_parser("calibrate", help="run the calibration flow on a configuration")
    cal.add_argument("--config", required=True, help="YAML run configuration")
    cal.add_argument("--output", help="override the configuration's output_dir")
    cal.set_defaults(func=_calibrate)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``trajcal`` command; errors trajcal raises on purpose print without a traceback."""
    args = build_parser().parse_args(argv)
    # Prefect's temporary (ephemeral) server prints harmless tracebacks as it shuts down;
    # keep them out of a modeller's terminal unless asked for.
    os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # On a busy machine the temporary server can take longer than Prefect's default to start.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    try:
        return args.func(args)
    except TrajcalError as exc:
        print(f"trajcal: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
