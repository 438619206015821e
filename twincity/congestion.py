"""The twin's congestion, from its truth trip table: time loss, insertion delay, slow trips, by interval."""

from __future__ import annotations

from typing import Any

import pandas as pd

from calibration.units import HOUR_S, PAPER_INTERVALS_H
from twincity.spec import SLOW_LIMIT_MPS

# The method's default time-of-day intervals, in hours; congestion is reported on them.
CONGESTION_INTERVALS_H: tuple[tuple[float, float], ...] = PAPER_INTERVALS_H
AM_PEAK, MIDDAY, PM_PEAK = 1, 2, 3  # indices into CONGESTION_INTERVALS_H


def congestion_report(trips: pd.DataFrame) -> dict[str, Any]:
    """Return time loss, insertion delay, slow trips, teleports and throughput by interval and hour.

    ``trips`` is the truth trip table (all days); a trip belongs to the interval of its
    scheduled departure. Means are over arrived trips; ``trips_per_day`` over the days.
    Per interval (and over the day):

    * ``mean_time_loss_s`` — SUMO's time loss on the road (insertion wait excluded);
    * ``mean_depart_delay_s`` — the wait to get onto the first edge (SUMO's departDelay);
      ``mean_delay_from_schedule_s`` the two together, the delay a GPS trace records;
    * ``mean_travel_time_s`` — from insertion; ``mean_travel_time_from_schedule_s`` from
      the scheduled departure, as a GPS trace records a trip (insertion wait included);
    * ``slow_trip_share`` / ``slow_probe_share`` — arrived trips / normal probe trips whose
      speed from the scheduled departure (route length over arrival − scheduled departure)
      is below 5 mph, the queued trips the paper's cleaning rule would drop;
    * ``teleports`` per day of the interval's trips, ``throughput``.
    """
    n_days = trips["day"].nunique()
    probe = trips["is_probe"] if "is_probe" in trips else pd.Series(False, index=trips.index)
    if "abnormal" in trips:
        probe = probe & trips["abnormal"].fillna("").eq("")
    slow = trips["schedule_speed_mps"] < SLOW_LIMIT_MPS

    def figures(group: pd.DataFrame) -> dict[str, float]:
        arrived = group[group["arrived"]]
        probes = arrived[probe[arrived.index]]
        return {
            "trips_per_day": len(group) / n_days,
            "mean_time_loss_s": float(arrived["time_loss_s"].mean()),
            "mean_depart_delay_s": float(arrived["depart_delay_s"].mean()),
            "mean_delay_from_schedule_s": float((arrived["time_loss_s"] + arrived["depart_delay_s"]).mean()),
            "mean_travel_time_s": float(arrived["travel_time_s"].mean()),
            "mean_travel_time_from_schedule_s": float(
                (arrived["arrival_s"] - arrived["scheduled_depart_s"]).mean()),
            "slow_trip_share": float(slow[arrived.index].mean()) if len(arrived) else float("nan"),
            "slow_probe_share": float(slow[probes.index].mean()) if len(probes) else float("nan"),
            "n_probes": int(len(probes)),
            "teleports": float(group["teleports"].sum()) / n_days,
            "throughput": float(group["arrived"].mean()) if len(group) else float("nan"),
        }

    # a trip's hour and interval are those of its scheduled departure
    hour = (trips["scheduled_depart_s"] // HOUR_S).astype(int)
    intervals = []
    for begin_h, end_h in CONGESTION_INTERVALS_H:
        in_interval = trips[(hour >= begin_h) & (hour < end_h)]
        intervals.append({"begin_h": begin_h, "end_h": end_h} | figures(in_interval))
    hourly = [{"hour": int(h)} | figures(group) for h, group in trips.groupby(hour)]
    midday = intervals[MIDDAY]["mean_time_loss_s"]
    midday_from_schedule = intervals[MIDDAY]["mean_delay_from_schedule_s"]
    return {
        "intervals": intervals,
        "ratio_am_peak_to_midday": intervals[AM_PEAK]["mean_time_loss_s"] / midday,
        "ratio_pm_peak_to_midday": intervals[PM_PEAK]["mean_time_loss_s"] / midday,
        "ratio_am_peak_to_midday_from_schedule": (
            intervals[AM_PEAK]["mean_delay_from_schedule_s"] / midday_from_schedule),
        "ratio_pm_peak_to_midday_from_schedule": (
            intervals[PM_PEAK]["mean_delay_from_schedule_s"] / midday_from_schedule),
        "day": figures(trips),
        "throughput": float(trips["arrived"].mean()),
        "hourly": hourly,
    }
