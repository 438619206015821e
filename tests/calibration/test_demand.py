"""Known-answer tests for calibration.demand: vehicles, their departures and the tagged probes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration.demand import build_demand, departure_draw_seed, probe_days

H = 3600.0
INTERVALS = [(0.0, 7 * H), (7 * H, 10 * H)]


def probes(weight: list[float] | None = None) -> pd.DataFrame:
    """Four probes of path 0 in the AM interval on two days: three at 07:15, one at 09:00."""
    trips = pd.DataFrame({
        "trip_id": ["a", "b", "c", "d"], "date": ["d1", "d1", "d2", "d2"],
        "depart_s": [7.25 * H, 7.25 * H, 7.25 * H, 9 * H], "edges": [["e1", "e2"]] * 4, "path_id": [0] * 4,
    })
    return trips if weight is None else trips.assign(weight=weight)


PATHS = pd.DataFrame({"path_id": [0], "origin_zone": [1], "destination_zone": [2], "edges": [["e1", "e2"]]})
VEHICLES = pd.DataFrame({"interval": [1], "path_id": [0], "vehicles": [40_000]})


def departures(trips: pd.DataFrame) -> pd.DataFrame:
    return build_demand(VEHICLES, PATHS, trips, intervals_s=INTERVALS, reference_date=False, jitter_s=60.0,
                        seed=3).vehicles


def test_departures_follow_the_probes_of_the_path():
    vehicles = departures(probes())
    assert len(vehicles) == 40_000 and not vehicles["is_probe"].any()
    late = (vehicles["depart_s"] > 8.5 * H).mean()
    assert late == pytest.approx(0.25, abs=0.01)
    assert vehicles["depart_s"].between(7 * H, 10 * H).all()


def test_weighted_probes_stand_for_more_departures():
    # The 09:00 probe stands for three trips (its half hour lost two to cleaning): 3 of 6.
    late = (departures(probes([1.0, 1.0, 1.0, 3.0]))["depart_s"] > 8.5 * H).mean()
    assert late == pytest.approx(0.5, abs=0.01)


def test_unit_weights_draw_exactly_what_no_weights_draw():
    plain = departures(probes())["depart_s"].to_numpy()
    unit = departures(probes([1.0] * 4))["depart_s"].to_numpy()
    np.testing.assert_array_equal(plain, unit)


def test_reference_day_probes_replay_themselves_and_stand_in_for_path_vehicles():
    demand = build_demand(VEHICLES.assign(vehicles=10), PATHS, probes(), intervals_s=INTERVALS,
                          reference_date="d2", seed=3)
    tagged = demand.vehicles[demand.vehicles["is_probe"]]
    assert sorted(tagged["trip_id"]) == ["c", "d"]
    assert sorted(tagged["depart_s"]) == [7.25 * H, 9 * H]
    assert len(demand.vehicles) == 10


def test_a_departure_draw_keeps_the_vehicles_and_probes_and_draws_the_times_anew():
    trips = probes()
    vehicles = pd.DataFrame({"interval": [1], "path_id": [0], "vehicles": [200]})
    draws = [build_demand(vehicles, PATHS, trips, intervals_s=INTERVALS, reference_date="d1", jitter_s=60.0,
                          seed=departure_draw_seed(3, j)).vehicles for j in range(3)]
    assert departure_draw_seed(3, 0) == 3  # draw 0 is the route file one draw always wrote
    assert len({departure_draw_seed(3, j) for j in range(20)}) == 20
    for other in draws[1:]:
        assert len(other) == len(draws[0])
        probe_times = [d[d["is_probe"]].set_index("vehicle_id")["depart_s"].sort_index() for d in (draws[0], other)]
        pd.testing.assert_series_equal(*probe_times)  # the tagged probes keep their observed departures
        background = [np.sort(d.loc[~d["is_probe"], "depart_s"].to_numpy()) for d in (draws[0], other)]
        assert not np.allclose(*background)
    with pytest.raises(ValueError, match="numbered from 0"):
        departure_draw_seed(3, -1)


def test_probe_days_start_with_the_reference_day_then_by_trips():
    trips = pd.DataFrame({"date": ["d3", "d1", "d1", "d2", "d2", "d2", "d4"]})
    assert probe_days(trips) == ["d2", "d1", "d3", "d4"]
    vehicles = build_demand(VEHICLES.assign(vehicles=10), PATHS, probes(), intervals_s=INTERVALS, seed=0)
    assert vehicles.reference_date == probe_days(probes())[0]  # build_demand's own choice
    assert probe_days(trips.iloc[:0]) == []
