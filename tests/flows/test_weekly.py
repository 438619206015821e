"""The weekly recalibration on date partitions made from the small twin's trips.

Week 2024-W10 holds the twin's two days (Monday and Tuesday); week 2024-W11 the same trips
a week later. The first week calibrates from the configured start and becomes current; a
bad partition in the second week fails naming it and week 1 stays current; once the
partition is fixed, the second week warm-starts SPSA from week 1's calibrated parameters,
compares itself with week 1 and becomes current. A week landed from the twin's raw GPS is
matched inside the week's calibration and calibrates on the matched trips.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil

import pandas as pd
import pytest
import yaml

from calibration import gps, io, weekly
from calibration import parameters as param_space
from calibration._errors import InputError
from calibration.weekly import WeeklyConfig

pytestmark = pytest.mark.sumo


@pytest.fixture()
def weekly_case(small_twin, tmp_path):
    """Partitions for weeks 2024-W10 and 2024-W11 and a WeeklyConfig reading one week each time."""
    trips = io.read_trips(small_twin / "input" / "trips.parquet")
    assert sorted(trips["date"].unique()) == [dt.date(2024, 3, 4), dt.date(2024, 3, 5)]
    partitions = tmp_path / "partitions"
    weekly.write_partitions(trips, partitions)
    next_week = trips.assign(date=trips["date"].map(lambda d: d + dt.timedelta(days=7)))
    weekly.write_partitions(next_week, partitions)
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    config = WeeklyConfig(
        city="twin-small", partitions_dir=partitions, counts=small_twin / "input" / "counts.parquet",
        network=small_twin / "input" / "network.net.xml", root_dir=tmp_path / "weeks", weeks=1,
        weekdays=["mon", "tue"], penetration_rate=spec["penetration_rate"], seed=spec["seed"],
        # one SPSA iteration over the paper's seven (no screening), no BIC search: seconds
        supply={"max_iter": 1, "replications": 1, "screening": {"enabled": False}}, zoning={"n_zones": 8},
    )
    return config, partitions, next_week


def _current(config: WeeklyConfig) -> str:
    return json.loads((config.city_dir / "current.json").read_text())["week"]


def test_two_weeks_warm_start_and_a_bad_partition_keeps_last_week_current(prefect_harness, weekly_case):
    from flows.weekly import weekly_recalibration

    config, partitions, next_week = weekly_case
    week1 = weekly_recalibration(config.model_copy(update={"week": "2024-W10"}))
    assert week1.week == "2024-W10" and _current(config) == "2024-W10"
    w10 = config.week_dir("2024-W10")
    first = json.loads((w10 / "changes.json").read_text())
    assert first["previous_week"] is None
    assert len(first["demand"]) == 6 and all(row["this_week"] > 0 for row in first["demand"][1:5])
    assert "First calibration" in (w10 / "changes.md").read_text()
    read = json.loads((w10 / "input" / "partitions.json").read_text())
    assert [p["partition"] for p in read["partitions"]] == ["date=2024-03-04", "date=2024-03-05"]

    # a broken partition: arrival before departure in one row of Tuesday 12 March
    bad_file = partitions / "date=2024-03-12" / "part.parquet"
    good = next_week[next_week["date"] == dt.date(2024, 3, 12)].reset_index(drop=True)
    broken = good.copy()
    broken.loc[3, "arrival_s"] = broken.loc[3, "depart_s"] - 60.0
    io.write_trips(bad_file, broken)
    bad = r"week 2024-W11: partition date=2024-03-12 is bad: .*arrival_s before depart_s"
    with pytest.raises(InputError, match=bad):
        weekly_recalibration(config.model_copy(update={"week": "2024-W11"}))
    assert _current(config) == "2024-W10"
    assert not (config.week_dir("2024-W11") / "week.json").exists()

    io.write_trips(bad_file, good)
    week2 = weekly_recalibration(config.model_copy(update={"week": "2024-W11"}))
    assert week2.current["week"] == "2024-W11" and _current(config) == "2024-W11"
    w11 = config.week_dir("2024-W11")
    supply_w10 = json.loads((w10 / "supply" / "calibrated_parameters.json").read_text())
    calibrated_w10 = supply_w10["parameters"]
    run_w11 = yaml.safe_load((w11 / "config.yaml").read_text())
    assert run_w11["supply"]["initial"] == calibrated_w10  # warm start
    assert run_w11["trips"] == str(w11 / "input" / "trips.parquet")
    assert json.loads((w11 / "week.json").read_text())["warm_start_from"] == "2024-W10"
    # SPSA's first point is last week's result, in normalised units (the measured speed
    # factor is measured again this week, not calibrated)
    history = pd.read_parquet(w11 / "supply" / "spsa_history.parquet")
    names = [name for name in calibrated_w10 if name not in supply_w10["measured"]]
    assert names and "speed_factor" not in history.columns
    assert history.loc[0, names].to_numpy() == pytest.approx(param_space.to_unit(calibrated_w10, names))

    changes = json.loads((w11 / "changes.json").read_text())
    assert changes["previous_week"] == "2024-W10"
    for name, row in changes["parameters"].items():
        assert row["last_week"] == pytest.approx(calibrated_w10[name])
    # the same trips a week later: the same demand
    assert all(row["change"] == 0 for row in changes["demand"])
    assert "| parameter | last week | this week | change |" in (w11 / "changes.md").read_text()


def test_a_missing_day_fails_naming_its_partition(prefect_harness, weekly_case):
    from flows.weekly import weekly_recalibration

    config, partitions, _ = weekly_case
    shutil.rmtree(partitions / "date=2024-03-05")
    with pytest.raises(InputError, match=r"week 2024-W10: 1 of the 2 days .* date=2024-03-05 missing"):
        weekly_recalibration(config.model_copy(update={"week": "2024-W10"}))
    assert not (config.city_dir / "current.json").exists()


def test_a_week_of_gps_partitions_is_matched_then_calibrated(prefect_harness, small_twin, weekly_case, tmp_path):
    from flows.weekly import weekly_recalibration

    config, _, _ = weekly_case
    # the twin's probes' raw GPS, landed as `trajcal partitions` lands a city's daily GPS feed
    partitions = tmp_path / "gps_partitions"
    landed = weekly.land_gps_partitions(gps.read_gps_table(small_twin / "input" / "gps_points.parquet"), partitions)
    assert [p.parent.name for p in landed] == ["date=2024-03-04", "date=2024-03-05"]
    config = config.model_copy(update={"partitions_dir": partitions, "week": "2024-W10"})

    run = weekly_recalibration(config)

    w10 = run.output_dir
    assert run.current["week"] == "2024-W10" and _current(config) == "2024-W10"
    read = json.loads((w10 / "input" / "partitions.json").read_text())
    assert read["kind"] == "gps" and [p["partition"] for p in read["partitions"]] == [
        "date=2024-03-04", "date=2024-03-05"]
    assert all(p["fixes"] > 1000 and p["trips"] > 100 for p in read["partitions"])
    # the week's GPS went to the calibration as its trips, and the calibration matched it
    run_config = yaml.safe_load((w10 / "config.yaml").read_text())
    assert run_config["trips"] == str(w10 / "input" / "gps_points.parquet")
    summary = json.loads((w10 / "matching" / "matching.json").read_text())
    assert summary["points"] == read["fixes"] and summary["trips_valid"] == read["trips"]
    matched = io.read_trips(w10 / "matching" / "matched_trips.parquet")
    truth = io.read_trips(small_twin / "input" / "trips.parquet")
    assert len(matched) == summary["trips_matched"] >= 0.97 * len(truth)
    # the calibration and its comparison ran on the matched trips
    manifest = json.loads((w10 / "manifest.json").read_text())
    assert manifest["trips"] == {"observed": len(matched), "days": 2}
    changes = json.loads((w10 / "changes.json").read_text())
    assert changes["fit"]["observed_trips"]["this_week"] == len(matched)
    assert (w10 / "report.html").exists()
