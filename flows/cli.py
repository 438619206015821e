"""The ``trajcal`` command line: build a twin city, validate inputs, run the calibration flow."""

from __future__ import annotations

import argparse
import errno
import os
import sys
import time
from pathlib import Path

from calibration._errors import TrajcalError


def _twin(args: argparse.Namespace) -> int:
    from calibration.config import RunConfig, dump_config
    from calibration.io import write_text
    from twincity import spec as twin_spec
    from twincity import twin

    overrides = {k: v for k, v in {"trips_per_day": args.trips_per_day, "n_days": args.days,
                                   "seed": args.seed, "probe_seed": args.probe_seed,
                                   "probe_length_bias": args.probe_length_bias,
                                   "truck_share": args.truck_share,
                                   "microscopic": args.microscopic or None,
                                   "max_teleports": args.max_teleports}.items()
                 if v is not None}
    spec = twin_spec.TwinSpec.preset(args.preset, **overrides)
    out = Path(args.out)
    start = time.perf_counter()
    result = twin.build_twin(spec, out, workers=args.workers, day_cache=args.day_cache,
                             progress=lambda msg: print(f"  [twin] {msg}", flush=True))
    # A ready-to-run configuration beside the inputs, with paths relative to it.
    config = RunConfig(
        trips=Path("input/trips.parquet"), counts=Path("input/counts.parquet"),
        network=Path("input/network.net.xml"), truth_dir=Path("truth"), output_dir=Path("run"),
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
    for day in result.congestion.get("dropped_days", []):
        print(f"  weekday {day['weekday'] + 1} ({day['date']}) gridlocked ({day['teleports']} teleports, "
              f"{day['not_arrived']:,} trips not arrived): dropped, the next weekday simulated in its place")
    reasons = twin_spec.outside_model_class(spec)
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


def _check(config):
    """Return the run's inputs checked before anything is written (one path for validate and calibrate)."""
    from calibration import preflight

    checked = preflight.check_run_once(config)
    for warning in checked.warnings:
        print(f"trajcal: warning: {warning}", file=sys.stderr)
    return checked


def _validate(args: argparse.Namespace) -> int:
    config = _load(args)
    checked = _check(config)
    counts, net = checked.counts, checked.network
    print(f"configuration {args.config}: valid")
    print(f"  trips:  {checked.trips_summary}")
    print(f"  counts: {len(counts)} rows on {counts['edge_id'].nunique()} links ({config.counts})")
    if net is not None:
        print(f"  network: {len(net.edges)} drivable edges ({config.network})")
    if config.truth_dir is not None:
        print(f"  truth:  a twin city's, the floors will run ({config.truth_dir})")
    if checked.warnings:
        print(f"  {len(checked.warnings)} warning(s) above: the inputs can run, but look at them first")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    config = _load(args)
    # Every check before the first write: nothing exists yet when an input is wrong.
    _check(config)
    from calibration import simulation
    from flows import _lifetime
    from flows.calibrate import calibrate

    if not args.debug:
        _lifetime.quiet_prefect_tracebacks()
    simulation.sweep_stale_work_dirs()
    _lifetime.start_temporary_server()
    start = time.perf_counter()
    result = calibrate(config)
    print(f"\ncalibration finished in {time.perf_counter() - start:.0f} s; outputs in {config.output_dir}")
    outputs = result.outputs
    written = outputs.evaluation if outputs is not None else {}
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
    if outputs is not None:
        print(f"\ncalibrated SUMO scenario: {outputs.scenario}  (sumo-gui -c {outputs.scenario})")
        print(f"report: {outputs.report}")
    return 0


def _deploy(args: argparse.Namespace) -> int:
    from flows.deploy import register

    weekdays = [d.strip() for d in args.weekdays.split(",") if d.strip()]
    parameters = register(Path(args.config), timezone=args.timezone, cron=args.cron, weeks=args.weeks,
                          weekdays=weekdays, max_missing_days=args.max_missing_days)
    for name, values in parameters.items():
        config = values["config"]
        print(f"deployment {name}/{name}: city {config['city']}, form defaults from {Path(args.config).resolve()}")
    weekly = parameters["trajcal-weekly"]["config"]
    print(f"  weekly: cron '{args.cron}' in {args.timezone}, {weekly['weeks']} week(s) of "
          f"{','.join(weekly['weekdays'])} from {weekly['partitions_dir']}")
    return 0


def _stop_runs(args: argparse.Namespace) -> int:
    from flows.stop import stop_runs

    for flow_run in stop_runs(args.pool, wait_s=args.wait_s):
        print(f"flow run {flow_run.name} ({flow_run.id}): {flow_run.state.name if flow_run.state else 'no state'}")
    return 0


def _partitions(args: argparse.Namespace) -> int:
    from calibration import gps, weekly
    from calibration.config import load_config

    config = load_config(Path(args.config)) if args.config else None
    if args.out:
        out = Path(args.out)
    elif config is not None:
        out = Path(config.trips).parent / "partitions"
    else:
        raise TrajcalError("trajcal partitions needs --out (the partitions folder) or --config (the city's file).")
    # One kind per delivery, by the files' columns, as the weekly run reads one kind per week
    # (a CSV can only be GPS: its reader then names a missing column).
    kinds = {Path(f): "GPS points" if gps.is_gps_points(Path(f)) or Path(f).suffix.lower() == ".csv" else "trips"
             for f in args.trips}
    if len(set(kinds.values())) > 1:
        gps_file = next(f for f, k in kinds.items() if k == "GPS points")
        trip_file = next(f for f, k in kinds.items() if k == "trips")
        raise TrajcalError(f"{gps_file} holds raw GPS points and {trip_file} map-matched trips; land one kind "
                           f"at a time (a week's partitions must all be one or the other).")
    if "GPS points" in kinds.values():
        written = _land_gps(args, config, out)
    else:
        written = _land_trips(args, config, out)
    for file, line in written:
        print(f"  {file.parent.name}: {line} ({file})")
    weekdays = [d.strip() for d in args.weekdays.split(",") if d.strip()]
    coverage = weekly.feed_coverage(out, weekdays)
    complete = coverage["complete_weeks"]
    print(f"{out}: {len(coverage['days'])} day(s) in {len(coverage['weeks'])} ISO week(s); "
          f"{len(complete)} with every one of {','.join(weekdays)} ({', '.join(complete) or 'none'})")
    advice = weekly.feed_advice(coverage, weeks=args.weeks, weekdays=weekdays)
    if advice:
        print(f"  {advice}")
    return 0


def _land_trips(args: argparse.Namespace, config, out: Path) -> list[tuple[Path, str]]:
    """Return the trip partitions written from ``args.trips``, each with what it holds."""
    import pandas as pd

    from calibration import io, network, weekly
    from tasks.inputs import OSM_SUFFIXES

    known = None
    if config is not None and not str(config.network).endswith(OSM_SUFFIXES):
        known = set(network.read_network(config.network).edges.index)
    trips = pd.concat([io.read_trips(Path(f), known_edges=known) for f in args.trips], ignore_index=True)
    written = weekly.land_partitions(trips, out, replace=args.replace)
    counts = trips.groupby("date").size()
    return [(file, f"{n:,} trips") for file, n in zip(written, counts, strict=True)]


def _land_gps(args: argparse.Namespace, config, out: Path) -> list[tuple[Path, str]]:
    """Return the GPS partitions written from ``args.trips`` (Parquet or CSV), each with what it holds."""
    import pandas as pd
    import pyarrow.parquet as pq

    from calibration import gps, weekly
    from calibration.config import MatchingConfig

    # The configuration's time zone for time stamps (matching.timezone), so days are local as in matching.
    settings = (config.matching if config is not None else MatchingConfig()).gps_settings()
    tables = [gps.read_gps_table(Path(f), settings) for f in args.trips]
    id_columns = {t.attrs["id_column"] for t in tables}
    if len(id_columns) > 1:
        raise TrajcalError(f"the GPS files {', '.join(args.trips)} mix trip_id and vehicle_id; land them "
                           f"with one id column (a week's partitions need one of them).")
    points = pd.concat(tables, ignore_index=True)
    points.attrs["id_column"] = id_columns.pop()
    written = weekly.land_gps_partitions(points, out, replace=args.replace)
    id_column = points.attrs["id_column"]
    lines = []
    for file in written:
        # partitioning=None: the folder's date=… name is not a column to add
        ids = pq.read_table(file, columns=[id_column], partitioning=None).column(id_column).to_pandas()
        lines.append(f"{len(ids):,} GPS fixes of {ids.nunique():,} "
                     f"{'trips' if id_column == 'trip_id' else 'vehicle traces'}")
    return list(zip(written, lines, strict=True))


def _match(args: argparse.Namespace) -> int:
    import json

    from calibration.gps import is_gps_points
    from flows.matching import match

    config = _load(args)
    if not is_gps_points(config.trips):
        print(f"trajcal: {config.trips} holds map-matched trips already (it has an 'edges' column); "
              f"nothing to match.", file=sys.stderr)
        return 2
    _check(config)  # as calibrate: every input checked before anything is written
    from flows import _lifetime

    _lifetime.quiet_prefect_tracebacks()
    _lifetime.start_temporary_server()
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
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (and Prefect's) instead of one line")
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
    twin.add_argument("--max-teleports", type=int,
                      help="a day past this many teleports is gridlocked: dropped, the next weekday simulated "
                           "in its place (at most a quarter of the days; default: no limit)")
    twin.add_argument("--city", default="adlershof-twin")
    twin.add_argument("--workers", type=int, default=2, help="days simulated side by side")
    twin.add_argument("--day-cache", type=Path, default=None,
                      help="folder keeping each simulated day: another --probe-seed of the same city reuses them")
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

    deploy = sub.add_parser("deploy", help="register the Prefect deployments of a city, their defaults from its file")
    deploy.add_argument("--config", required=True, help="the city's YAML run configuration")
    deploy.add_argument("--timezone", default="Europe/Berlin", help="the city's IANA time zone")
    deploy.add_argument("--cron", default="0 3 * * 1", help="when the weekly run starts, local time")
    deploy.add_argument("--weeks", type=int, default=4, help="weeks of trips each weekly run reads")
    deploy.add_argument("--weekdays", default="mon,tue,wed,thu,fri", help="days that make a typical weekday")
    deploy.add_argument("--max-missing-days", type=int, default=0, help="days without a partition a week tolerates")
    deploy.set_defaults(func=_deploy)

    part = sub.add_parser("partitions", help="land a daily trip or GPS feed in the weekly run's date partitions")
    part.add_argument("trips", nargs="+", help="Parquet file(s) of map-matched trips (the trip contract), or "
                                               "Parquet or CSV file(s) of raw GPS points; any days")
    part.add_argument("--config", help="the city's YAML: partitions go to partitions/ beside its trips file, "
                                       "trips are checked against its network, GPS time stamps read in "
                                       "its matching.timezone")
    part.add_argument("--out", help="the partitions folder (default: from --config)")
    part.add_argument("--replace", action="store_true", help="overwrite days that already have a partition")
    part.add_argument("--weeks", type=int, default=4,
                      help="weeks the weekly run reads (to say whether there are enough)")
    part.add_argument("--weekdays", default="mon,tue,wed,thu,fri", help="days the weekly run reads")
    part.set_defaults(func=_partitions)

    stop = sub.add_parser("stop-runs", help="cancel the running flow runs of a work pool and end their processes")
    stop.add_argument("--pool", default="trajcal-pool")
    stop.add_argument("--wait-s", type=float, default=30.0, help="how long the workers get to cancel a run")
    stop.set_defaults(func=_stop_runs)

    # --debug also after the command (`trajcal calibrate --config x --debug`)
    for command in (twin, validate, match, cal, deploy, part, stop):
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="show the traceback of an error instead of one line")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``trajcal`` command; return its exit code (2: an input, configuration or environment error).

    Such an error ends the command with one line, its message, as the last line on
    stderr; the traceback only with ``--debug`` (and in the Prefect logs).
    """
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
        if args.debug:
            raise
        return _error(str(exc))
    except OSError as exc:
        # A folder or file the operating system refused: not trajcal's bug, the user's to fix.
        if args.debug:
            raise
        return _error(_os_error_message(exc))
    except KeyboardInterrupt:
        print("trajcal: interrupted", file=sys.stderr)
        return 130


def _error(message: str) -> int:
    """Print an error as the command's last stderr line (details of a long message above it)."""
    if "flows._lifetime" in sys.modules:  # a calibration started Prefect's temporary server
        sys.modules["flows._lifetime"].stop_temporary_server()
    first, *details = message.strip().splitlines() or [""]
    if details:
        print("\n".join(details), file=sys.stderr)
        first = f"{first} (details above)"
    print(f"trajcal: error: {first}", file=sys.stderr, flush=True)
    return 2


def _os_error_message(exc: OSError) -> str:
    from calibration.io import disk_full_error, is_disk_full

    where = exc.filename or ""
    if where and is_disk_full(exc, Path(where).parent):
        return str(disk_full_error(Path(where).parent))
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "no space left on device (errno 28); free some space and run the same command again."
    return f"{exc.strerror or exc}: {where}" if where else str(exc)


if __name__ == "__main__":
    sys.exit(main())
