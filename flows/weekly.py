"""The weekly recalibration flow: this week's trips, warm-started from last week, compared with it."""

from __future__ import annotations

from prefect import flow
from prefect.runtime import flow_run

from calibration.weekly import WeeklyConfig
from flows.calibrate import calibrate
from tasks import weekly


@flow(name="trajcal-weekly", flow_run_name="weekly-{config.city}", log_prints=True)
def weekly_recalibration(config: WeeklyConfig) -> dict:
    """Recalibrate a city on its latest weeks of trips; on success it becomes the current calibration."""
    # The scheduled time, not the clock: a run retried on Tuesday still calibrates Monday's week.
    week = weekly.resolve_week(config, flow_run.scheduled_start_time)
    trips_file = weekly.gather_trips(config, week)
    run_config = weekly.plan_week(config, week, trips_file)
    calibrate(run_config)
    changes = weekly.write_changes(config, week)
    current = weekly.publish_week(config, week)
    return {"week": week, "output_dir": str(config.week_dir(week)), "changes": changes, "current": current}
