"""Weeks, partitions, the warm start and the current pointer, without Prefect or SUMO."""

from __future__ import annotations

import datetime as dt
import json
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest

from calibration import gps, io, weekly
from calibration._errors import InputError
from calibration.config import SupplyConfig
from calibration.weekly import WeeklyConfig


def test_a_monday_run_calibrates_the_week_that_just_ended_in_the_city_time_zone():
    berlin = ZoneInfo("Europe/Berlin")
    monday_3am = dt.datetime(2024, 3, 11, 3, 0, tzinfo=berlin)
    assert weekly.last_complete_week(monday_3am, "Europe/Berlin") == "2024-W10"
    # 00:30 on Monday in Berlin is still Sunday in UTC: the week comes from the city's clock
    just_after_midnight = dt.datetime(2024, 3, 11, 0, 30, tzinfo=berlin).astimezone(dt.UTC)
    assert weekly.last_complete_week(just_after_midnight, "Europe/Berlin") == "2024-W10"
    assert weekly.last_complete_week(just_after_midnight, "UTC") == "2024-W09"
    with pytest.raises(ValueError, match="time zone"):
        weekly.last_complete_week(dt.datetime(2024, 3, 11, 3), "Europe/Berlin")


def test_week_arithmetic_crosses_years():
    assert weekly.week_monday("2024-W01") == dt.date(2024, 1, 1)
    assert weekly.shift_week("2024-W01", -1) == "2023-W52"
    assert weekly.shift_week("2020-W53", 1) == "2021-W01"
    assert weekly.iso_week(dt.date(2021, 1, 3)) == "2020-W53"


def test_window_takes_the_chosen_weekdays_of_the_last_weeks():
    days = weekly.window_days("2024-W11", 2, ["tue", "wed", "thu"])
    assert days == [dt.date(2024, 3, 5), dt.date(2024, 3, 6), dt.date(2024, 3, 7),
                    dt.date(2024, 3, 12), dt.date(2024, 3, 13), dt.date(2024, 3, 14)]


@pytest.fixture()
def partitioned(trips_frame, tmp_path):
    """The small trip table (2, 3 and 4 November 2026) written as daily partitions."""
    weekly.write_partitions(trips_frame, tmp_path / "partitions")
    days = [dt.date(2026, 11, 2), dt.date(2026, 11, 3), dt.date(2026, 11, 4)]
    return tmp_path / "partitions", days


def test_partitions_are_read_back_as_one_table(partitioned, trips_frame, adlershof):
    folder, days = partitioned
    assert sorted(p.name for p in folder.iterdir()) == [weekly.partition_name(d) for d in days]
    found = weekly.read_week_trips(folder, "2026-W45", days, known_edges=set(adlershof.edges.index))
    assert sorted(found.trips["trip_id"]) == sorted(trips_frame["trip_id"])
    assert [p["trips"] for p in found.partitions] == [10, 10, 10] and not found.missing_days


def test_missing_days_fail_naming_the_partitions_unless_tolerated(partitioned):
    folder, days = partitioned
    wanted = [*days, dt.date(2026, 11, 5)]
    with pytest.raises(InputError, match=r"1 of the 4 days .* date=2026-11-05 missing"):
        weekly.read_week_trips(folder, "2026-W45", wanted)
    found = weekly.read_week_trips(folder, "2026-W45", wanted, max_missing_days=1)
    assert found.missing_days == [dt.date(2026, 11, 5)]
    with pytest.raises(InputError, match="does not exist"):
        weekly.read_week_trips(folder / "nowhere", "2026-W45", days)


def test_a_partition_with_another_day_or_a_repeated_trip_id_is_bad(partitioned, trips_frame):
    folder, days = partitioned
    monday = trips_frame[trips_frame["date"] == days[0]]
    io.write_trips(folder / "date=2026-11-03" / "extra.parquet", monday)
    with pytest.raises(InputError, match=r"partition date=2026-11-03 \(.*extra.parquet\) holds trips of another day"):
        weekly.read_week_trips(folder, "2026-W45", days)
    io.write_trips(folder / "date=2026-11-03" / "extra.parquet", monday.assign(date=days[1]))
    with pytest.raises(InputError, match=r"partition date=2026-11-03 \(extra.parquet\) repeats trip_id 't0' "
                                         r"of partition date=2026-11-02"):
        weekly.read_week_trips(folder, "2026-W45", days)


def test_a_partition_that_is_not_parquet_is_named(partitioned):
    folder, days = partitioned
    (folder / "date=2026-11-04" / "part.parquet").write_text("not parquet")
    with pytest.raises(InputError, match=r"partition date=2026-11-04 is bad: .*date=2026-11-04/part.parquet "
                                         r"is not a readable Parquet file"):
        weekly.read_week_trips(folder, "2026-W45", days)


def test_warm_start_sets_only_the_calibrated_parameters():
    supply = SupplyConfig(parameters=["speed_factor", "min_gap"], initial={"min_gap": 2.0})
    started = weekly.warm_started(supply, {"speed_factor": 0.9, "meso_tauff": 1.5})
    assert started.initial == {"min_gap": 2.0, "speed_factor": 0.9}
    assert weekly.warm_started(supply, None) is supply


def _config(tmp_path, **changes) -> WeeklyConfig:
    return WeeklyConfig(city="c", partitions_dir=tmp_path / "p", counts=tmp_path / "counts.parquet",
                        network=tmp_path / "n.net.xml", root_dir=tmp_path / "weeks", **changes)


def test_config_checks_the_run_settings_and_the_time_zone(tmp_path):
    config = _config(tmp_path, supply={"max_iter": 3})
    run = weekly.week_run_config(config, "2024-W10", tmp_path / "t.parquet", {"speed_factor": 0.9})
    assert run.output_dir == tmp_path / "weeks" / "c" / "2024-W10"
    assert run.cache_dir == tmp_path / "weeks" / "c" / ".trajcal-cache"
    assert run.supply.initial == {"speed_factor": 0.9} and run.supply.max_iter == 3
    with pytest.raises(ValueError, match="IANA"):
        _config(tmp_path, timezone="Mars/Olympus")
    with pytest.raises(ValueError, match="penetration_rate"):
        _config(tmp_path, penetration_rate=2.0)
    with pytest.raises(ValueError, match="extra"):
        _config(tmp_path, weeks_back=3)


def test_current_moves_forward_only_and_the_previous_good_week_skips_failed_ones(tmp_path):
    city = tmp_path / "city"
    now = dt.datetime(2024, 3, 18, tzinfo=dt.UTC)
    weekly.publish_week(city, "2024-W10", warm_start_from=None, finished_at=now)
    (city / "2024-W11").mkdir()  # a failed week: no week.json
    assert weekly.previous_good_week(city, "2024-W12") == "2024-W10"
    weekly.publish_week(city, "2024-W12", warm_start_from="2024-W10", finished_at=now)
    assert weekly.read_current(city)["week"] == "2024-W12"
    # re-running an older week does not move current back
    weekly.publish_week(city, "2024-W10", warm_start_from=None, finished_at=now)
    assert weekly.read_current(city)["week"] == "2024-W12"
    assert weekly.previous_good_week(city, "2024-W10") is None


def test_changes_compare_parameters_demand_and_fit():
    demand = pd.DataFrame({"interval": [0, 1, 2], "begin_h": [0.0, 7.0, 19.0], "end_h": [7.0, 19.0, 24.0],
                           "vehicles": [100, 1000, 50]})
    last = weekly.WeekSummary("2024-W10", {"speed_factor": 1.0, "junction_control": "a"}, demand,
                              {"travel_time_mse_s2": 4000.0})
    this = weekly.WeekSummary("2024-W11", {"speed_factor": 0.9, "junction_control": "b"},
                              demand.assign(vehicles=[100, 1100, 50]), {"travel_time_mse_s2": 3000.0})
    changes = weekly.compare_weeks(this, last)
    assert changes["parameters"]["speed_factor"]["change_pct"] == pytest.approx(-10.0)
    assert changes["parameters"]["junction_control"]["changed"] is True
    assert [row["change"] for row in changes["demand"]] == [0, 100, 0]
    assert changes["fit"]["travel_time_mse_s2"]["change_pct"] == pytest.approx(-25.0)
    json.dumps(changes)  # JSON-ready
    text = weekly.changes_markdown(changes, "c")
    assert "| 7-19 h | 1,000 | 1,100 | +10.0% |" in text
    first = weekly.compare_weeks(this, None)
    assert first["previous_week"] is None and first["demand"][1] == {
        "interval": 1, "begin_h": 7.0, "end_h": 19.0, "this_week": 1100}
    assert "First calibration" in weekly.changes_markdown(first, "c")


def test_a_daily_feed_lands_in_its_partitions_once_and_the_coverage_says_what_to_set(trips_frame, tmp_path):
    folder = tmp_path / "partitions"
    written = weekly.land_partitions(trips_frame, folder)
    assert [p.parent.name for p in written] == ["date=2026-11-02", "date=2026-11-03", "date=2026-11-04"]
    # a day delivered twice is refused, naming it, unless replaced
    with pytest.raises(InputError, match=r"date=2026-11-02.*--replace"):
        weekly.land_partitions(trips_frame[trips_frame["date"] == dt.date(2026, 11, 2)], folder)
    weekly.land_partitions(trips_frame[trips_frame["date"] == dt.date(2026, 11, 2)].head(3), folder, replace=True)
    assert len(io.read_trips(folder / "date=2026-11-02" / "part.parquet")) == 3
    coverage = weekly.feed_coverage(folder)
    assert coverage["weeks"] == ["2026-W45"] and coverage["complete_weeks"] == []
    # Monday to Wednesday of one week, against the default 4 weeks of Monday to Friday
    advice = weekly.feed_advice(coverage, weeks=4, weekdays=weekly.WEEKDAYS[:5])
    assert "week: 2026-W45, weeks: 1, max_missing_days: 2" in advice
    assert weekly.feed_advice(coverage, weeks=1, weekdays=["mon", "tue", "wed"]) is None


def test_the_week_summary_quotes_the_evaluated_model_not_spsas_loss(tmp_path):
    week = tmp_path / "2024-W10"
    (week / "supply").mkdir(parents=True)
    (week / "demand").mkdir()
    io.write_json(week / "supply" / "calibrated_parameters.json", {
        "parameters": {"meso_tauff": 1.38, "min_gap": 2.3}, "iterations": 9,
        "status": "Maximum number of iterations reached.", "best_loss_s2": 351.9})
    io.write_json(week / "metrics.json", {"scenarios": {"Calibrated": {
        "mse_s2": 366.0, "rmse_s": 19.13, "mape": 0.11, "within_15pct": 0.7, "throughput": 1.0,
        "geh_share_below_5": 0.98}}})
    io.write_json(week / "manifest.json", {"trips": {"observed": 1000, "days": 5}})
    (week / "config.yaml").write_text("intervals_h: [[0, 7], [7, 24]]\n")
    io.write_table(week / "demand" / "vehicles.parquet", pd.DataFrame({"interval": [0, 1, 1]}))
    summary = weekly.read_week_summary(week)
    assert summary.fit["travel_time_mse_s2"] == 366.0 and summary.fit["trips_within_15pct_pct"] == pytest.approx(70)
    text = weekly.changes_markdown(weekly.compare_weeks(summary, None), "c")
    assert "| travel-time MSE (s²) | 366 |" in text and "351" not in text
    assert "| meso_tauff (s) | 1.38 |" in text and "| min_gap (m) | 2.3 |" in text


# --- partitions of raw GPS points --------------------------------------------------------

GPS_DAYS = [dt.date(2026, 11, 2), dt.date(2026, 11, 3), dt.date(2026, 11, 4)]


def _gps_trip(trip_id: str, day: dt.date, *, t0_s: float = 28_800.0, n: int = 10,
              id_column: str = "trip_id") -> pd.DataFrame:
    """A straight eastward trip in Adlershof: ``n`` fixes 5 s apart at 10 m/s from ``t0_s`` (s since midnight)."""
    t = t0_s + 5.0 * np.arange(n)
    lon = 13.52 + np.rad2deg(10.0 * (t - t0_s) / (gps.EARTH_RADIUS_M * np.cos(np.deg2rad(52.43))))
    return pd.DataFrame({id_column: trip_id, "date": day, "time": t, "lon": lon, "lat": 52.43})


@pytest.fixture()
def gps_feed(tmp_path):
    """A GPS feed of two trips a day on 2, 3 and 4 November 2026, one of 2 November running past midnight."""
    frames = [_gps_trip(f"g{i}{k}", day, t0_s=28_800.0 + 3600 * k) for i, day in enumerate(GPS_DAYS)
              for k in range(2)]
    frames[1] = _gps_trip("g01", GPS_DAYS[0], t0_s=86_400.0 - 20)  # 23:59:40, on into 3 November
    feed = tmp_path / "feed.parquet"
    pd.concat(frames, ignore_index=True).to_parquet(feed)
    return feed


@pytest.fixture()
def gps_partitioned(gps_feed, tmp_path):
    weekly.land_gps_partitions(gps.read_gps_table(gps_feed), tmp_path / "partitions")
    return tmp_path / "partitions"


def test_gps_partitions_are_recognised_by_their_columns_and_read_as_one_gps_table(gps_partitioned, adlershof):
    files = weekly.partition_files(gps_partitioned, "2026-W45", GPS_DAYS)
    assert [weekly.file_kind(f) for day in GPS_DAYS for f in files[day]] == ["gps"] * 3
    assert weekly.week_kind(files, "2026-W45") == "gps"
    bounds = gps.network_bounds_lonlat(adlershof.edges["shape_lonlat"])
    found = weekly.read_week(gps_partitioned, "2026-W45", GPS_DAYS, bounds_lonlat=bounds)
    assert isinstance(found, weekly.WeekGps) and found.id_column == "trip_id"
    assert sorted(found.points["trip_id"].unique()) == ["g00", "g01", "g10", "g11", "g20", "g21"]
    record = found.record()
    assert record["kind"] == "gps" and record["fixes"] == 60 and record["trips"] == 6
    assert [(p["partition"], p["fixes"], p["trips"], p["rejected"]) for p in record["partitions"]] == [
        ("date=2026-11-02", 20, 2, 0), ("date=2026-11-03", 20, 2, 0), ("date=2026-11-04", 20, 2, 0)]
    # the gathered fixes, written, are GPS points again, each trip with its own day
    gathered = gps.write_gps_points(gps_partitioned.parent / "week.parquet", found.points)
    assert gps.is_gps_points(gathered)
    again = gps.read_gps_table(gathered)
    assert len(again) == 60 and again.groupby("trip_id")["date"].min()["g01"] == GPS_DAYS[0]
    with pytest.raises(InputError, match="hold raw GPS points, not map-matched trips"):
        weekly.read_week_trips(gps_partitioned, "2026-W45", GPS_DAYS)


def test_a_week_mixing_trip_and_gps_partitions_fails_naming_both(partitioned, gps_feed):
    folder, days = partitioned
    tuesday = gps.read_gps_table(gps_feed)
    tuesday = tuesday[tuesday["trip_id"].isin(["g10", "g11"])]
    weekly.land_gps_partitions(tuesday, folder, replace=True)
    files = weekly.partition_files(folder, "2026-W45", days)
    assert [weekly.file_kind(f) for day in days for f in files[day]] == ["trips", "gps", "trips"]
    mixed = (r"week 2026-W45: partition date=2026-11-02 \(part.parquet\) holds map-matched trips .* partition "
             r"date=2026-11-03 \(part.parquet\) raw GPS points .*; the partitions of one week must all be one")
    with pytest.raises(InputError, match=mixed):
        weekly.read_week(folder, "2026-W45", days)
    # an unreadable file is neither kind: the week's own reader names it
    (folder / "date=2026-11-04" / "part.parquet").write_text("not parquet")
    assert weekly.file_kind(folder / "date=2026-11-04" / "part.parquet") is None


def test_a_gps_partition_with_another_days_fix_a_repeated_id_or_no_valid_trip_is_bad(gps_partitioned):
    folder = gps_partitioned
    extra = folder / "date=2026-11-03" / "extra.parquet"
    # a trip of 2 November in the partition of 3 November
    _gps_trip("late", GPS_DAYS[0]).to_parquet(extra)
    with pytest.raises(InputError, match=r"partition date=2026-11-03 \(.*extra.parquet\) holds GPS of another day: "
                                         r"row 0 \(trip_id='late'\) is a fix of 2026-11-02 08:00:00, its trip "
                                         r"starting on 2026-11-02 \(10 fix\(es\) in all\)"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS)
    # a trip that starts on its day but has a fix two days on
    late = _gps_trip("late", GPS_DAYS[1])
    late.loc[9, "time"] += 2 * 86_400.0
    late.to_parquet(extra)
    with pytest.raises(InputError, match=r"row 9 \(trip_id='late'\) is a fix of 2026-11-05 08:00:45"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS)
    # a trip id of another partition
    _gps_trip("g00", GPS_DAYS[1]).to_parquet(extra)
    with pytest.raises(InputError, match=r"partition date=2026-11-03 \(extra.parquet\) repeats trip_id 'g00' of "
                                         r"partition date=2026-11-02 \(part.parquet\)"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS)
    # lon and lat swapped: not one trip could be matched
    swapped = _gps_trip("swapped", GPS_DAYS[1])
    swapped[["lon", "lat"]] = swapped[["lat", "lon"]].to_numpy()
    swapped.to_parquet(extra)
    bounds = (13.50, 52.42, 13.56, 52.45)
    with pytest.raises(InputError, match=r"partition date=2026-11-03 \(.*extra.parquet\) is bad: none of its 1 GPS "
                                         r"trip_id\(s\) passed validation \(\{.fixes far outside"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS, bounds_lonlat=bounds)
    # a column missing: the GPS contract's message, naming the partition
    _gps_trip("nolat", GPS_DAYS[1]).drop(columns="lat").assign(edgy=1).to_parquet(extra)
    assert weekly.file_kind(extra) == "trips"  # no lat: not GPS, so the week mixes kinds
    with pytest.raises(InputError, match="holds map-matched trips"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS)
    _gps_trip("bad", GPS_DAYS[1]).assign(lon="east").to_parquet(extra)
    with pytest.raises(InputError, match=r"partition date=2026-11-03 is bad: .*extra.parquet: column 'lon' has type"):
        weekly.read_week(folder, "2026-W45", GPS_DAYS)


def test_a_gps_feed_lands_by_the_day_each_trip_starts_and_vehicle_traces_by_day(gps_feed, tmp_path):
    folder = tmp_path / "partitions"
    points = gps.read_gps_table(gps_feed)
    written = weekly.land_gps_partitions(points, folder)
    assert [p.parent.name for p in written] == ["date=2026-11-02", "date=2026-11-03", "date=2026-11-04"]
    # the trip past midnight stays whole, in the partition of the day it started
    monday = gps.read_gps_table(written[0])
    assert sorted(monday["trip_id"].unique()) == ["g00", "g01"] and (monday["trip_id"] == "g01").sum() == 10
    # a day delivered twice is refused, naming it, unless replaced
    with pytest.raises(InputError, match=r"date=2026-11-02 already hold data; pass --replace .*GPS points"):
        weekly.land_gps_partitions(points[points["trip_id"] == "g00"], folder)
    weekly.land_gps_partitions(points[points["trip_id"] == "g00"], folder, replace=True)
    assert set(gps.read_gps_table(written[0])["trip_id"]) == {"g00"}
    assert weekly.feed_coverage(folder)["days"] == GPS_DAYS
    # a fleet's vehicle recurs every day: its trace is cut at midnight, each day's piece named by its day
    fleet = pd.concat([_gps_trip("v1", GPS_DAYS[0], t0_s=86_400.0 - 20, id_column="vehicle_id"),
                       _gps_trip("v1", GPS_DAYS[1], t0_s=36_000.0, id_column="vehicle_id")], ignore_index=True)
    fleet.to_parquet(tmp_path / "fleet.parquet")
    landed = weekly.land_gps_partitions(gps.read_gps_table(tmp_path / "fleet.parquet"), tmp_path / "fleet")
    assert [(p.parent.name, sorted(gps.read_gps_table(p)["vehicle_id"].unique())) for p in landed] == [
        ("date=2026-11-02", ["v1@2026-11-02"]), ("date=2026-11-03", ["v1@2026-11-03"])]
    found = weekly.read_week(tmp_path / "fleet", "2026-W45", GPS_DAYS[:2])
    assert isinstance(found, weekly.WeekGps) and found.id_column == "vehicle_id"
    assert [(p["fixes"], p["vehicles"]) for p in found.partitions] == [(4, 1), (16, 1)]
