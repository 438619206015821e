"""Tasks of the weekly recalibration: pick the week, gather its trips or GPS, warm-start, compare, publish.

None is cached: each is quick, and a retried run must read the partitions as they are
now. The calibration they feed caches every step by content, so an unchanged week
costs little.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from calibration import gps, io, network, weekly
from calibration.config import RunConfig
from calibration.weekly import WeeklyConfig
from tasks.inputs import OSM_SUFFIXES


@task(cache_policy=NO_CACHE)
def resolve_week(config: WeeklyConfig, scheduled_start: dt.datetime) -> str:
    """Return the ISO week to calibrate: the configured one, else the last complete week."""
    week = config.week or weekly.last_complete_week(scheduled_start, config.timezone)
    get_run_logger().info("%s: calibrating week %s on %d week(s) of trips", config.city, week, config.weeks)
    return week


@task(cache_policy=NO_CACHE)
def gather_trips(config: WeeklyConfig, week: str) -> Path:
    """Validate the week's partitions and write them as the week's input; return that file.

    Trip partitions give ``input/trips.parquet``; GPS partitions ``input/gps_points.parquet``,
    which the calibration matches first (in chunks, cached) as it would any GPS ``trips``.
    """
    known, bounds = None, None
    if not str(config.network).endswith(OSM_SUFFIXES):
        net = network.read_network(config.network)
        known, bounds = set(net.edges.index), gps.network_bounds_lonlat(net.edges["shape_lonlat"])
    days = weekly.window_days(week, config.weeks, config.weekdays)
    found = weekly.read_week(config.partitions_dir, week, days, known_edges=known,
                             gps_settings=config.matching.gps_settings(), bounds_lonlat=bounds,
                             max_missing_days=config.max_missing_days)
    logger = get_run_logger()
    if found.missing_days:
        logger.warning("week %s: no partition for %s", week,
                       ", ".join(weekly.partition_name(d) for d in found.missing_days))
    input_dir = config.week_dir(week) / "input"
    io.write_json(input_dir / "partitions.json", found.record())
    if isinstance(found, weekly.WeekGps):
        logger.info("week %s: %d GPS fixes of %d trips from %d partition file(s), to be matched", week,
                    len(found.points), found.record()["trips"], len(found.partitions))
        return gps.write_gps_points(input_dir / "gps_points.parquet", found.points)
    logger.info("week %s: %d trips from %d partition file(s)", week, len(found.trips), len(found.partitions))
    return io.write_trips(input_dir / "trips.parquet", found.trips)


@task(cache_policy=NO_CACHE)
def plan_week(config: WeeklyConfig, week: str, trips_file: Path) -> RunConfig:
    """Return the week's calibration run, SPSA warm-started from the last good week."""
    previous = weekly.previous_good_week(config.city_dir, week)
    logger = get_run_logger()
    if previous is None:
        logger.info("week %s: first calibration of %s, SPSA starts from the configured values", week, config.city)
        return weekly.week_run_config(config, week, trips_file)
    logger.info("week %s: SPSA warm-starts from week %s's calibrated parameters", week, previous)
    parameters = weekly.calibrated_parameters(config.week_dir(previous))
    return weekly.week_run_config(config, week, trips_file, parameters)


@task(cache_policy=NO_CACHE)
def write_changes(config: WeeklyConfig, week: str) -> dict[str, Path]:
    """Write ``changes.json`` and ``changes.md``: this week against the last good week."""
    previous = weekly.previous_good_week(config.city_dir, week)
    before = weekly.read_week_summary(config.week_dir(previous)) if previous else None
    changes = weekly.compare_weeks(weekly.read_week_summary(config.week_dir(week)), before)
    out = config.week_dir(week)
    return {"json": io.write_json(out / "changes.json", changes),
            "markdown": io.write_text(out / "changes.md", weekly.changes_markdown(changes, config.city))}


@task(cache_policy=NO_CACHE)
def publish_week(config: WeeklyConfig, week: str) -> dict:
    """Mark the week as good and point ``current`` at it (unless a later week is current)."""
    current = weekly.publish_week(config.city_dir, week,
                                  warm_start_from=weekly.previous_good_week(config.city_dir, week),
                                  finished_at=dt.datetime.now(dt.UTC))
    get_run_logger().info("%s: current calibration is week %s", config.city, current["week"])
    return current
