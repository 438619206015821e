"""Known-answer tests of the fit metrics on hand-built trips and flows."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.metrics import (
    flow_errors,
    geh,
    geh_share,
    geh_share_by_interval,
    interval_flows,
    link_hour_flows,
    throughput,
    travel_time_errors,
    travel_time_errors_by_interval,
    trips_per_interval,
)
from calibration.simulation import SimulationResult


@pytest.fixture()
def trips() -> pd.DataFrame:
    # Entries (edge @ time): A: a@3500 b@3590 c@3700; B: b@3650 c@3800; C never inserted;
    # D: a@7250. By hour: (a,0)=1 (b,0)=1 (b,1)=1 (c,1)=2 (a,2)=1.
    return pd.DataFrame({
        "vehicle_id": ["A", "B", "C", "D"],
        "depart_s": [3500.0, 3650.0, np.nan, 7250.0],
        "edges": [["a", "b", "c"], ["b", "c"], np.nan, ["a"]],
        "exit_times_s": [[3590.0, 3700.0, 7300.0], [3800.0, 3900.0], np.nan, [7400.0]],
        "arrived": [True, True, False, True],
    })


def test_geh_known_values():
    # 2·50²/250 = 20; 2·100²/300 = 66.7; 0/0 is defined as 0.
    assert geh(150.0, 100.0) == pytest.approx(math.sqrt(20.0))
    assert geh(200.0, 100.0) == pytest.approx(math.sqrt(200.0 / 3.0))
    assert geh(0.0, 0.0) == 0.0
    assert geh(10.0, 0.0) == pytest.approx(math.sqrt(20.0))
    np.testing.assert_allclose(geh([150, 0, 200], [100, 0, 100]), [math.sqrt(20), 0, math.sqrt(200 / 3)])


def test_geh_share_counts_strictly_below_threshold():
    # GEH 4.47, 0, 8.16 → two of three below 5; a GEH equal to the threshold is not below it.
    assert geh_share([150, 0, 200], [100, 0, 100]) == pytest.approx(2 / 3)
    assert geh_share([150, 0, 200], [100, 0, 100], threshold=4) == pytest.approx(1 / 3)
    # m = 50, c = 0: GEH = sqrt(2·2500/50) = 10 exactly.
    assert geh_share([50.0], [0.0], threshold=10) == 0.0
    assert math.isnan(geh_share([], []))


def test_geh_rejects_negative_or_missing_flows():
    with pytest.raises(InputError, match="finite and >= 0"):
        geh([-1.0], [2.0])
    with pytest.raises(InputError, match="observed"):
        geh([1.0], [np.nan])


def test_link_hour_flows_entries_by_hour(trips):
    flows = link_hour_flows(trips)
    got = {(e, h): f for e, h, f in flows.itertuples(index=False)}
    assert got == {("a", 0): 1, ("a", 2): 1, ("b", 0): 1, ("b", 1): 1, ("c", 1): 2}
    assert flows["hour"].dtype.kind == "i"


def test_link_hour_flows_window_and_fixed_edges(trips):
    window = link_hour_flows(trips, begin_s=3600, end_s=7200)
    assert {(e, h): f for e, h, f in window.itertuples(index=False)} == {("b", 1): 1, ("c", 1): 2}

    grid = link_hour_flows(trips, edges=["c", "a", "z"], begin_s=0, end_s=3 * 3600)
    assert grid["edge_id"].tolist() == ["a"] * 3 + ["c"] * 3 + ["z"] * 3
    assert grid["hour"].tolist() == [0, 1, 2] * 3
    assert grid["flow"].tolist() == [1, 0, 1, 0, 2, 0, 0, 0, 0]


def test_link_hour_flows_other_period(trips):
    # Half-hour periods: a@3500 → 1, b@3590 → 1, b@3650 c@3700 c@3800 → 2, a@7250 → 4.
    flows = link_hour_flows(trips, period_s=1800)
    assert {(e, h): f for e, h, f in flows.itertuples(index=False)} == {
        ("a", 1): 1, ("b", 1): 1, ("b", 2): 1, ("c", 2): 2, ("a", 4): 1}


def test_link_hour_flows_skips_unreached_edges():
    # SUMO marks edges it never left with -1: the edge after one is not entered.
    trips = pd.DataFrame({"depart_s": [0.0], "edges": [["a", "b", "c"]], "exit_times_s": [[10.0, -1.0, -1.0]]})
    flows = link_hour_flows(trips)
    assert flows[["edge_id", "flow"]].values.tolist() == [["a", 1.0], ["b", 1.0]]


def test_interval_flows_sum_and_hourly_rate():
    flows = pd.DataFrame({"edge_id": ["c", "c", "c", "d"], "hour": [1, 2, 5, 0], "flow": [2.0, 3.0, 7.0, 4.0]})
    result = interval_flows(flows, intervals_s=[(0, 7200), (7200, 10800)])
    by = result.set_index(["edge_id", "interval"])
    assert by.loc[("c", 0), "flow"] == 2 and by.loc[("c", 0), "flow_vph"] == 1  # 2 veh in 2 h
    assert by.loc[("c", 1), "flow"] == 3 and by.loc[("c", 1), "flow_vph"] == 3
    assert by.loc[("d", 0), "flow"] == 4 and by.loc[("d", 1), "flow"] == 0  # every interval listed
    assert len(result) == 4  # hour 5 is in no interval


def test_geh_share_by_interval_fills_missing_link_hours_with_zero():
    sim = pd.DataFrame({"edge_id": ["a", "a", "b"], "hour": [7, 8, 7], "flow": [150.0, 200.0, 10.0]})
    obs = pd.DataFrame({"edge_id": ["a", "a", "c"], "hour": [7, 8, 8], "flow": [100.0, 100.0, 3.0]})
    # h7: a 4.47 ✓, b (10 vs 0) 4.47 ✓; h8: a 8.16 ✗, c (0 vs 3) 2.45 ✓.
    result = geh_share_by_interval(sim, obs, intervals_s=[(7 * 3600, 8 * 3600), (8 * 3600, 9 * 3600)])
    assert result["interval"].tolist() == [0, 1, -1]
    assert result["geh_share"].tolist() == pytest.approx([1.0, 0.5, 0.75])
    assert result["n"].tolist() == [2, 2, 4]


def test_flow_errors_known_answer():
    # residuals 0, 0, −2; mean observed 8/3; Σ(c − c̄)² = 78/9 → R² = 1 − 4·9/78.
    result = flow_errors([1, 2, 3], [1, 2, 5])
    assert result["rmse"] == pytest.approx(math.sqrt(4 / 3))
    assert result["mae"] == pytest.approx(2 / 3)
    assert result["r2"] == pytest.approx(1 - 36 / 78)
    assert result["n"] == 3
    assert flow_errors([1, 2], [1, 2])["r2"] == 1.0


def test_throughput_of_trip_table_and_simulation_result(trips):
    assert throughput(trips) == 0.75
    # SUMO's summary counts the loaded vehicles; the trip table says which arrived.
    result = SimulationResult(trips=trips, summary={"loaded": 5.0, "arrived": 3.0})
    assert throughput(result) == pytest.approx(3 / 5)
    with pytest.raises(InputError):
        throughput([1, 2])


def test_trips_per_interval():
    counts = trips_per_interval([0, 10, 3600, 7000, 9000], intervals_s=[(0, 3600), (3600, 7200)], n_days=2)
    assert counts.tolist() == [1.0, 1.0]  # 9000 s is outside both


def test_travel_time_errors_known_answer():
    # pairs (110, 100), (90, 100), (130, 100); the NaN one did not arrive.
    result = travel_time_errors([110, 90, 130, np.nan], [100, 100, 100, 100])
    assert result["mse_s2"] == pytest.approx((100 + 100 + 900) / 3)
    assert result["mape"] == pytest.approx(0.5 / 3)
    assert result["within15_share"] == pytest.approx(2 / 3)
    assert result["n"] == 3


def test_travel_time_errors_match_series_by_id():
    observed = pd.Series([100.0, 200.0, 50.0], index=["t1", "t2", "t3"])
    simulated = pd.Series([230.0, 100.0, 99.0], index=["t2", "t1", "other"])  # t3 not simulated
    result = travel_time_errors(simulated, observed)
    assert result["n"] == 2
    assert result["mse_s2"] == pytest.approx((0 + 900) / 2)
    assert result["within15_share"] == 1.0  # 30/200 = 0.15 counts as within


def test_travel_time_errors_by_interval():
    observed = pd.Series([100.0, 100.0, 100.0], index=["a", "b", "c"])
    simulated = pd.Series([110.0, 150.0, 100.0], index=["a", "b", "c"])
    depart = pd.Series([100.0, 4000.0, 5000.0], index=["a", "b", "c"])
    result = travel_time_errors_by_interval(simulated, observed, depart, intervals_s=[(0, 3600), (3600, 7200)])
    assert result["interval"].tolist() == [0, 1, -1]
    assert result["mse_s2"].tolist() == pytest.approx([100.0, 1250.0, 2600 / 3])
    assert result["n"].tolist() == [1, 2, 3]
    assert result["within15_share"].tolist() == pytest.approx([1.0, 0.5, 2 / 3])
