"""Known-answer tests for calibration.cleaning on a four-edge line network."""

from __future__ import annotations

import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.cleaning import DROP_REASONS, MPS_PER_MPH, CleaningResult, clean_trips


@pytest.fixture
def network() -> tuple[pd.DataFrame, dict[str, set[str]]]:
    edges = pd.DataFrame(
        {"length_m": [100.0, 100.0, 100.0, 100.0, 100.0]},
        index=pd.Index(["a", "b", "c", "d", "x"], name="edge_id"),
    )
    successors = {"a": {"b"}, "b": {"c"}, "c": {"d"}, "d": set(), "x": set(), "ghost": {"a"}}
    return edges, successors


def make_trips(rows: list[tuple[str, list[str], float]]) -> pd.DataFrame:
    """Trips departing at 8:00 with the given route and travel time in seconds."""
    return pd.DataFrame({
        "trip_id": [r[0] for r in rows],
        "depart_s": [28_800.0] * len(rows),
        "arrival_s": [28_800.0 + r[2] for r in rows],
        "edges": [r[1] for r in rows],
    })


def test_each_reason_drops_the_right_trip(network):
    edges, successors = network
    trips = make_trips([
        ("ok", ["a", "b", "c"], 30.0),           # 300 m in 30 s = 22.4 mph
        ("single_edge", ["d"], 10.0),            # no pair to check, 22.4 mph
        ("slow", ["a", "b"], 200.0),             # 1 m/s = 2.2 mph
        ("fast", ["a", "b", "c", "d"], 8.0),     # 50 m/s = 111.8 mph
        ("instant", ["a", "b"], 0.0),            # no finite speed
        ("gap", ["a", "c"], 20.0),               # a -> c has no connection
        ("unknown", ["a", "zz", "x"], 30.0),     # unknown wins over disconnected
        ("empty", [], 30.0),
        ("just_fast_enough", ["a", "b"], 200.0 / (5.01 * MPS_PER_MPH)),
    ])
    result = clean_trips(trips, edges, successors)

    assert result.trips["trip_id"].tolist() == ["ok", "single_edge", "just_fast_enough"]
    assert result.trips.index.tolist() == [0, 1, 8]
    reasons = dict(zip(result.dropped["trip_id"], result.dropped["reason"], strict=True))
    assert reasons == {
        "slow": "too_slow", "fast": "too_fast", "instant": "broken_times",
        "gap": "disconnected", "unknown": "unknown_edge", "empty": "empty_route",
    }
    details = dict(zip(result.dropped["trip_id"], result.dropped["detail"], strict=True))
    assert "'zz' (position 1)" in details["unknown"]
    assert "'a' to 'c'" in details["gap"]
    assert "2.2 mph" in details["slow"]
    assert result.summary().to_dict() == {
        "empty_route": 1, "unknown_edge": 1, "disconnected": 1, "broken_times": 1, "jump": 0,
        "too_fast": 1, "too_slow": 1,
    }
    assert result.n_implausible == 5  # the slow trip is not a data error
    assert result.slow["trip_id"].tolist() == ["slow"]


def test_bounds_are_options(network):
    edges, successors = network
    trips = make_trips([("mid", ["a", "b"], 20.0)])  # 10 m/s = 22.4 mph
    assert clean_trips(trips, edges, successors, max_speed_mph=20).dropped["reason"].tolist() == ["too_fast"]
    assert clean_trips(trips, edges, successors, min_speed_mph=25).dropped["reason"].tolist() == ["too_slow"]


def test_summary_lists_every_reason_when_nothing_is_dropped(network):
    edges, successors = network
    result = clean_trips(make_trips([("ok", ["a", "b"], 20.0)]), edges, successors)
    assert result.dropped.empty
    assert result.summary().index.tolist() == list(DROP_REASONS)
    assert result.summary().sum() == 0


def test_bad_input_is_reported(network):
    edges, successors = network
    trips = make_trips([("ok", ["a", "b"], 20.0)])
    with pytest.raises(InputError, match="min_speed_mph < max_speed_mph"):
        clean_trips(trips, edges, successors, min_speed_mph=50, max_speed_mph=10)
    with pytest.raises(InputError, match="arrival_s"):
        clean_trips(trips.drop(columns="arrival_s"), edges, successors)
    with pytest.raises(InputError, match="trip_id \\['ok'\\]"):
        clean_trips(trips.assign(depart_s=float("nan")), edges, successors)


def test_effective_penetration_rate_counts_the_dropped_trips_as_trips():
    trips = pd.DataFrame({"trip_id": [f"t{i}" for i in range(10)],
                          "depart_s": [100.0, 200, 300, 400, 4000, 4100, 4200, 4300, 8000, 8100]})
    is_kept = trips["trip_id"].isin(["t0", "t1", "t2", "t4", "t5", "t6", "t7"])
    result = CleaningResult(trips=trips[is_kept], dropped=trips[~is_kept].assign(reason="too_slow", detail=""))
    rates = result.effective_penetration_rates([(0, 3600), (3600, 7200), (7200, 10800), (10800, 14400)],
                                               [0.1, 0.1, 0.2, 0.3])
    # 3 of 4 kept; 4 of 4; 0 of 2 (nothing kept: rate unchanged); no trips at all
    assert rates.tolist() == pytest.approx([0.075, 0.1, 0.2, 0.3])


def test_departure_weights_put_back_the_dropped_trips_of_each_half_hour():
    trips = pd.DataFrame({"trip_id": [f"t{i}" for i in range(9)],
                          "depart_s": [100.0, 200, 300, 400, 1900, 2000, 2100, 5500, 9000]})
    is_kept = trips["trip_id"].isin(["t0", "t1", "t4", "t8"])
    result = CleaningResult(trips=trips[is_kept], dropped=trips[~is_kept].assign(reason="too_slow", detail=""))
    # 0-30 min: 2 kept of 4; 30-60 min: 1 of 3; t7 (90-120 min) has no kept trip in its bin; t8 alone.
    assert result.departure_weights().tolist() == pytest.approx([2.0, 2.0, 3.0, 1.0])
    # One bin for the whole day: 4 kept stand for 9.
    assert result.departure_weights(bin_s=86_400.0).tolist() == pytest.approx([2.25] * 4)
    # Within intervals the weights keep the interval's kept total: 0-1 h holds 3 kept trips
    # weighing 2, 2, 3 → scaled by 3/7; the 1-3 h interval's one kept trip keeps weight 1.
    scaled = result.departure_weights([(0, 3600), (3600, 10800)])
    assert scaled.tolist() == pytest.approx([6 / 7, 6 / 7, 9 / 7, 1.0])
    with pytest.raises(InputError, match="bin_s"):
        result.departure_weights(bin_s=0)


def test_slow_trips_count_as_demand_but_keep_out_of_travel_times(network):
    edges, successors = network
    trips = make_trips([("ok", ["a", "b"], 60.0), ("crawl", ["a", "b", "c"], 3_600.0),
                        ("bad", ["a", "x"], 60.0), ("ok2", ["c", "d"], 60.0)])
    result = clean_trips(trips, edges, successors)
    assert result.trips["trip_id"].tolist() == ["ok", "ok2"]
    assert result.slow["trip_id"].tolist() == ["crawl"]
    assert result.slow["edges"].iloc[0] == ["a", "b", "c"]  # the whole input row, route and all

    counted = result.for_demand()
    assert counted.trips["trip_id"].tolist() == ["ok", "crawl", "ok2"]  # input order
    assert counted.dropped["reason"].tolist() == ["disconnected"]
    assert counted.slow.empty and counted.for_demand() is counted


def test_broken_time_stamps_and_jumps_are_dropped_but_a_slow_consistent_trip_is_not(network):
    edges, successors = network
    trips = make_trips([
        ("queued", ["a", "b", "c"], 600.0),     # 300 m in 10 min = 1.1 mph: a queue, consistent
        ("back", ["a", "b", "c"], 60.0),        # edge 1 left before edge 0
        ("late", ["a", "b"], 60.0),             # edge 1 left after the arrival
        ("jump", ["a", "b", "c"], 60.0),        # edge 1 (100 m) passed in 1 s = 224 mph
        ("ok", ["a", "b", "c"], 60.0),
        ("no_exits", ["a", "b"], 30.0),
    ])
    t0 = 28_800.0
    trips["exit_times_s"] = [
        [t0 + 500, t0 + 550, t0 + 600], [t0 + 30, t0 + 20, t0 + 60], [t0 + 30, t0 + 90],
        [t0 + 30, t0 + 31, t0 + 60], [t0 + 20, t0 + 40, t0 + 60], None,
    ]
    result = clean_trips(trips, edges, successors)
    reasons = dict(zip(result.dropped["trip_id"], result.dropped["reason"], strict=True))
    assert reasons == {"queued": "too_slow", "back": "broken_times", "late": "broken_times", "jump": "jump"}
    assert result.n_implausible == 3
    details = dict(zip(result.dropped["trip_id"], result.dropped["detail"], strict=True))
    assert "10 s before edge 0" in details["back"] and "after the arrival" in details["late"]
    assert "224 mph" not in details["jump"] and "1.0 s" in details["jump"]
    assert result.trips["trip_id"].tolist() == ["ok", "no_exits"]
    assert result.for_demand().trips["trip_id"].tolist() == ["queued", "ok", "no_exits"]
