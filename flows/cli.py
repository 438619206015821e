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

    overrides = {k: v for k, v in {"trips_per_day": args.trips_per_day, "n_days": args.days,
                                   "seed": args.seed, "probe_seed": args.probe_seed,
                                   "probe_length_bias": args.probe_length_bias,
                                   "truck_share": args.truck_share,
                                   "microscopic": args.microscopic or None}.items()
                 if v is not None}
    spec = twin.TwinSpec.preset(args.preset, **overrides)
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
    print(f"twin city written to {out} in {time.perf_counter() - start:.0f} s")
    print(f"  inputs: {out / 'input'}   truth: {out / 'truth'}   config: {out / 'config.yaml'}")
    print(f"  {result.n_vehicles} vehicles simulated, {result.n_probes} probe trips "
          f"({result.n_abnormal} abnormal)")
    reasons = twin.outside_model_class(spec)
    print("  truth outside the model class: " + ("; ".join(reasons) if reasons else "no (one vehicle type, meso)"))
    for row in result.congestion.get("intervals", []):
        print(f"  {row['begin_h']:>2}-{row['end_h']:<2} h: {row['trips_per_day']:8.0f} trips/day, "
              f"mean time loss {row['mean_time_loss_s']:6.1f} s, insertion delay "
              f"{row['mean_depart_delay_s']:5.1f} s, below 5 mph {row['slow_trip_share']:5.1%}")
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
    trips = io.read_trips(config.trips, known_edges=known)
    counts = io.read_counts(config.counts, known_edges=known)
    print(f"configuration {args.config}: valid")
    print(f"  trips:  {len(trips)} on {trips['date'].nunique()} days ({config.trips})")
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


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``trajcal`` command."""
    parser = argparse.ArgumentParser(
        prog="trajcal",
        description="Calibrate a SUMO mesoscopic model from probe-vehicle trajectories and link counts.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    twin = sub.add_parser("twin", help="build a twin city with known truth on the bundled Adlershof network")
    twin.add_argument("--out", required=True, help="folder to write input/, truth/ and config.yaml into")
    twin.add_argument("--preset", choices=["small", "demo", "jam"], default="demo",
                      help="small: seconds, for tests; demo: congested peaks; jam: queues in both peaks")
    twin.add_argument("--trips-per-day", type=int, help="full-scale trips on an average weekday")
    twin.add_argument("--days", type=int, help="weekdays to simulate")
    twin.add_argument("--seed", type=int)
    twin.add_argument("--probe-seed", type=int,
                      help="draw other probes from the same city (default: --seed)")
    twin.add_argument("--probe-length-bias", type=float,
                      help="probes over-represent long trips: chance ∝ (length/mean)^bias (default 0: uniform)")
    twin.add_argument("--truck-share", type=float, help="share of the trips driven by trucks (demo: 0.08)")
    twin.add_argument("--microscopic", action="store_true",
                      help="simulate the truth with SUMO's microscopic model (minutes per day)")
    twin.add_argument("--city", default="adlershof-twin")
    twin.add_argument("--workers", type=int, default=2, help="days simulated side by side")
    twin.set_defaults(func=_twin)

    validate = sub.add_parser("validate", help="check a configuration and its input files")
    validate.add_argument("--config", required=True)
    validate.set_defaults(func=_validate)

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
