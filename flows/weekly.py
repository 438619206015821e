"""The weekly recalibration flow: this week's trips, warm-started from last week, compared with it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect import flow
from prefect.runtime import flow_run

from calibration.weekly import WeeklyConfig
from flows.calibrate import calibrate
from tasks import run_folder, run_states, weekly


@dataclass(frozen=True)
class WeeklyRun:
    """What a weekly recalibration did.

    Attributes
    ----------
    week
        The ISO week calibrated, e.g. ``2024-W10``.
    output_dir
        The week's run folder.
    changes
        ``json`` and ``markdown``: this week against the last good week.
    current
        The city's ``current.json`` after the run (its ``week`` is the current calibration).
    """

    week: str
    output_dir: Path
    changes: dict[str, Path]
    current: dict[str, Any]


@flow(name="trajcal-weekly", flow_run_name="weekly-{config.city}", log_prints=True)
def weekly_recalibration(config: WeeklyConfig, overrides: dict[str, Any] | None = None) -> WeeklyRun:
    """Recalibrate a city on its latest weeks of trips; on success it becomes the current calibration.

    Partitions of raw GPS points are gathered into one GPS file, which the calibration matches first.

    ``overrides`` changes a few settings of ``config`` and keeps the rest, e.g. ``{"weeks": 2}``.
    """
    run_states.close_earlier_attempts()
    if overrides:
        config = run_folder.apply_overrides(config, overrides)
    # The scheduled time, not the clock: a run retried on Tuesday still calibrates Monday's week.
    week = weekly.resolve_week(config, flow_run.scheduled_start_time)
    trips_file = weekly.gather_trips(config, week)
    run_config = weekly.plan_week(config, week, trips_file)
    # The week's stages run as tasks of this flow: its run page shows them.
    calibrate.fn(run_config)
    changes = weekly.write_changes(config, week)
    current = weekly.publish_week(config, week)
    return WeeklyRun(week=week, output_dir=config.week_dir(week), changes=changes, current=current)
