"""Each edge's traversal time, probes against model: known answers on constructed trips."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.edge_times import compare_edge_times, edge_times, model_edge_times

EDGES = pd.Index(["a", "b", "c", "d"])
INTERVALS = [(0.0, 100.0), (100.0, 1000.0)]


def _trips(rows: list[tuple[str, list[str], list[float]]]) -> pd.DataFrame:
    return pd.DataFrame({"trip_id": [f"t{i}" for i in range(len(rows))], "date": [r[0] for r in rows],
                         "depart_s": [r[2][0] - 5.0 for r in rows], "edges": [r[1] for r in rows],
                         "exit_times_s": [r[2] for r in rows]})


def test_only_interior_edges_count_each_from_the_previous_exit_by_the_interval_it_entered():
    trips = _trips([
        # day 1: b entered at 50 (interval 0) for 30 s, c entered at 80 for 20 s
        ("d1", ["a", "b", "c", "d"], [50.0, 80.0, 100.0, 130.0]),
        # day 1: b entered at 110 (interval 1) for 40 s; a and d are first and last, never counted
        ("d1", ["a", "b", "d"], [110.0, 150.0, 170.0]),
        # day 2: b entered at 200 for 60 s
        ("d2", ["a", "b", "d"], [200.0, 260.0, 300.0]),
        # day 2: two edges only, nothing interior
        ("d2", ["a", "b"], [300.0, 320.0]),
    ])
    table = edge_times(trips, EDGES, INTERVALS, min_traversals=1).set_index(["edge_id", "interval"])
    assert sorted(table.index) == [("b", 0), ("b", 1), ("c", 0)]
    assert table.loc[("b", 0), "mean_time_s"] == 30.0 and table.loc[("c", 0), "mean_time_s"] == 20.0
    b1 = table.loc[("b", 1)]
    assert (b1["traversals"], b1["days"], b1["mean_time_s"]) == (2, 2, 50.0)
    assert b1["daily_sd_time_s"] == pytest.approx(np.std([40.0, 60.0], ddof=1))
    assert table.loc[("b", 0), "daily_sd_time_s"] == 0.0  # one day: no spread
    assert (b1["begin_s"], b1["end_s"]) == INTERVALS[1]
    # too few traversals: left out
    assert list(edge_times(trips, EDGES, INTERVALS, min_traversals=2)["edge_id"]) == ["b"]


def test_bad_trips_are_named():
    trips = _trips([("d1", ["a", "b", "c"], [1.0, 2.0])])
    with pytest.raises(InputError, match="exit_times_s of another length"):
        edge_times(trips, EDGES, INTERVALS)
    with pytest.raises(InputError, match="'x'"):
        edge_times(_trips([("d1", ["a", "x", "c"], [1.0, 2.0, 3.0])]), EDGES, INTERVALS)
    with pytest.raises(InputError, match="exit_times_s"):
        edge_times(trips.drop(columns="exit_times_s"), EDGES, INTERVALS)


def test_a_run_is_read_over_its_vehicles_that_arrived_on_the_citys_edges():
    sim = pd.DataFrame({"vehicle_id": ["v0", "v1", "v2", "v3"],
                        "edges": [["a", "b", "d"], ["a", "b", "d"], ["a", "b", "d"], ["a", ":j_0", "d"]],
                        "exit_times_s": [[110.0, 130.0, 140.0], [120.0, 160.0, 170.0], [], [1.0, 2.0, 3.0]]})
    table = model_edge_times(sim, EDGES, INTERVALS)
    assert list(table.columns) == ["edge_id", "interval", "begin_s", "end_s", "vehicles", "mean_time_s"]
    assert table.to_dict(orient="records") == [{"edge_id": "b", "interval": 1, "begin_s": 100.0, "end_s": 1000.0,
                                                "vehicles": 2, "mean_time_s": 30.0}]
    # a vehicle whose exit times do not match its route is named by its id
    broken = sim.assign(exit_times_s=[[110.0, 130.0], *sim["exit_times_s"][1:]])
    with pytest.raises(InputError, match="'v0'"):
        model_edge_times(broken, EDGES, INTERVALS)


def test_a_difference_is_off_beyond_ten_seconds_and_twice_the_noise_of_the_probes_days():
    probes = pd.DataFrame({"edge_id": ["b", "c", "d"], "interval": 1, "begin_s": 100.0, "end_s": 1000.0,
                           "traversals": [400, 300, 200], "days": 10, "mean_time_s": [100.0, 30.0, 20.0],
                           # b: days' spread 50 s → noise 2 × 50 / √10 = 31.6 s
                           "daily_sd_time_s": [50.0, 2.0, 1.0]})
    model = pd.DataFrame({"edge_id": ["b", "c"], "interval": 1, "begin_s": 100.0, "end_s": 1000.0,
                          "vehicles": [3600, 1800], "mean_time_s": [40.0, 42.0]})
    table = compare_edge_times(probes, {"Calibrated": model}).set_index("edge_id")
    assert table.loc["b", "difference_s"] == -60.0 and table.loc["b", "difference_h"] == -60.0
    assert table.loc["b", "noise_s"] == pytest.approx(100.0 / np.sqrt(10))
    assert table.loc["b", "off"] and table.loc["c", "off"]  # c: 12 s, beyond 10 s and its noise 1.3 s
    assert np.isnan(table.loc["d", "mean_time_s"]) and table.loc["d", "vehicles"] == 0 and not table.loc["d", "off"]
    assert list(table.index) == ["b", "c", "d"]  # the most vehicle-hours off first
    # within the noise: not off
    assert not compare_edge_times(probes, {"C": model.assign(mean_time_s=[75.0, 42.0])}).set_index(
        "edge_id").loc["b", "off"]
    assert compare_edge_times(probes, {}).empty
