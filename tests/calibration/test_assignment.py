"""Known-answer tests for the assignment mapping G and the per-interval system of program 2."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.assignment import IntervalSystem, build_interval_systems

HOUR = 3600.0
INTERVALS = [(0.0, HOUR), (HOUR, 2 * HOUR), (2 * HOUR, 3 * HOUR)]


@pytest.fixture
def paths() -> pd.DataFrame:
    """Three OD pairs: A→B on paths 0 and 1 (sharing e2), A→C on path 2, B→C on path 3."""
    return pd.DataFrame(
        {
            "path_id": [0, 1, 2, 3],
            "origin_zone": [1, 1, 1, 2],
            "destination_zone": [2, 2, 3, 3],
            "edges": [["e1", "e2"], ["e3", "e2"], ["e1", "e4"], ["e5"]],
            "length_m": [200.0, 250.0, 300.0, 100.0],
            "n_trips": [3, 5, 3, 1],
        }
    )


@pytest.fixture
def od_pairs() -> pd.DataFrame:
    return pd.DataFrame({"od_id": [0, 1, 2], "origin_zone": [1, 1, 2], "destination_zone": [2, 3, 3]})


@pytest.fixture
def edges() -> pd.DataFrame:
    frame = pd.DataFrame(
        {
            "length_m": [100.0] * 6,
            "lanes": [1, 2, 1, 1, 3, 1],
            "speed_limit_mps": [13.9] * 6,
        },
        index=pd.Index(["e1", "e2", "e3", "e4", "e5", "e9"], name="edge_id"),
    )
    return frame


def trip_table(rows: list[tuple[str, float, int]]) -> pd.DataFrame:
    """Return trips from (date, depart_s, path_id) tuples."""
    return pd.DataFrame(
        {
            "trip_id": np.arange(len(rows)),
            "date": [r[0] for r in rows],
            "depart_s": [r[1] for r in rows],
            "path_id": [r[2] for r in rows],
        }
    )


@pytest.fixture
def trips() -> pd.DataFrame:
    """Two days of probe trips.

    First hour: OD 0 on day 1 three times on path 0, on day 2 once on path 1
    (pooled shares 3/4, 1/4; averaged daily shares would be 1/2, 1/2), and
    OD 1 once. Second hour: OD 1 twice, OD 2 once, OD 0 never. Third hour:
    OD 0 four times on path 1, so OD 0's all-day shares are 3/8 and 5/8.
    """
    rows = [("d1", 600.0, 0), ("d1", 900.0, 0), ("d1", 1200.0, 0), ("d2", 1500.0, 1), ("d1", 3000.0, 2)]
    rows += [("d2", HOUR + 60, 2), ("d2", HOUR + 120, 2), ("d1", HOUR + 300, 3)]
    rows += [("d1", 2 * HOUR + 10 * k, 1) for k in range(4)]
    return trip_table(rows)


def build(trips, paths, od_pairs, counts, edges, **options) -> list[IntervalSystem]:
    options.setdefault("intervals", INTERVALS)
    options.setdefault("penetration_rate", 0.1)
    return build_interval_systems(trips, paths, od_pairs, counts, edges, **options)


def dense(matrix) -> np.ndarray:
    return np.asarray(matrix.todense())


def test_index_sets_and_incidence(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges)[0]

    assert system.od_ids.tolist() == [0, 1, 2]
    assert system.path_ids.tolist() == [0, 1, 2, 3]
    assert system.edge_ids.tolist() == ["e1", "e2", "e3", "e4", "e5"]  # e9: no path uses it
    np.testing.assert_array_equal(dense(system.od_path_incidence), [[1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(
        dense(system.link_path_incidence),
        [[1, 0, 1, 0], [1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    )
    assert system.path_od_index.tolist() == [0, 0, 1, 2]


def test_assignment_pools_trips_over_days(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges)[0]

    # 3 of OD 0's 4 trips in the first hour use path 0, pooled over both days.
    np.testing.assert_allclose(
        dense(system.assignment_matrix), [[0.75, 0, 0], [0.25, 0, 0], [0, 1, 0], [0, 0, 1]]
    )
    np.testing.assert_allclose(dense(system.assignment_matrix).sum(axis=0), 1.0)


def test_weighted_trips_count_for_more_in_g_and_the_totals(trips, paths, od_pairs, edges):
    # OD 0's day-2 trip on path 1 stands for three (its neighbours were dropped by cleaning).
    weighted = trips.assign(weight=np.where(trips["depart_s"] == 1500.0, 3.0, 1.0))
    system = build(weighted, paths, od_pairs, None, edges)[0]

    np.testing.assert_allclose(dense(system.assignment_matrix)[:2, 0], [0.5, 0.5])
    assert system.total_trips == pytest.approx(7 / 2 / 0.1)
    with pytest.raises(InputError, match="weight"):
        build(trips.assign(weight=0.0), paths, od_pairs, None, edges)


def test_od_unseen_in_interval_takes_all_day_shares(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges)[1]

    np.testing.assert_allclose(dense(system.assignment_matrix)[:2, 0], [3 / 8, 5 / 8])
    assert any("all-day shares" in note for note in system.notes)


def test_od_never_seen_splits_evenly(paths, od_pairs, edges):
    only_od_1 = trip_table([("d1", 100.0, 2)])

    system = build(only_od_1, paths, od_pairs, None, edges, intervals=[(0.0, HOUR)])[0]

    np.testing.assert_allclose(dense(system.assignment_matrix)[:2, 0], [0.5, 0.5])
    assert any("evenly" in note for note in system.notes)


def test_total_trips_from_penetration_per_interval(trips, paths, od_pairs, edges):
    systems = build(trips, paths, od_pairs, None, edges, penetration_rate=[0.1, 0.2, 0.05])

    # Observed trips / 2 days / penetration rate.
    assert [s.total_trips for s in systems] == pytest.approx([5 / 2 / 0.1, 3 / 2 / 0.2, 4 / 2 / 0.05])
    np.testing.assert_allclose(systems[0].od_prior, [4 / 2 / 0.1, 1 / 2 / 0.1, 0.0])
    assert systems[0].od_prior.sum() == pytest.approx(systems[0].total_trips)
    assert systems[1].penetration_rate == 0.2
    assert all(s.n_days == 2 for s in systems)


def test_n_days_overrides_distinct_dates(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges, n_days=5)[0]

    assert system.total_trips == pytest.approx(5 / 5 / 0.1)


def test_default_bounds(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges)[0]

    # α = 3 × max(observed, 1) / days / penetration; OD 2 is unseen in the first hour.
    np.testing.assert_allclose(system.od_upper, [3 * 4 / 2 / 0.1, 3 * 1 / 2 / 0.1, 3 * 1 / 2 / 0.1])
    assert np.isinf(system.path_upper).all()
    # C = lanes × 1800 veh/h × 1 h.
    np.testing.assert_allclose(system.link_capacity, [1800, 3600, 1800, 1800, 5400])


def test_path_bound_and_saturation_flow(trips, paths, od_pairs, edges):
    system = build(
        trips, paths, od_pairs, None, edges, path_upper_factor=2.0, od_upper_factor=None,
        saturation_flow_vph_per_lane=1500.0,
    )[0]

    # β = 2 × max(observed, 1) / 2 days / 0.1: paths 0-2 seen 3, 1, 1 times, path 3 never.
    np.testing.assert_allclose(system.path_upper, [30.0, 10.0, 10.0, 10.0])
    assert np.isinf(system.od_upper).all()
    np.testing.assert_allclose(system.link_capacity, [1500, 3000, 1500, 1500, 4500])


def test_counts_split_pro_rata_by_overlap(trips, paths, od_pairs, edges):
    counts = pd.DataFrame(
        {
            "edge_id": ["e2", "e1", "e1", "e5"],
            "begin_s": [0.0, 0.5 * HOUR, 1.5 * HOUR, 0.0],
            "end_s": [2 * HOUR, 1.5 * HOUR, 2 * HOUR, HOUR],
            "count": [100.0, 40.0, 10.0, 30.0],
            "weight": [2.0, 1.0, 4.0, np.nan],
        }
    )

    first, second, third = build(trips, paths, od_pairs, counts, edges)

    # e2: 100 over two hours → 50 in each; e1: half of 40 in the first hour, the other
    # half plus 10 in the second, weight averaged over the covered time.
    np.testing.assert_allclose(first.link_count, [20.0, 50.0, 0.0, 0.0, 30.0])
    np.testing.assert_allclose(first.link_weight, [1.0, 2.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(second.link_count, [30.0, 50.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(second.link_weight, [(1.0 * 1800 + 4.0 * 1800) / 3600, 2.0, 0.0, 0.0, 0.0])
    assert not third.counted.any()
    # e1 is counted for only half of the first hour.
    assert any("'e1'" in note and "0.50 h" in note for note in first.notes)
    assert not any("cover" in note for note in second.notes)


def test_count_on_unused_edge_is_a_note(trips, paths, od_pairs, edges):
    counts = pd.DataFrame({"edge_id": ["e9"], "begin_s": [0.0], "end_s": [HOUR], "count": [10.0]})

    systems = build(trips, paths, od_pairs, counts, edges)

    assert any("e9" in note and "no path uses" in note for note in systems[0].notes)
    assert not any("e9" in note for note in systems[1].notes)
    assert not systems[0].counted.any()


def test_overlapping_count_windows_raise(trips, paths, od_pairs, edges):
    counts = pd.DataFrame(
        {"edge_id": ["e2", "e2"], "begin_s": [0.0, 1800.0], "end_s": [HOUR, 2 * HOUR], "count": [10.0, 10.0]}
    )

    with pytest.raises(InputError, match="'e2' overlap"):
        build(trips, paths, od_pairs, counts, edges)


def test_interval_without_probes_raises(trips, paths, od_pairs, edges):
    with pytest.raises(InputError, match=r"interval 4 \(03:00-04:00\).*merge"):
        build(trips, paths, od_pairs, None, edges, intervals=[*INTERVALS, (3 * HOUR, 4 * HOUR)])


def test_trips_without_path_are_left_out_with_warning(trips, paths, od_pairs, edges):
    unmatched = pd.concat([trips, trip_table([("d1", 100.0, None)]).assign(trip_id=99)], ignore_index=True)

    with pytest.warns(UserWarning, match="1 probe trips have no path"):
        system = build(unmatched, paths, od_pairs, None, edges)[0]

    assert system.total_trips == pytest.approx(5 / 2 / 0.1)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("unknown_path", "not in `paths`"),
        ("missing_edge", "missing from the edge table"),
        ("bad_rate", "penetration rate"),
        ("unknown_od", "not in `od_pairs`"),
    ],
)
def test_inconsistent_inputs_raise(trips, paths, od_pairs, edges, change, message):
    options = {}
    if change == "unknown_path":
        trips = pd.concat([trips, trip_table([("d1", 10.0, 42)]).assign(trip_id=77)], ignore_index=True)
    elif change == "missing_edge":
        edges = edges.drop(index="e4")
    elif change == "bad_rate":
        options["penetration_rate"] = 7.5
    else:
        od_pairs = od_pairs[od_pairs.od_id != 2]

    with pytest.raises(InputError, match=message):
        build(trips, paths, od_pairs, None, edges, **options)


def test_system_rejects_inconsistent_shapes(trips, paths, od_pairs, edges):
    system = build(trips, paths, od_pairs, None, edges)[0]
    fields = {name: getattr(system, name) for name in system.__dataclass_fields__}

    with pytest.raises(InputError, match="`link_count` has shape"):
        IntervalSystem(**{**fields, "link_count": np.zeros(2)})
