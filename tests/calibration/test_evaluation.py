"""Stage 10's figures against hand-computed values on a constructed run of seven vehicles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from calibration import supply
from calibration._errors import InputError
from calibration.access_waits import AccessTarget
from calibration.evaluation import comparison_table, edge_errors, evaluate_scenario, interval_label, main_window
from calibration.simulation import SimulationResult
from calibration.spsa import Evaluation
from calibration.supply import UNFINISHED_PENALTY_S, LossTerms, travel_time_loss, wasserstein2_s2

# Three one-hour intervals: warm-up, one main interval, cool-down; the day ends at 3 h,
# so a trip completes if it arrives by 3 h + 1 h grace = 14,400 s.
INTERVALS = [(0.0, 3600.0), (3600.0, 7200.0), (7200.0, 10800.0)]
LENGTHS = {"a": 100.0, "b": 200.0}
NAN = float("nan")


def _sim() -> SimulationResult:
    # vehicle, depart, arrival, travel time, route length, arrived, edges, exit times
    rows = [
        ("p1", 4000.0, 4120.0, 120.0, 290.0, True, ["a", "b"], [4050.0, 4120.0]),
        ("p2", 5000.0, 5180.0, 180.0, 200.0, True, ["b"], [5180.0]),
        ("p3", 6000.0, NAN, NAN, 50.0, False, ["a"], [-1.0]),  # still driving at the end
        ("p4", 1000.0, 1080.0, 80.0, 100.0, True, ["a"], [1080.0]),  # warm-up: not in the MSE
        ("v1", 500.0, 600.0, 100.0, 200.0, True, ["b"], [600.0]),
        ("v2", 8000.0, 15000.0, 7000.0, 100.0, True, ["a"], [15000.0]),  # arrives after the day
        # v3 was never inserted: SUMO writes no tripinfo for it
    ]
    trips = pd.DataFrame(rows, columns=["vehicle_id", "depart_s", "arrival_s", "travel_time_s",
                                        "route_length_m", "arrived", "edges", "exit_times_s"])
    trips["time_loss_s"] = 0.0
    trips["depart_delay_s"] = 0.0
    summary = {"loaded": 7.0, "inserted": 6.0, "teleports": 2.0, "arrived": 5.0,
               "total_travel_time_s": float(trips["travel_time_s"].sum())}
    return SimulationResult(trips=trips, summary=summary)


def _vehicles() -> pd.DataFrame:
    return pd.DataFrame({
        "vehicle_id": ["p1", "p2", "p3", "p4", "v1", "v2", "v3"],
        "depart_s": [4000.0, 5000.0, 6000.0, 1000.0, 500.0, 8000.0, 9000.0],
        "interval": [1, 1, 1, 0, 0, 2, 2],
        "is_probe": [True, True, True, True, False, False, False],
        "edges": [["a", "b"], ["b"], ["a"], ["a"], ["b"], ["a"], ["b"]],
    })


def _observed() -> pd.DataFrame:
    return pd.DataFrame({"vehicle_id": ["p1", "p2", "p3", "p4"],
                         "depart_s": [4000.0, 5000.0, 6000.0, 1000.0],
                         "observed_s": [100.0, 200.0, 50.0, 80.0]})


def _counts() -> pd.DataFrame:
    return pd.DataFrame({
        "edge_id": ["a", "b", "a", "a"],
        "begin_s": [3600.0, 3600.0, 7200.0, 0.0],
        "end_s": [7200.0, 7200.0, 9000.0, 1800.0],  # the third window is half an hour
        "count": [2.0, 20.0, 4.0, 50.0],
        "weight": [1.0, 1.0, 1.0, 0.0],  # weight 0: not compared
    })


@pytest.fixture()
def fit():
    return evaluate_scenario(_sim(), _observed(), _counts(), _vehicles(), INTERVALS, edge_length_m=LENGTHS)


def test_throughput_shares(fit):
    assert fit.n_trips == 7
    assert fit.loaded_share == pytest.approx(1.0)
    assert fit.inserted_share == pytest.approx(6 / 7)  # v3 never entered
    assert fit.throughput == pytest.approx(4 / 7)  # p1, p2, p4, v1; v2 arrives after 4 h
    assert fit.horizon_s == 14_400.0
    assert fit.teleports == 2.0


def test_travel_time_figures_over_completed_main_trips(fit):
    # main interval: p1 (120 vs 100), p2 (180 vs 200); p3 did not arrive; p4 is warm-up
    assert fit.n_tagged == 3 and fit.n_compared == 2
    assert fit.mse_s2 == pytest.approx((20**2 + 20**2) / 2)
    assert fit.rmse_s == pytest.approx(20.0)
    assert fit.mape == pytest.approx((0.2 + 0.1) / 2)
    assert fit.within_15pct == pytest.approx(0.5)  # p2 within 10%, p1 off by 20%
    assert fit.mean_simulated_s == pytest.approx(150.0)
    assert fit.mean_observed_s == pytest.approx(150.0)


def test_loss_is_spsas_with_the_unfinished_trip_charged_the_penalty(fit):
    # p3 did not arrive: it costs UNFINISHED_PENALTY_S of error, whatever the run's end
    assert fit.loss_s2 == pytest.approx((20**2 + 20**2 + UNFINISHED_PENALTY_S**2) / 3)
    other = travel_time_loss(_sim(), _observed(), window_s=(3600.0, 7200.0), unfinished_penalty_s=600.0)
    assert other.mse_s2 == pytest.approx((20**2 + 20**2 + 600.0**2) / 3)
    assert other.n_unfinished == 1


def test_geh_on_hourly_flows_of_counted_windows(fit):
    counts = fit.counts.set_index(["edge_id", "begin_s"])
    assert len(counts) == 3  # the weight-0 window is left out
    # a, 1-2 h: entered by p1 (departs on it) and p3 → 2 against 2
    assert counts.loc[("a", 3600.0), "simulated"] == 2
    assert counts.loc[("a", 3600.0), "geh"] == pytest.approx(0.0)
    # b, 1-2 h: entered by p1 when it leaves a (4050 s) and p2 → 2 against 20
    assert counts.loc[("b", 3600.0), "simulated"] == 2
    assert counts.loc[("b", 3600.0), "geh"] == pytest.approx(math.sqrt(2 * 18**2 / 22))
    # a, 2-2.5 h: v2 → 1 vehicle in half an hour = 2 veh/h against 8 veh/h
    assert counts.loc[("a", 7200.0), "simulated"] == 1
    assert counts.loc[("a", 7200.0), "geh"] == pytest.approx(math.sqrt(2 * 6**2 / 10))
    assert fit.geh_share_below_5 == pytest.approx(2 / 3)
    assert fit.n_count_windows == 3


def test_by_interval(fit):
    rows = fit.by_interval.set_index("interval")
    assert rows["label"].tolist() == ["00:00-01:00", "01:00-02:00", "02:00-03:00"]
    assert rows["main"].tolist() == [False, True, False]
    assert rows["n_trips"].tolist() == [2, 3, 2]
    assert rows["throughput"].tolist() == pytest.approx([1.0, 2 / 3, 0.0])
    assert rows["inserted_share"].tolist() == pytest.approx([1.0, 1.0, 0.5])
    assert rows.loc[1, "mse_s2"] == pytest.approx(400.0)
    assert rows.loc[0, "mse_s2"] == pytest.approx(0.0)  # p4: 80 against 80
    assert np.isnan(rows.loc[2, "mse_s2"])  # no tagged trip
    assert rows["geh_share_below_5"].tolist()[1:] == pytest.approx([0.5, 1.0])
    assert np.isnan(rows.loc[0, "geh_share_below_5"])


def test_per_trip_table(fit):
    trips = fit.trips.set_index("vehicle_id")
    # both lengths are summed edge lengths (a + b); SUMO's routeLength is kept beside them
    assert trips.loc["p1", "observed_length_m"] == 300.0
    assert trips.loc["p1", "simulated_length_m"] == 300.0
    assert trips.loc["p1", "sumo_route_length_m"] == 290.0
    assert trips.loc["p1", "observed_speed_mps"] == pytest.approx(3.0)
    assert trips.loc["p1", "simulated_speed_mps"] == pytest.approx(300 / 120)
    assert not trips.loc["p3", "arrived"] and np.isnan(trips.loc["p3", "simulated_s"])
    assert sorted(fit.trip_length_m) == [100.0, 100.0, 200.0, 200.0, 300.0]


def test_edge_errors_of_the_fit_are_over_the_compared_trips(fit):
    # p1 (a, b) is 20 s slow, p2 (b) 20 s fast; p3 did not arrive, p4 is in the warm-up
    edges = fit.edges.set_index("edge_id")
    # a: half the squared error on half the trips, b: all of it on all: no excess, ties by edge id
    assert list(fit.edges["edge_id"]) == ["a", "b"]
    assert edges.loc["a", "n_trips"] == 1 and edges.loc["b", "n_trips"] == 2
    assert edges.loc["a", "mean_error_s"] == pytest.approx(20.0) and edges.loc["b", "mean_error_s"] == 0.0
    assert edges["counted"].all()


def test_edge_errors_hand_computed():
    # squared errors 900, 100, 0, 400: total 1,400 over four trips
    trips = pd.DataFrame({"vehicle_id": ["t1", "t2", "t3", "t4", "t5"],
                          "observed_s": [100.0, 100.0, 100.0, 100.0, 100.0],
                          "simulated_s": [130.0, 90.0, 100.0, 80.0, 500.0]})
    routes = pd.Series({"t1": ["x", "y"], "t2": ["y", "z"], "t3": ["z"], "t4": ["x", "x", "w"]})  # t5: no route
    table = edge_errors(trips, routes, counted_edges=["z"])
    assert list(table["edge_id"]) == ["x", "y", "w", "z"]  # by excess share
    row = table.set_index("edge_id")
    assert row.loc["x", "n_trips"] == 2  # t4 drives x twice: once
    assert row.loc["x", "trip_share"] == 0.5
    assert row.loc["x", "error_share"] == pytest.approx(1300 / 1400)
    assert row.loc["x", "excess_share"] == pytest.approx(1300 / 1400 - 0.5)
    assert row.loc["x", "mse_s2"] == pytest.approx(650.0) and row.loc["x", "mean_error_s"] == pytest.approx(5.0)
    assert row.loc["y", "error_share"] == pytest.approx(1000 / 1400) and row.loc["y", "mean_error_s"] == 10.0
    assert row.loc["w", "trip_share"] == 0.25 and row.loc["w", "mean_error_s"] == -20.0
    assert row.loc["z", "excess_share"] == pytest.approx(100 / 1400 - 0.5) and row.loc["z", "mse_s2"] == 50.0
    assert list(table["counted"]) == [False, False, False, True]


def test_edge_errors_of_a_perfect_fit_are_empty():
    trips = pd.DataFrame({"vehicle_id": ["t1"], "observed_s": [100.0], "simulated_s": [100.0]})
    table = edge_errors(trips, pd.Series({"t1": ["x"]}))
    assert table.empty and "excess_share" in table.columns


def test_a_wait_to_enter_the_network_counts_in_the_simulated_trip_time():
    # p1 waited 10 s for room on its first edge: 130 s from its scheduled departure, as a probe records it
    sim = _sim()
    trips = sim.trips.copy()
    trips.loc[trips["vehicle_id"] == "p1", "depart_delay_s"] = 10.0
    fit = evaluate_scenario(SimulationResult(trips=trips, summary=sim.summary), _observed(), _counts(),
                            _vehicles(), INTERVALS, edge_length_m=LENGTHS)
    assert fit.trips.set_index("vehicle_id").loc["p1", "simulated_s"] == 130.0
    assert fit.mse_s2 == pytest.approx((30.0**2 + 20.0**2) / 2)
    loss = travel_time_loss(SimulationResult(trips=trips, summary=sim.summary), _observed(), window_s=(3600.0, 7200.0))
    assert loss.mean_simulated_s == pytest.approx((130.0 + 180.0 + 50.0 + UNFINISHED_PENALTY_S) / 3)  # p3 unfinished


def test_a_scheduled_departure_with_a_wait_is_scored_from_the_schedule_on_constructed_trips():
    # p2 was scheduled at 5,000 s and waited 60 s for room on its first edge; SUMO's duration
    # (180 s) starts at the insertion, the probe's 240 s at the schedule: no error once the wait counts
    sim = _sim()
    trips = sim.trips.copy()
    at = trips["vehicle_id"] == "p2"
    trips.loc[at, ["depart_s", "arrival_s", "depart_delay_s"]] = [5060.0, 5240.0, 60.0]
    observed = _observed()
    observed.loc[observed["vehicle_id"] == "p2", "observed_s"] = 240.0
    run = SimulationResult(trips=trips, summary=sim.summary)
    fit = evaluate_scenario(run, observed, _counts(), _vehicles(), INTERVALS, edge_length_m=LENGTHS)
    table = fit.trips.set_index("vehicle_id")
    assert table.loc["p2", "simulated_s"] == 240.0 and table.loc["p2", "observed_s"] == 240.0
    assert fit.mse_s2 == pytest.approx(20.0**2 / 2)  # p1's 20 s only
    assert travel_time_loss(run, observed, window_s=(3600.0, 7200.0)).mse_s2 == pytest.approx(
        (20.0**2 + 0.0 + UNFINISHED_PENALTY_S**2) / 3)


def test_a_slow_trip_is_scored_and_the_papers_rule_has_its_own_row():
    # p2 crawled (flagged slow by cleaning): it counts in the MSE, the loss and the table's
    # first rows; the paper's rule leaves it out in rows of their own and, if chosen, in the loss
    observed = _observed().assign(slow=[False, True, False, False], observed_s=[100.0, 150.0, 50.0, 80.0])
    fit = evaluate_scenario(_sim(), observed, _counts(), _vehicles(), INTERVALS, edge_length_m=LENGTHS)
    assert fit.n_compared == 2 and fit.n_slow == 1
    assert fit.mse_s2 == pytest.approx((20.0**2 + 30.0**2) / 2)
    assert fit.mse_s2_paper_rule == pytest.approx(20.0**2)
    window = (3600.0, 7200.0)
    assert travel_time_loss(_sim(), observed, window_s=window).n_trips == 3
    paper = travel_time_loss(_sim(), observed, window_s=window, terms=LossTerms(score_slow=False))
    assert paper.n_trips == 2 and paper.mse_s2 == pytest.approx((20.0**2 + UNFINISHED_PENALTY_S**2) / 2)
    table = comparison_table({"Calibrated": fit, "Baseline 1": fit})
    assert table["Scenario"].tolist() == ["Calibrated", "Baseline 1", "Calibrated (paper's rule)",
                                          "Baseline 1 (paper's rule)"]
    assert table["MSE (travel time, s²)"].tolist() == pytest.approx([650.0, 650.0, 400.0, 400.0])
    assert table["Trips compared"].tolist() == [2, 2, 1, 1]
    assert supply.observed_travel_times(pd.DataFrame({
        "vehicle_id": ["a", "b"], "depart_s": [0.0, 10.0], "arrival_s": [5.0, 20.0], "slow": [True, False],
    }))["slow"].tolist() == [True, False]


def test_run_without_routes_has_no_geh():
    sim = _sim()
    bare = SimulationResult(trips=sim.trips.drop(columns=["edges", "exit_times_s"]), summary=sim.summary)
    fit = evaluate_scenario(bare, _observed(), _counts(), _vehicles(), INTERVALS, edge_length_m=LENGTHS)
    assert np.isnan(fit.geh_share_below_5) and fit.counts["geh"].isna().all()
    assert fit.mse_s2 == pytest.approx(400.0)
    assert fit.trips.set_index("vehicle_id").loc["p1", "simulated_length_m"] == 290.0  # SUMO's routeLength


def test_tagged_trips_missing_from_the_run_are_an_error():
    observed = _observed().assign(vehicle_id=["x1", "x2", "x3", "x4"])
    with pytest.raises(InputError, match="tagged probe vehicles"):
        evaluate_scenario(_sim(), observed, _counts(), _vehicles(), INTERVALS, edge_length_m=LENGTHS)


def test_comparison_table_has_the_papers_columns_first(fit):
    table = comparison_table({"Baseline 1": fit, "Calibrated": fit, "Mine": fit})
    assert list(table.columns[:5]) == ["Scenario", "Network flow", "Link and node capacity",
                                       "System throughput (trips)", "MSE (travel time, s²)"]
    assert table["Scenario"].tolist() == ["Baseline 1", "Calibrated", "Mine"]
    assert table["Network flow"].tolist() == ["Up-sampling", "Network flow estimation", ""]
    assert table["MSE (travel time, s²)"].tolist() == pytest.approx([400.0] * 3)
    assert {"MAPE", "Within 15%", "GEH < 5 share", "Inserted share"} <= set(table.columns)


def test_interval_helpers():
    assert interval_label(7 * 3600, 10 * 3600) == "07:00-10:00"
    assert main_window([(0, 7), (7, 10), (10, 24)]) == (7.0, 10.0)
    with pytest.raises(InputError, match="three"):
        main_window([(0, 12), (12, 24)])


def test_interval_mean_term_adds_each_main_intervals_squared_mean_error():
    # p1 +20 s and p2 −20 s (1-2 h); p3 unfinished, charged 600 s (also 1-2 h); p4 departs in the warm-up.
    plain = travel_time_loss(_sim(), _observed(), window_s=(3600.0, 7200.0), unfinished_penalty_s=600.0)
    assert plain.interval_bias_s2 == 0.0 and plain.loss_s2 == pytest.approx(plain.mse_s2)
    halves = ((0.0, 3600.0), (3600.0, 5400.0), (5400.0, 7200.0))
    weighted = travel_time_loss(_sim(), _observed(), window_s=(3600.0, 7200.0), unfinished_penalty_s=600.0,
                                terms=LossTerms(intervals_s=halves, interval_mean_weight=10.0))
    # Only intervals inside the window count, each alike. 1:00-1:30: p1 and p2, mean
    # error 0; 1:30-2:00: p3 alone, 600 s.
    assert weighted.interval_bias_s2 == pytest.approx((0.0 + 600.0**2) / 2)
    assert weighted.loss_s2 == pytest.approx(plain.mse_s2 + 10.0 * weighted.interval_bias_s2)
    assert weighted.mse_s2 == pytest.approx(plain.mse_s2)


def test_measured_parameters_leave_spsa_the_rest():
    names = ["meso_tauff", "speed_factor", "speed_dev", "min_gap"]
    assert supply.measured_parameters(names, {"speed_factor": 0.9025, "speed_dev": 0.19}) == (
        ("meso_tauff", "min_gap"), {"speed_factor": 0.9025, "speed_dev": 0.19})
    # clipped to the bounds (speed_factor [0.7, 1.3], speed_dev [0, 0.3]); no measure or not
    # calibrated: SPSA keeps it
    assert supply.measured_parameters(names, {"speed_factor": 0.4, "speed_dev": 0.5})[1] == {
        "speed_factor": 0.7, "speed_dev": 0.3}
    assert supply.measured_parameters(names, {"speed_factor": float("nan"), "speed_dev": 0.2}) == (
        ("meso_tauff", "speed_factor", "min_gap"), {"speed_dev": 0.2})
    assert supply.measured_parameters(["min_gap"], {"speed_factor": 0.9}) == (("min_gap",), {})


def test_calibrated_values_are_the_answer_with_the_measured_parameters():
    from calibration.spsa import spsa_minimize

    def batch(points):
        return [Evaluation(loss=float(np.sum((p - 0.3) ** 2)) * 1e4, total_travel_time_s=1.0) for p in points]

    result = spsa_minimize(batch, np.array([0.5, 0.5]), names=["meso_tauff", "min_gap"], max_iter=3, tol=0.0, seed=0)
    values = supply.calibrated_values(result, {"speed_factor": 0.9})
    assert values["speed_factor"] == 0.9 and set(values) == {"meso_tauff", "min_gap", "speed_factor"}
    assert values == supply.SupplyProblem(("meso_tauff", "min_gap"), fixed={"speed_factor": 0.9}).values(result.x)
    with pytest.raises(InputError, match="both calibrated and fixed"):
        supply.calibrated_values(result, {"min_gap": 2.0})


def test_each_spsa_iteration_has_its_own_seed_never_the_scoring_one():
    seeds = [supply.iteration_seed(seed, k) for seed in (0, 1, 2) for k in range(25)]
    assert len(set(seeds)) == len(seeds)
    assert all(supply.iteration_seed(seed, k) != seed for seed in (0, 1, 2) for k in range(25))


def test_own_replication_seeds_are_apart_from_every_other_seed_of_the_run():
    own = [supply.iteration_seed(seed, k, r) for seed in (0, 1, 2) for k in range(25) for r in range(4)]
    assert len(set(own)) == len(own)
    assert [supply.iteration_seed(3, k, 0) for k in range(5)] == [supply.iteration_seed(3, k) for k in range(5)]
    for seed in (0, 1, 2):  # none is a seed the same run uses elsewhere: scoring, verification, screening
        run = {seed} | {supply.verification_seed(seed, r) for r in range(5)}
        run |= {supply.screening_seed(seed, r) for r in range(5)}
        assert not run & {supply.iteration_seed(seed, k, r) for k in range(25) for r in range(4)}
    with pytest.raises(ValueError, match="replication"):
        supply.iteration_seed(0, 0, -1)


def test_distribution_term_sees_the_size_of_a_queue_not_which_trip_met_it():
    window, halves = (3600.0, 7200.0), ((3600.0, 5400.0), (5400.0, 7200.0))
    # The run gives p1 120 s and p2 180 s. Observed the other way round, the run's spread
    # of trip times is the probes' exactly: the MSE charges both trips, the distance nothing.
    swapped = _observed().assign(observed_s=[180.0, 120.0, 50.0, 80.0])
    loss = travel_time_loss(_sim(), swapped, window_s=window, unfinished_penalty_s=600.0,
                            terms=LossTerms(intervals_s=halves, distribution_weight=2.0))
    # 1:00-1:30 alike; 1:30-2:00: p3 unfinished, 650 s against 50 s.
    assert loss.distribution_s2 == pytest.approx((0.0 + 600.0**2) / 2)
    assert loss.mse_s2 == pytest.approx((60.0**2 + 60.0**2 + 600.0**2) / 3)
    assert loss.loss_s2 == pytest.approx(loss.mse_s2 + 2.0 * loss.distribution_s2)
    # A queue the model misses: the probes' slow trip (400 s) has no counterpart.
    queued = _observed().assign(observed_s=[120.0, 400.0, 50.0, 80.0])
    missed = travel_time_loss(_sim(), queued, window_s=window, unfinished_penalty_s=600.0,
                              terms=LossTerms(intervals_s=halves))
    assert missed.distribution_s2 == pytest.approx((220.0**2 / 2 + 600.0**2) / 2)
    assert missed.loss_s2 == pytest.approx(missed.mse_s2)  # weight 0: the paper's loss


def test_access_term_adds_the_weighted_wait_error_to_the_loss():
    window = (3600.0, 7200.0)
    # p1 departs at a at 4000 and leaves it at 4050: 40 s beyond its 10 s; every probe day's 100 s.
    # p3 has not left a (exit time −1): not counted
    target = AccessTarget("a", 3600.0, 7200.0, probes=50, mean_wait_s=100.0, free_flow_s=10.0)
    terms = LossTerms(access_weight=3.0, access_targets=(target,))
    assert terms.needs_routes and not LossTerms(access_targets=(target,)).needs_routes
    loss = travel_time_loss(_sim(), _observed(), window_s=window, unfinished_penalty_s=600.0, terms=terms)
    assert loss.access_wait_s2 == pytest.approx(60.0**2)
    assert loss.loss_s2 == pytest.approx(loss.mse_s2 + 3.0 * 60.0**2)
    off = travel_time_loss(_sim(), _observed(), window_s=window, unfinished_penalty_s=600.0,
                           terms=LossTerms(access_targets=(target,)))
    assert off.access_wait_s2 == 0.0 and off.loss_s2 == off.mse_s2


def test_typical_day_targets_take_every_probe_days_trips():
    # Two days: the 1-2 h interval's trips take 100 and 300 s on day 1, 200 s on day 2.
    trips = pd.DataFrame({"date": ["d1", "d1", "d2", "d2"], "depart_s": [3700.0, 4000.0, 5000.0, 9000.0],
                          "arrival_s": [3800.0, 4300.0, 5200.0, 9100.0], "slow": [False, True, False, False]})
    first, second = supply.typical_day_targets(trips, [(3600.0, 7200.0), (7200.0, 10800.0)], n_quantiles=3)
    assert (first.mean_s, first.n_trips, first.n_days) == (200.0, 3, 2)
    assert first.quantiles_s == pytest.approx(np.quantile([100.0, 200.0, 300.0], [1 / 6, 0.5, 5 / 6]))
    assert (second.mean_s, second.n_days) == (100.0, 1)
    # the paper's rule leaves the slow trip out here too; an interval without trips has no target
    paper = supply.typical_day_targets(trips, [(3600.0, 7200.0), (0.0, 3600.0)], score_slow=False)
    assert len(paper) == 1 and paper[0].mean_s == 150.0
    with pytest.raises(InputError, match="date"):
        supply.typical_day_targets(trips.drop(columns="date"), [(3600.0, 7200.0)])


def test_interval_terms_fit_the_typical_day_when_given_its_targets():
    window, halves = (3600.0, 7200.0), ((3600.0, 5400.0), (5400.0, 7200.0))
    # The run gives p1 120 s and p2 180 s (1:00-1:30); p3 unfinished, charged 50 + 600 s.
    # Every probe day's trips of 1:00-1:30 took 200 s on average, spread 100-300 s.
    typical = supply.IntervalTarget(3600.0, 5400.0, mean_s=200.0, quantiles_s=(100.0, 300.0), n_trips=40, n_days=5)
    terms = LossTerms(intervals_s=halves, interval_mean_weight=1.0, distribution_weight=1.0, targets=(typical,))
    loss = travel_time_loss(_sim(), _observed(), window_s=window, unfinished_penalty_s=600.0, terms=terms)
    own = travel_time_loss(_sim(), _observed(), window_s=window, unfinished_penalty_s=600.0,
                           terms=dataclasses.replace(terms, targets=()))
    # 1:00-1:30 against the target: mean 150 s against 200 s; sorted (120, 180) against (100, 300).
    # 1:30-2:00 has no target: against its own tagged trip, as without targets.
    assert loss.interval_bias_s2 == pytest.approx((50.0**2 + 600.0**2) / 2)
    assert loss.distribution_s2 == pytest.approx(((20.0**2 + 120.0**2) / 2 + 600.0**2) / 2)
    assert own.interval_bias_s2 == pytest.approx((0.0 + 600.0**2) / 2)
    assert loss.mse_s2 == own.mse_s2  # the trip-by-trip term stays on the tagged trips
    assert typical.quantiles_at(4) == pytest.approx([100.0, 150.0, 250.0, 300.0])
    assert typical.quantile_s(0.5) == pytest.approx(200.0) and typical.quantile_s(0.9) == pytest.approx(300.0)


def test_loss_terms_take_the_targets_only_when_the_configuration_asks():
    from calibration.config import SupplyConfig

    hours = [(3600.0, 7200.0)]
    target = supply.IntervalTarget(3600.0, 7200.0, 1.0, (1.0,), 1, 1)
    assert LossTerms.from_config(SupplyConfig(), hours, True, (target,)).targets == ()
    assert LossTerms.from_config(SupplyConfig(interval_targets="all_days"), hours, True, (target,)).targets == (
        target,)
    assert LossTerms.from_config(SupplyConfig(interval_targets="all_days"), None, True, (target,)).targets == ()
    access = (AccessTarget("a", 3600.0, 7200.0, 10, 50.0, 5.0),)
    off = LossTerms.from_config(SupplyConfig(), hours, True, access=access)
    assert (off.access_weight, off.access_targets, off.needs_routes) == (0.0, (), False)
    on = LossTerms.from_config(SupplyConfig(access_wait_weight=4.0), hours, True, access=access)
    assert (on.access_weight, on.access_targets, on.needs_routes) == (4.0, access, True)
    assert on.access_spread_s is None
    assert LossTerms.from_config(SupplyConfig(access_wait_weight=4.0, access_wait_spread_s=30.0), hours, True,
                                 access=access).access_spread_s == 30.0
    assert not LossTerms.from_config(SupplyConfig(access_wait_weight=4.0), hours, True).needs_routes


def test_wasserstein2_is_the_mean_squared_gap_of_sorted_samples():
    assert wasserstein2_s2(np.array([3.0, 1.0, 2.0]), np.array([2.0, 3.0, 1.0])) == 0.0
    assert wasserstein2_s2(np.array([0.0, 10.0]), np.array([0.0, 0.0])) == pytest.approx(50.0)
    rng = np.random.default_rng(0)
    a, b = rng.normal(100, 30, 200), rng.normal(120, 30, 200)
    assert wasserstein2_s2(a, b) <= np.mean((a - b) ** 2)  # sorting pairs them best
    with pytest.raises(ValueError, match="one size"):
        wasserstein2_s2(np.zeros(2), np.zeros(3))


def test_the_slow_share_is_the_share_of_scored_trips_flagged_slow():
    observed = pd.DataFrame({"vehicle_id": list("abcd"), "depart_s": 0.0, "observed_s": 60.0,
                             "slow": [True, False, False, False]})
    assert supply.slow_share(observed) == 0.25
    assert supply.slow_share(observed.drop(columns="slow")) == 0.0
    assert np.isnan(supply.slow_share(observed.iloc[:0]))


def test_every_replication_runs_every_departure_draw_equally_often():
    for n_draws in (1, 2, 5):
        for q in (1, 2, 3):
            runs = [supply.iteration_draw(k, r, n_draws) for k in range(n_draws * 3) for r in range(q)]
            assert sorted(set(runs)) == list(range(n_draws))
            assert len({runs.count(j) for j in range(n_draws)}) == 1  # balanced over n_draws iterations
    assert [supply.iteration_draw(k, 1, 5) for k in range(3)] == [1, 2, 3]  # pairs of one iteration differ
    with pytest.raises(ValueError, match="n_draws"):
        supply.iteration_draw(0, 0, 0)
