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


def _day_trips(date: str, n: int, am_s: float, pm_s: float) -> pd.DataFrame:
    """``n`` trips of ``date``, half departing at 08:00 taking ``am_s``, half at 16:00 taking ``pm_s``."""
    depart = np.where(np.arange(n) % 2 == 0, 8 * H, 16 * H)
    time_s = np.where(depart == 8 * H, am_s, pm_s)
    return pd.DataFrame({"trip_id": [f"{date}-{i}" for i in range(n)], "date": date, "depart_s": depart,
                         "arrival_s": depart + time_s})


DAY_INTERVALS = [(0.0, 7 * H), (7 * H, 10 * H), (10 * H, 15 * H), (15 * H, 19 * H), (19 * H, 24 * H)]


def test_the_typical_reference_day_is_the_one_nearest_every_days_interval_means():
    trips = pd.concat([
        _day_trips("busy", 100, 300, 600),     # the most trips, and a heavy PM
        _day_trips("light", 96, 300, 300),     # a light PM
        _day_trips("typical", 90, 300, 450),   # every day's PM mean is about 450 s
        _day_trips("sparse", 40, 300, 450),    # as typical, but too few trips (< 75 % of the busiest)
    ], ignore_index=True)
    assert probe_days(trips)[0] == "busy"  # the default: the most trips
    days = probe_days(trips, reference="typical", intervals_s=DAY_INTERVALS)
    assert days == ["typical", "busy", "light", "sparse"]  # nearest first (busy 145 s off, light 155 s), sparse last
    # a day without PM trips is no candidate (10-15 h, where no day has trips, is left out)
    am_only = _day_trips("am_only", 200, 300, 450).query("depart_s < 15 * 3600").assign(date="am_only")
    with_am_only = pd.concat([trips, am_only], ignore_index=True)
    assert probe_days(with_am_only, reference="typical", intervals_s=DAY_INTERVALS)[:3] == ["typical", "busy", "light"]


def test_typical_day_distance_is_the_rms_over_main_intervals_in_seconds():
    from calibration.demand import typical_day_distance

    trips = pd.concat([_day_trips("a", 10, 300, 500), _day_trips("b", 10, 300, 300)], ignore_index=True)
    # every day's means: AM 300 s, PM 400 s; each day 100 s off in the PM, 0 in the AM → √((0² + 100²) / 2)
    distance = typical_day_distance(trips, [(0.0, 7 * H), (7 * H, 10 * H), (15 * H, 19 * H), (19 * H, 24 * H)])
    assert distance.to_dict() == pytest.approx({"a": 100 / np.sqrt(2), "b": 100 / np.sqrt(2)})
    with pytest.raises(ValueError, match="'most_trips' or 'typical'"):
        probe_days(trips, reference="quietest")
    with pytest.raises(ValueError, match="needs intervals_s"):
        probe_days(trips, reference="typical")
