"""Known-answer tests for calibration.paths: hand-computed Jaccard indices and clusters."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.paths import build_path_set, path_similarity, similarity_matrix

LENGTH_M = {
    "a": 100.0, "b": 200.0, "c": 300.0, "d": 400.0,
    # a corridor o -> m1..m4 -> z, a near variant through m2v, a disjoint detour x1..x3
    "o": 50.0, "m1": 500.0, "m2": 100.0, "m3": 500.0, "m4": 500.0, "m2v": 90.0, "z": 50.0,
    "x1": 600.0, "x2": 600.0, "x3": 600.0,
    # a shared trunk s and four short edges in a row, for the medoid tests
    "s": 1000.0, "e1": 100.0, "e2": 100.0, "e3": 100.0, "e4": 100.0,
}
MAIN = ["o", "m1", "m2", "m3", "m4", "z"]
NEAR = ["o", "m1", "m2v", "m3", "m4", "z"]
DETOUR = ["o", "x1", "x2", "x3", "z"]


def make_trips(rows: list[tuple[int, int, list[str], int]]) -> pd.DataFrame:
    """Trips from (origin_zone, destination_zone, route, how many) rows."""
    records = [(o, d, route) for o, d, route, n in rows for _ in range(n)]
    return pd.DataFrame({
        "trip_id": [f"t{i}" for i in range(len(records))],
        "origin_zone": [r[0] for r in records],
        "destination_zone": [r[1] for r in records],
        "edges": [list(r[2]) for r in records],
    })


def test_path_similarity_known_values():
    # shared a, b = 300 m; union a, b, c, d = 1000 m
    assert path_similarity(["a", "b", "c"], ["a", "b", "d"], LENGTH_M) == pytest.approx(0.3)
    assert path_similarity(["a", "b", "a"], ["b", "a"], LENGTH_M) == 1.0  # sets, order-free
    assert path_similarity(["a"], ["b", "c"], LENGTH_M) == 0.0
    assert path_similarity(MAIN, NEAR, pd.Series(LENGTH_M)) == pytest.approx(1600 / 1790)


def test_similarity_matrix_matches_pairs():
    paths = [["a", "b", "c"], ["a", "b", "d"], ["d"], MAIN, NEAR, DETOUR, ["c", "c", "a"]]
    matrix = similarity_matrix(paths, LENGTH_M)
    expected = np.array([[path_similarity(p, q, LENGTH_M) for q in paths] for p in paths])
    np.testing.assert_allclose(matrix, expected, rtol=0, atol=1e-12)
    assert matrix[0, 1] == pytest.approx(0.3)
    assert matrix[2, 1] == pytest.approx(4 / 7)  # d = 400 m of a, b, d = 700 m
    np.testing.assert_array_equal(np.diag(matrix), 1.0)


def test_near_paths_cluster_and_a_detour_stays_apart():
    trips = make_trips([(0, 1, MAIN, 5), (0, 1, NEAR, 2), (0, 1, DETOUR, 1)])
    result = build_path_set(trips, LENGTH_M, distance_threshold=0.3)
    paths = result.paths
    assert paths["path_id"].tolist() == [0, 1]
    assert paths["edges"].tolist() == [MAIN, DETOUR]
    assert paths["n_trips"].tolist() == [7, 1]
    assert paths["n_variants"].tolist() == [2, 1]
    assert paths["length_m"].tolist() == [1700.0, 1900.0]
    assert result.trip_path.tolist() == [0] * 7 + [1]
    assert result.trip_path.index.tolist() == trips["trip_id"].tolist()
    # cut below d(MAIN, NEAR) = 190/1790 = 0.106 and the near variant becomes a path of its own
    assert len(build_path_set(trips, LENGTH_M, distance_threshold=0.1).paths) == 3
    # capped at one path per OD pair, every trip maps to the medoid of all three
    capped = build_path_set(trips, LENGTH_M, max_paths_per_od=1, distance_threshold=0.3)
    assert capped.paths["edges"].tolist() == [MAIN]
    assert capped.trip_path.tolist() == [0] * 8


@pytest.mark.parametrize(("counts", "medoid"), [
    ((1, 1, 1), ["s", "e2", "e3"]),   # equal use: the middle path is closest to both others
    ((2, 1, 1), ["s", "e1", "e2"]),   # 2/13 + 2/7 < 6/13: the more travelled end wins
    ((1, 3, 1), ["s", "e2", "e3"]),
])
def test_representative_is_the_trip_weighted_medoid(counts, medoid):
    # d(A,B) = d(B,C) = 200/1300 = 2/13 and d(A,C) = 400/1400 = 2/7, all in one cluster.
    a, b, c = ["s", "e1", "e2"], ["s", "e2", "e3"], ["s", "e3", "e4"]
    trips = make_trips([(0, 1, a, counts[0]), (0, 1, b, counts[1]), (0, 1, c, counts[2])])
    result = build_path_set(trips, LENGTH_M, distance_threshold=0.3)
    assert result.paths["edges"].tolist() == [medoid]
    assert result.paths["n_variants"].tolist() == [3]


def test_tied_medoid_goes_to_the_more_travelled_path():
    a, b = ["s", "e1"], ["s", "e2"]
    for trips in ([(0, 1, a, 1), (0, 1, b, 2)], [(0, 1, b, 1), (0, 1, a, 1)]):
        assert build_path_set(make_trips(trips), LENGTH_M, distance_threshold=0.3).paths["edges"][0] == b


def test_od_pairs_keep_single_and_intra_zonal_trips():
    trips = make_trips([
        (2, 0, ["a", "b"], 1),          # single trip
        (0, 1, MAIN, 3), (0, 1, DETOUR, 4),
        (1, 1, ["c", "d"], 2),          # intra-zonal
    ])
    result = build_path_set(trips, LENGTH_M, distance_threshold=0.3)
    od = result.od_pairs
    assert od[["origin_zone", "destination_zone"]].values.tolist() == [[0, 1], [1, 1], [2, 0]]
    assert od["od_id"].tolist() == [0, 1, 2]
    assert od["n_trips"].tolist() == [7, 2, 1]
    assert od["n_paths"].tolist() == [2, 1, 1]
    paths = result.paths
    assert paths["od_id"].tolist() == [0, 0, 1, 2]
    assert paths["edges"].tolist() == [DETOUR, MAIN, ["c", "d"], ["a", "b"]]  # most trips first
    assert result.trip_path.tolist() == [3, 1, 1, 1, 0, 0, 0, 0, 2, 2]


def test_bad_input_is_reported():
    trips = make_trips([(0, 1, ["a", "zz"], 1)])
    with pytest.raises(InputError, match="trip_id 't0' uses edge 'zz'"):
        build_path_set(trips, LENGTH_M)
    with pytest.raises(InputError, match="linkage"):
        build_path_set(make_trips([(0, 1, ["a"], 1)]), LENGTH_M, linkage="ward")
    with pytest.raises(InputError, match="no edges"):
        build_path_set(make_trips([(0, 1, [], 1)]), LENGTH_M)
    with pytest.raises(InputError, match="no origin or destination zone"):
        build_path_set(make_trips([(0, 1, ["a"], 1)]).assign(origin_zone=None), LENGTH_M)
    with pytest.raises(InputError, match="positive length"):
        path_similarity(["a"], ["b"], {"a": 1.0, "b": 0.0})


def test_routes_that_start_on_different_edges_keep_their_own_paths():
    # a one-edge variant of the start onto a long shared trunk: within the cut on similarity,
    # but the vehicles would enter the network on another edge, where a queue to get on may form
    trunk = ["s", "m1", "m3", "m4"]
    trips = make_trips([(0, 1, ["e1", *trunk], 5), (0, 1, ["e2", *trunk], 3)])
    kept = build_path_set(trips, LENGTH_M, distance_threshold=0.1)
    assert sorted(p[0] for p in kept.paths["edges"]) == ["e1", "e2"]
    merged = build_path_set(trips, LENGTH_M, distance_threshold=0.1, keep_first_edge=False)
    assert merged.paths["edges"].tolist() == [["e1", *trunk]]  # the paper's clustering merges them
