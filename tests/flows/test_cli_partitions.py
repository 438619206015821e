"""`trajcal partitions` on a daily GPS feed: landed by day, a day twice refused, one kind at a time."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd

from calibration import gps, io, weekly
from flows.cli import main


def _fixes(trip_id: str, start: str, n: int = 10) -> pd.DataFrame:
    """``n`` fixes 5 s apart eastward through Adlershof from ``start`` (an ISO time with offset)."""
    times = pd.date_range(pd.Timestamp(start), periods=n, freq="5s")
    east_m = 10.0 * 5.0 * np.arange(n)
    lon = 13.52 + np.rad2deg(east_m / (gps.EARTH_RADIUS_M * np.cos(np.deg2rad(52.43))))
    return pd.DataFrame({"trip_id": trip_id, "time": times.map(lambda t: t.isoformat()), "lon": lon, "lat": 52.43})


def test_a_csv_gps_feed_lands_in_its_days_partitions(tmp_path, capsys, trips_frame):
    feed = tmp_path / "feed.csv"
    pd.concat([_fixes("a", "2026-11-02T08:00:00+01:00"), _fixes("b", "2026-11-02T23:59:50+01:00"),
               _fixes("c", "2026-11-03T08:00:00+01:00")]).to_csv(feed, index=False)
    out = tmp_path / "partitions"

    assert main(["partitions", str(feed), "--out", str(out), "--weeks", "1"]) == 0

    printed = capsys.readouterr().out
    assert "date=2026-11-02: 20 GPS fixes of 2 trips" in printed  # b runs past midnight, whole
    assert "date=2026-11-03: 10 GPS fixes of 1 trips" in printed
    assert "2 day(s) in 1 ISO week(s)" in printed and "set week: 2026-W45, weeks: 1, max_missing_days: 3" in printed
    found = weekly.read_week(out, "2026-W45", [dt.date(2026, 11, 2), dt.date(2026, 11, 3)])
    assert isinstance(found, weekly.WeekGps) and [p["trips"] for p in found.partitions] == [2, 1]

    # the same day again: refused unless replaced
    assert main(["partitions", str(feed), "--out", str(out)]) == 2
    assert "--replace" in capsys.readouterr().err
    assert main(["partitions", str(feed), "--out", str(out), "--replace"]) == 0
    # trips and GPS in one delivery: refused, naming both files
    trips_file = io.write_trips(tmp_path / "trips.parquet", trips_frame)
    assert main(["partitions", str(feed), str(trips_file), "--out", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "feed.csv holds raw GPS points and" in err and "trips.parquet map-matched trips" in err
    assert not (tmp_path / "other").exists()
    # a CSV is GPS or nothing: a missing column is named as the GPS contract names it
    _fixes("d", "2026-11-04T08:00:00+01:00").drop(columns="lat").to_csv(tmp_path / "nolat.csv", index=False)
    assert main(["partitions", str(tmp_path / "nolat.csv"), "--out", str(out)]) == 2
    assert "nolat.csv: missing column(s) ['lat']" in capsys.readouterr().err
