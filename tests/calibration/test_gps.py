"""The GPS-point contract: each bad-input kind rejected per trip with its reason, counted."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from calibration import gps
from calibration._errors import InputError

BOUNDS = (13.50, 52.42, 13.56, 52.45)  # about Adlershof
DAY = dt.date(2024, 3, 4)


def _trip(trip_id: str, n: int = 10, *, t0: float = 28_800.0, step_s: float = 5.0, speed_mps: float = 10.0,
          lon0: float = 13.52, lat0: float = 52.43) -> pd.DataFrame:
    """A straight eastward trip: n fixes every step_s at speed_mps."""
    t = t0 + step_s * np.arange(n)
    east_m = speed_mps * (t - t0)
    lon = lon0 + np.rad2deg(east_m / (gps.EARTH_RADIUS_M * np.cos(np.deg2rad(lat0))))
    return pd.DataFrame({"trip_id": trip_id, "date": DAY, "time": t, "lon": lon, "lat": lat0})


def _validate(frame: pd.DataFrame, tmp_path, **settings) -> gps.GpsPoints:
    path = tmp_path / "gps.parquet"
    frame.to_parquet(path)
    raw = gps.read_gps_table(path)
    return gps.validate_points(raw, BOUNDS, gps.GpsSettings(**settings))


def test_each_bad_kind_is_rejected_per_trip_with_its_reason(tmp_path):
    good = _trip("good")
    missing = _trip("missing")
    missing.loc[3, "lon"] = np.nan
    swapped = _trip("swapped")
    swapped.loc[2, "lat"] = 152.43
    far = _trip("far")
    far.loc[4, "lon"] = 13.80  # ~17 km east of the bounds
    unsorted = _trip("unsorted")
    unsorted.loc[[3, 4], "time"] = unsorted.loc[[4, 3], "time"].to_numpy()
    duplicate = _trip("duplicate")
    duplicate.loc[5, "time"] = duplicate.loc[4, "time"]
    jump = _trip("jump")
    jump.loc[5:, "lon"] += 0.02  # ~1.4 km in 5 s, and it stays there: not a lone outlier
    few = _trip("few", n=2)
    frame = pd.concat([good, missing, swapped, far, unsorted, duplicate, jump, few], ignore_index=True)

    result = _validate(frame, tmp_path)

    assert list(result.points["trip_id"].unique()) == ["good"]
    reasons = result.rejected.set_index("trip_id")["reason"].to_dict()
    assert reasons == {"missing": gps.MISSING_VALUES, "swapped": gps.OUT_OF_RANGE, "far": gps.OUTSIDE_NETWORK,
                       "unsorted": gps.UNSORTED, "duplicate": gps.DUPLICATE_TIMES, "jump": gps.IMPOSSIBLE_JUMP,
                       "few": gps.TOO_FEW_POINTS}
    assert sum(result.rejected_counts().values()) == 7
    assert result.rejected.set_index("trip_id").at["jump", "detail"].endswith("m/s (limit 70)")
    assert result.n_input_points == len(frame)


def test_a_lone_outlier_is_dropped_and_counted_not_the_trip(tmp_path):
    trip = _trip("t", n=12)
    trip.loc[6, "lat"] += 0.005  # one fix ~550 m north, its neighbours on the road
    result = _validate(trip, tmp_path)
    assert result.n_trips == 1 and result.rejected.empty
    assert result.n_outliers_dropped == 1 and len(result.points) == 11


def test_vehicle_traces_split_at_time_gaps_and_long_stops(tmp_path):
    first = _trip("x", n=10, speed_mps=15.0)
    # parked 10 minutes (fixes every 30 s at the same place), then a second trip
    last = first.iloc[-1]
    parked = pd.DataFrame({"trip_id": "x", "date": DAY, "time": last["time"] + 30.0 * np.arange(1, 21),
                           "lon": last["lon"], "lat": last["lat"]})
    second = _trip("x", n=10, t0=float(parked["time"].iloc[-1]) + 5.0, lon0=float(last["lon"]), speed_mps=15.0)
    # an hour without fixes, then a third
    third = _trip("x", n=10, t0=float(second["time"].iloc[-1]) + 3600.0)
    frame = pd.concat([first, parked, second, third], ignore_index=True).rename(columns={"trip_id": "vehicle_id"})

    result = _validate(frame, tmp_path)

    sizes = result.points.groupby("trip_id").size()
    assert list(sizes.index) == ["x_0", "x_1", "x_2"]
    assert sizes["x_2"] == 10
    # the standing fixes belong to neither trip: the first ends where the stop began
    assert sizes["x_0"] == 10 and sizes["x_1"] == 10


def test_timestamps_with_a_zone_become_local_day_and_seconds(tmp_path):
    trip = _trip("t")
    utc = pd.Timestamp("2024-03-04T07:00:00Z") + pd.to_timedelta(trip["time"] - trip["time"].iloc[0], unit="s")
    trip["time"] = utc.dt.tz_convert("Europe/Berlin")
    result = _validate(trip.drop(columns="date"), tmp_path)
    assert result.points["date"].iloc[0] == DAY
    assert result.points["time_s"].iloc[0] == pytest.approx(8 * 3600.0)  # 07:00 UTC is 08:00 in Berlin


def test_contract_errors_name_the_file_and_column(tmp_path):
    path = tmp_path / "gps.csv"
    pd.DataFrame({"trip_id": ["a"], "time": [1.0], "lon": [13.5]}).to_csv(path, index=False)
    with pytest.raises(InputError, match=r"gps.csv: missing column\(s\) \['lat'\]"):
        gps.read_gps_table(path)
    pd.DataFrame({"trip_id": ["a"], "time": ["2024-03-04 07:00"], "lon": [13.5], "lat": [52.4]}).to_csv(
        path, index=False)
    with pytest.raises(InputError, match="without a time zone"):
        gps.read_gps_table(path)
    pd.DataFrame({"trip_id": ["a"], "time": [1.0], "lon": [13.5], "lat": [52.4]}).to_csv(path, index=False)
    with pytest.raises(InputError, match="a 'date' column is needed"):
        gps.read_gps_table(path)


def test_gps_points_are_recognised_by_schema(tmp_path, trips_frame):
    points = tmp_path / "points.parquet"
    _trip("t").to_parquet(points)
    trips = tmp_path / "trips.parquet"
    trips_frame.to_parquet(trips)
    assert gps.is_gps_points(points)
    assert not gps.is_gps_points(trips)


def test_every_trip_rejected_by_the_row_checks_leaves_no_points_and_no_error(tmp_path):
    far = _trip("far")
    far["lon"] += 1.0  # the whole trip ~70 km east of the bounds
    result = _validate(far, tmp_path)
    assert result.n_trips == 0 and result.rejected_counts() == {gps.OUTSIDE_NETWORK: 1}


def test_csv_time_stamps_with_an_offset_give_local_days_and_seconds(tmp_path):
    path = tmp_path / "gps.csv"
    pd.DataFrame({"trip_id": ["a", "a"], "time": ["2024-03-04T23:59:50+01:00", "2024-03-05T00:00:05+01:00"],
                  "lon": [13.5, 13.5001], "lat": [52.43, 52.43]}).to_csv(path, index=False)
    raw = gps.read_gps_table(path)
    assert list(raw["date"]) == [DAY, DAY + dt.timedelta(days=1)]
    assert list(raw["time_s"]) == pytest.approx([86_390.0, 5.0])
