"""Known-answer tests for calibration.departures: count windows reweight the probes' departure profile."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.demand import build_demand
from calibration.departures import count_profile_factors, counts_by_departure, window_factors

H = 3600.0
INTERVALS = [(0.0, 7 * H), (7 * H, 10 * H)]


def trips(departs_h: list[float], route: list[str] | None = None) -> pd.DataFrame:
    """Probe trips on ``route`` (default a → b), each edge taking 60 s."""
    route = route or ["a", "b"]
    depart = np.asarray(departs_h) * H
    return pd.DataFrame({
        "trip_id": [f"t{i}" for i in range(len(depart))], "date": "d1", "depart_s": depart,
        "edges": [route] * len(depart),
        "exit_times_s": [list(d + 60.0 * np.arange(1, len(route) + 1)) for d in depart],
    })


def counts(edge: str, per_hour: dict[int, float]) -> pd.DataFrame:
    return pd.DataFrame({"edge_id": edge, "begin_s": [h * H for h in per_hour], "end_s": [(h + 1) * H for h in per_hour],
                         "count": list(per_hour.values()), "weight": 1.0})


def test_a_window_the_probes_under_represent_weighs_more():
    # 20 probes in each of 07-08 and 08-09 h, counts 100 and 300: shares 1/2 against 1/4 and 3/4.
    probes = trips([7.5] * 20 + [8.5] * 20)
    factors = window_factors(probes, counts("a", {7: 100.0, 8: 300.0}), INTERVALS)
    assert factors["factor"].tolist() == pytest.approx([0.5, 1.5])
    assert factors["interval"].tolist() == [1, 1]
    assert factors["count_share"].tolist() == pytest.approx([0.25, 0.75])
    assert factors["probe_share"].tolist() == pytest.approx([0.5, 0.5])
    per_trip = count_profile_factors(probes, factors)
    assert per_trip.tolist() == pytest.approx([0.5] * 20 + [1.5] * 20)


def test_factors_are_clipped_and_thin_or_single_windows_carry_nothing():
    probes = trips([7.5] * 30 + [8.5] * 2)
    clipped = window_factors(probes, counts("a", {7: 10.0, 8: 90.0}), INTERVALS, max_factor=2.0)
    # Unclipped 0.1 ÷ (30/32) = 0.107 and 0.9 ÷ (2/32) = 14.4.
    assert clipped["factor"].tolist() == pytest.approx([0.5, 2.0])
    assert window_factors(probes, counts("a", {7: 10.0, 8: 90.0}), INTERVALS, min_probe_entries=40).empty
    # One window in the interval says nothing about the profile within it.
    assert window_factors(probes, counts("a", {8: 90.0}), INTERVALS).empty
    # A window across the interval boundary (06:30-07:30) is not used.
    across = pd.DataFrame({"edge_id": "a", "begin_s": [6.5 * H, 7.5 * H, 8.5 * H],
                           "end_s": [7.5 * H, 8.5 * H, 9.5 * H], "count": [5.0, 5.0, 5.0]})
    assert window_factors(probes, across, INTERVALS)["begin_s"].tolist() == [7.5 * H, 8.5 * H]


def test_counts_of_weight_zero_are_left_out():
    probes = trips([7.5] * 20 + [8.5] * 20)
    weighted = counts("a", {7: 100.0, 8: 300.0}).assign(weight=[1.0, 0.0])
    assert window_factors(probes, weighted, INTERVALS).empty  # one window left: no profile


def test_a_window_no_probe_entered_keeps_factor_one():
    probes = trips([7.5] * 25)
    factors = window_factors(probes, counts("a", {7: 50.0, 8: 50.0}), INTERVALS)
    assert factors.set_index("begin_s")["factor"].to_dict() == pytest.approx({7 * H: 0.5, 8 * H: 1.0})


def test_a_trip_takes_the_geometric_mean_of_its_counted_entries_and_others_keep_one():
    probes = pd.concat([trips([7.5] * 20 + [8.5] * 20), trips([7.5], route=["x", "y"])], ignore_index=True)
    factors = pd.DataFrame({"edge_id": ["a", "a", "b", "b"], "interval": 1,
                            "begin_s": [7 * H, 8 * H, 7 * H, 8 * H], "end_s": [8 * H, 9 * H, 8 * H, 9 * H],
                            "count_share": np.nan, "probe_share": np.nan, "factor": [0.5, 1.5, 2.0, 1.0]})
    per_trip = count_profile_factors(probes, factors)
    assert per_trip[0] == pytest.approx(1.0)  # sqrt(0.5 × 2.0)
    assert per_trip[39] == pytest.approx(np.sqrt(1.5))
    assert per_trip[40] == 1.0  # no counted link on x → y


def test_the_drawn_vehicles_follow_the_counts_profile():
    # Half the probes depart in each hour; the counts say a quarter and three quarters.
    probes = trips([7.5] * 20 + [8.5] * 20).assign(path_id=0)
    weight = count_profile_factors(probes, window_factors(probes, counts("a", {7: 100.0, 8: 300.0}), INTERVALS))
    paths = pd.DataFrame({"path_id": [0], "origin_zone": [1], "destination_zone": [2], "edges": [["a", "b"]]})
    vehicles = pd.DataFrame({"interval": [1], "path_id": [0], "vehicles": [20_000]})
    drawn = build_demand(vehicles, paths, probes.assign(weight=weight), intervals_s=INTERVALS,
                         reference_date=False, jitter_s=60.0, seed=1).vehicles
    assert len(drawn) == 20_000
    assert (drawn["depart_s"] >= 8 * H).mean() == pytest.approx(0.75, abs=0.01)


def test_counts_without_their_columns_are_an_input_error():
    with pytest.raises(InputError, match=r"counts table lacks column\(s\) \['count'\]"):
        window_factors(trips([7.5]), pd.DataFrame({"edge_id": ["a"], "begin_s": [0.0], "end_s": [H]}), INTERVALS)
    with pytest.raises(InputError, match="max_factor"):
        window_factors(trips([7.5]), counts("a", {7: 1.0}), INTERVALS, max_factor=0.5)


def test_without_exit_times_a_trip_counts_in_the_window_of_its_departure():
    probes = trips([7.99] * 20 + [8.5] * 20)
    with_exits = window_factors(probes, counts("b", {7: 100.0, 8: 300.0}), INTERVALS)
    without = window_factors(probes.drop(columns="exit_times_s"), counts("b", {7: 100.0, 8: 300.0}), INTERVALS)
    # With exit times the 07:59 trips enter b after 08:00; without, they count at 07:59.
    assert with_exits["probe_share"].tolist() == pytest.approx([0.0, 1.0])
    assert without["probe_share"].tolist() == pytest.approx([0.5, 0.5])


def test_a_queued_counted_link_is_counted_in_the_interval_its_vehicles_departed():
    # 30 probes depart at 09:50 onto a (their first edge) and wait there: they leave a at 10:10,
    # as a count at a records them (in 10-15 h); 30 more depart and leave a at 08:00
    queued = trips([9.0 + 50 / 60] * 30)
    queued["exit_times_s"] = [[10 * H + 600.0, 10 * H + 660.0]] * 30
    free = trips([8.0] * 30)
    probes = pd.concat([queued, free], ignore_index=True).assign(trip_id=[f"t{i}" for i in range(60)])
    intervals = [(0.0, 7 * H), (7 * H, 10 * H), (10 * H, 15 * H)]
    given = counts("a", {8: 400.0, 10: 400.0})
    retimed, table = counts_by_departure(probes, given, intervals, min_probe_entries=20)
    # AM: 60 departing, 30 entering → ×2; midday: 0 departing (fewer than 20) → unchanged
    assert retimed["count"].tolist() == pytest.approx([800.0, 400.0])
    am = table.set_index(["edge_id", "interval"]).loc[("a", 1)]
    assert (am["departing"], am["entering"], am["factor"]) == (60, 30, 2.0)
    # the second edge is entered when the first is left: no lag between departures and entries there
    _, table_b = counts_by_departure(probes, counts("b", {8: 400.0}), intervals, min_probe_entries=20)
    assert table_b.set_index(["edge_id", "interval"]).loc[("b", 1), "entering"] == 30
    # without the queue the counts stay as they are
    same, _ = counts_by_departure(trips([8.0] * 30), given, intervals)
    assert same["count"].tolist() == pytest.approx([400.0, 400.0])
    with pytest.raises(InputError, match="max_factor"):
        counts_by_departure(probes, given, intervals, max_factor=0.5)
