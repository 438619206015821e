"""Where the probes waited to get on: known answers on constructed trips."""

from __future__ import annotations

import datetime as dt
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.access_waits import (
    AccessTarget,
    access_targets,
    access_wait_error_s2,
    access_waits,
    compare_access_waits,
    model_access_waits,
)

INTERVALS = [(0.0, 3600.0), (3600.0, 7200.0)]
# times at the limit a 10 s, b 20 s, c 5 s
EDGES = pd.DataFrame({"length_m": [100.0, 200.0, 50.0], "speed_limit_mps": 10.0}, index=["a", "b", "c"])


def _trip(date: dt.date, depart_s: float, first_exit_s: float, first: str = "a") -> dict:
    return {"date": date, "depart_s": depart_s, "edges": [first, "c"],
            "exit_times_s": [first_exit_s, first_exit_s + 5.0]}


def _days(n: int) -> list[dt.date]:
    return [dt.date(2024, 3, 4) + dt.timedelta(days=d) for d in range(n)]


def test_waits_are_the_first_edge_time_beyond_its_free_flow_time():
    day1, day2 = _days(2)
    # edge a, first interval: day 1 waits 0 and 10 s (first-edge times 10 and 20 s, 10 s at the limit),
    # day 2 waits 100 and 140 s
    trips = pd.DataFrame([_trip(day1, 100.0, 110.0), _trip(day1, 200.0, 220.0),
                          _trip(day2, 100.0, 210.0), _trip(day2, 300.0, 450.0),
                          _trip(day2, 4000.0, 4015.0, first="b")])  # b: 15 s < 20 s free flow → 0 wait
    table = access_waits(trips, EDGES, INTERVALS, min_probes=1)
    a = table[table["edge_id"] == "a"].iloc[0]
    assert (a["interval"], a["begin_s"], a["end_s"]) == (0, 0.0, 3600.0)
    assert (a["probes"], a["days"]) == (4, 2)
    assert a["mean_wait_s"] == pytest.approx((0 + 10 + 100 + 140) / 4)
    assert a["p90_wait_s"] == pytest.approx(np.quantile([0, 10, 100, 140], 0.9))
    assert a["days_over"] == 1  # day 2's mean, 120 s, passes a minute; day 1's 5 s does not
    assert a["probe_wait_h"] == pytest.approx(250 / 3600)
    b = table[table["edge_id"] == "b"].iloc[0]
    assert (b["interval"], b["mean_wait_s"], b["days_over"]) == (1, 0.0, 0)
    assert table["edge_id"].tolist() == ["a", "b"]  # the longest total wait first


def test_few_probes_are_left_out_and_trips_outside_the_intervals_are_ignored():
    (day,) = _days(1)
    trips = pd.DataFrame([_trip(day, 100.0 + i, 150.0 + i) for i in range(3)] + [_trip(day, 9000.0, 9100.0)])
    assert access_waits(trips, EDGES, INTERVALS, min_probes=4).empty
    table = access_waits(trips, EDGES, INTERVALS, min_probes=3)
    assert table["probes"].tolist() == [3]


def test_bad_input_says_what_is_wrong():
    (day,) = _days(1)
    with pytest.raises(InputError, match="exit_times_s"):
        access_waits(pd.DataFrame({"date": [day], "depart_s": [1.0], "edges": [["a"]]}), EDGES, INTERVALS)
    with pytest.raises(InputError, match="not in the network"):
        access_waits(pd.DataFrame([_trip(day, 1.0, 20.0, first="zz")]), EDGES, INTERVALS)
    assert list(access_waits(pd.DataFrame(columns=["date", "depart_s", "edges", "exit_times_s"]), EDGES,
                             INTERVALS).columns)[:2] == ["edge_id", "interval"]


def _sim(rows: list[tuple[str, float, float, list[str], list[float]]]) -> pd.DataFrame:
    """SUMO-like trips: vehicle id, actual depart, depart delay, edges, exit times."""
    return pd.DataFrame(rows, columns=["vehicle_id", "depart_s", "depart_delay_s", "edges", "exit_times_s"])


def test_the_models_wait_is_read_from_the_scheduled_departure():
    # v1 scheduled 100 s, inserted at 190 (90 s delay), leaves a at 200: 100 s on a, 90 s beyond its 10 s
    # v2 inserted on time at 300, leaves at 310: no wait; v3 never arrived (no exit times) and v5 not
    # yet off a (SUMO's −1): neither counted
    sim = _sim([("v1", 190.0, 90.0, ["a", "c"], [200.0, 205.0]), ("v2", 300.0, 0.0, ["a"], [310.0]),
                ("v3", 400.0, 50.0, [], []), ("v4", 4000.0, 0.0, ["b"], [4030.0]),
                ("v5", 500.0, 0.0, ["a", "c"], [-1.0, -1.0])])
    table = model_access_waits(sim, EDGES, INTERVALS).set_index(["edge_id", "interval"])
    assert table.loc[("a", 0), "vehicles"] == 2
    assert table.loc[("a", 0), "mean_wait_s"] == pytest.approx(45.0)
    assert table.loc[("a", 0), "wait_h"] == pytest.approx(90 / 3600)
    assert table.loc[("b", 1), "mean_wait_s"] == pytest.approx(10.0)  # 30 s on b, 20 s at the limit
    assert list(table.reset_index().columns) == ["edge_id", "interval", "vehicles", "mean_wait_s", "p90_wait_s",
                                                 "wait_h"]
    with pytest.raises(InputError, match="record_routes"):
        model_access_waits(sim.drop(columns="exit_times_s"), EDGES, INTERVALS)


def test_compare_sets_each_models_wait_beside_the_probes_and_says_who_queued():
    days = _days(3)
    # probes at a: 200 s waits on two days of three → queued on most days; at b: no wait
    trips = pd.DataFrame([_trip(d, 100.0, 110.0 + (200.0 if k < 2 else 0.0)) for k, d in enumerate(days)]
                         + [_trip(d, 4000.0, 4010.0, first="b") for d in days])
    probes = access_waits(trips, EDGES, INTERVALS, min_probes=1)
    model = model_access_waits(_sim([("v1", 100.0, 0.0, ["a"], [120.0])]), EDGES, INTERVALS)  # 10 s at a
    queued_model = model_access_waits(_sim([("v1", 400.0, 300.0, ["a"], [410.0])]), EDGES, INTERVALS)  # 300 s
    table = compare_access_waits(probes, {"Calibrated": model, "Floor": queued_model})
    assert table["scenario"].tolist() == ["Calibrated", "Calibrated", "Floor", "Floor"]
    calibrated = table[table["scenario"] == "Calibrated"].set_index("edge_id")
    assert calibrated.loc["a", "probe_mean_wait_s"] == pytest.approx(400 / 3)
    assert calibrated.loc["a", "days_over"] == 2 and bool(calibrated.loc["a", "probes_queued"])
    assert calibrated.loc["a", "mean_wait_s"] == pytest.approx(10.0) and not calibrated.loc["a", "model_queued"]
    # no simulated vehicle left from b: no wait to read, none counted
    assert calibrated.loc["b", "vehicles"] == 0 and np.isnan(calibrated.loc["b", "mean_wait_s"])
    assert not calibrated.loc["b", "probes_queued"] and not calibrated.loc["b", "model_queued"]
    floor = table[table["scenario"] == "Floor"].set_index("edge_id")
    assert bool(floor.loc["a", "model_queued"]) and floor.loc["a", "mean_wait_s"] == pytest.approx(300.0)
    assert compare_access_waits(probes, {}).empty


def test_access_targets_keep_the_main_window_and_each_edges_free_flow_time():
    day1, day2 = _days(2)
    trips = pd.DataFrame([_trip(day1, 100.0, 150.0), _trip(day2, 200.0, 210.0), _trip(day1, 4000.0, 4040.0, "b")])
    table = access_waits(trips, EDGES, INTERVALS, min_probes=1)
    # the first interval is outside the window: only b's second-interval row is a target
    (target,) = access_targets(table, EDGES, (3600.0, 7200.0))
    assert target == AccessTarget("b", 3600.0, 7200.0, probes=1, mean_wait_s=20.0, free_flow_s=20.0)
    both = access_targets(table, EDGES, (0.0, 7200.0))
    assert [(t.edge_id, t.probes, t.mean_wait_s) for t in both] == [("a", 2, 20.0), ("b", 1, 20.0)]
    # a's two days waited 40 and 0 s beyond its 10 s: their spread comes with the target
    assert (both[0].days, both[0].daily_sd_wait_s) == (2, pytest.approx(np.std([40.0, 0.0], ddof=1)))
    with pytest.raises(InputError, match="probes"):
        access_targets(table.drop(columns="probes"), EDGES, (0.0, 7200.0))


def test_access_error_weighs_each_targets_squared_wait_error_by_its_probes():
    # the model: at a in the first hour v1 waits 90 s and v2 0 s (mean 45 s; v5 not yet off a); at b 10 s
    sim = _sim([("v1", 190.0, 90.0, ["a", "c"], [200.0, 205.0]), ("v2", 300.0, 0.0, ["a"], [310.0]),
                ("v3", 400.0, 50.0, [], []), ("v4", 4000.0, 0.0, ["b"], [4030.0]),
                ("v5", 500.0, 0.0, ["a", "c"], [-1.0, -1.0])])
    targets = [AccessTarget("a", 0.0, 3600.0, probes=30, mean_wait_s=105.0, free_flow_s=10.0),
               AccessTarget("b", 3600.0, 7200.0, probes=10, mean_wait_s=30.0, free_flow_s=20.0),
               # no model vehicle departs at c: a demand question, left out
               AccessTarget("c", 0.0, 3600.0, probes=99, mean_wait_s=500.0, free_flow_s=5.0)]
    error_s2, n = access_wait_error_s2(sim, targets)
    assert n == 2
    assert error_s2 == pytest.approx((30 * 60.0**2 + 10 * 20.0**2) / 40)
    assert access_wait_error_s2(sim, []) == (0.0, 0)
    assert access_wait_error_s2(sim, targets[2:]) == (0.0, 0)
    # a's probe days spread by 40 s over 4 days: sd² = 40² × 1.25 = 2000 s²; with σ₀ = 20 s its
    # 30 probes count 30 × 400 / 2000 = 6; b's (no spread) count all 10
    spread = [replace(targets[0], daily_sd_wait_s=40.0, days=4), targets[1]]
    assert spread[0].weight(20.0) == pytest.approx(6.0) and spread[1].weight(20.0) == 10.0
    assert spread[0].weight(None) == 30.0 and spread[0].weight(100.0) == 30.0  # within σ₀: every probe
    error_s2, n = access_wait_error_s2(sim, spread, spread_s=20.0)
    assert n == 2 and error_s2 == pytest.approx((6 * 60.0**2 + 10 * 20.0**2) / 16)
    assert access_wait_error_s2(sim, spread)[0] == pytest.approx((30 * 60.0**2 + 10 * 20.0**2) / 40)
    with pytest.raises(InputError, match="record_routes"):
        access_wait_error_s2(sim.drop(columns="edges"), targets)
