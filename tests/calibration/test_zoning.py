"""Known-answer tests for calibration.zoning: three well-separated blobs, fixed seed."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import shapely

from calibration._errors import InputError
from calibration.zoning import ZoneModel, assign_edge_zones, trip_zones, zone_polygons

LON0, LAT0 = -86.80, 33.52  # Birmingham, AL
M_PER_DEG_LAT = 111_195.0
M_PER_DEG_LON = M_PER_DEG_LAT * np.cos(np.radians(LAT0))
CENTRES_M = {"A": (0.0, 0.0), "B": (6000.0, 0.0), "C": (3000.0, 5000.0)}


def to_lonlat(xy_m: np.ndarray) -> np.ndarray:
    xy_m = np.atleast_2d(xy_m)
    return np.column_stack([LON0 + xy_m[:, 0] / M_PER_DEG_LON, LAT0 + xy_m[:, 1] / M_PER_DEG_LAT])


def blob(name: str, n: int, rng: np.random.Generator, std_m: float = 400.0) -> np.ndarray:
    return to_lonlat(np.asarray(CENTRES_M[name]) + rng.normal(0.0, std_m, size=(n, 2)))


@pytest.fixture(scope="module")
def points() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {name: blob(name, 200, rng) for name in CENTRES_M}


@pytest.fixture(scope="module")
def model(points) -> ZoneModel:
    return ZoneModel(n_zones_range=(2, 20), random_state=0).fit(np.concatenate(list(points.values())))


def test_bic_recovers_three_zones(model, points):
    assert model.n_zones_ == 3
    assert min(model.bic_, key=model.bic_.get) == 3
    assert {2, 3, 20} <= set(model.bic_) and len(model.bic_) <= 12  # coarse: not all 19
    labels = {name: model.predict(p) for name, p in points.items()}
    assert all(len(np.unique(lab)) == 1 for lab in labels.values())
    assert len({lab[0] for lab in labels.values()}) == 3


def test_fixed_number_of_zones_fits_only_that(points):
    fitted = ZoneModel(2).fit(points["A"])
    assert fitted.n_zones_ == 2 and list(fitted.bic_) == [2]


def test_a_sample_of_the_points_finds_the_same_zones(points, model):
    everything = np.concatenate(list(points.values()))
    sampled = ZoneModel(3, max_fit_points=90, random_state=0).fit(everything)
    same = pd.crosstab(model.predict(everything), sampled.predict(everything))
    assert (same.to_numpy() > 0).sum() == 3  # one-to-one relabelling


@pytest.fixture(scope="module")
def network(model) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, int]]:
    """Two edges per blob, one edge far from every trip, and trips between blobs."""
    offsets = {"1": (0.0, 0.0), "2": (300.0, 0.0)}
    rows = {f"{b}{k}": np.asarray(CENTRES_M[b]) + off for b in CENTRES_M for k, off in offsets.items()}
    # 'Bx' lies in blob B but every trip end on it is in blob C: the vote must win.
    rows["Bx"] = np.asarray(CENTRES_M["B"]) + (0.0, 300.0)
    lonlat = to_lonlat(np.array(list(rows.values())))
    edges = pd.DataFrame({"lon": lonlat[:, 0], "lat": lonlat[:, 1]},
                         index=pd.Index(list(rows), name="edge_id"))
    at = {b: to_lonlat(np.asarray(CENTRES_M[b]))[0] for b in CENTRES_M}
    trip_rows = [
        ("t1", ["A1", "B2", "B1"], at["A"], at["B"]),
        ("t2", ["A1", "C2", "C1"], at["A"], at["C"]),
        ("t3", ["B1", "Bx"], at["B"], at["C"]),
        ("t4", ["C1", "Bx"], at["C"], at["C"]),
        ("t5", ["A2", "A1"], at["A"], at["A"]),
    ]
    trips = pd.DataFrame({
        "trip_id": [r[0] for r in trip_rows],
        "edges": [r[1] for r in trip_rows],
        "origin_lon": [r[2][0] for r in trip_rows], "origin_lat": [r[2][1] for r in trip_rows],
        "destination_lon": [r[3][0] for r in trip_rows], "destination_lat": [r[3][1] for r in trip_rows],
    })
    zone_of = {b: int(model.predict(at[b][None, :])[0]) for b in CENTRES_M}
    return edges, trips, zone_of


def test_majority_vote_and_midpoint_fallback(model, network):
    edges, trips, zone_of = network
    edge_zone = assign_edge_zones(edges, trips, model)
    assert edge_zone.index.tolist() == edges.index.tolist()
    assert edge_zone["Bx"] == zone_of["C"]          # two votes for C beat its midpoint in B
    assert edge_zone["B2"] == zone_of["B"]          # no trip ends on it: midpoint
    assert edge_zone["C2"] == zone_of["C"]          # idem
    assert edge_zone[["A1", "A2"]].tolist() == [zone_of["A"]] * 2
    zones = trip_zones(trips, edge_zone)
    assert zones["origin_zone"].tolist() == [zone_of[z] for z in "AABCA"]
    assert zones["destination_zone"].tolist() == [zone_of[z] for z in "BCCCA"]
    assert zones.index.equals(trips.index)


def test_tied_vote_goes_to_the_smaller_zone(model, network):
    edges, trips, zone_of = network
    tied = trips[trips["trip_id"] == "t1"].assign(edges=[["A1", "A1"]])  # one vote A, one B
    assert assign_edge_zones(edges, tied, model)["A1"] == min(zone_of["A"], zone_of["B"])


def test_polygons_tile_the_edges(model, network):
    edges, trips, zone_of = network
    edge_zone = assign_edge_zones(edges, trips, model)
    polygons = zone_polygons(edges, edge_zone)
    assert polygons.crs.to_epsg() == 4326
    assert polygons["zone_id"].tolist() == sorted(zone_of.values())
    assert polygons["n_edges"].sum() == len(edges)
    assert polygons.geometry.is_valid.all()
    assert polygons.geometry.geom_type.isin(["Polygon", "MultiPolygon"]).all()
    by_zone = polygons.set_index("zone_id").geometry
    for edge_id, zone in edge_zone.items():
        point = shapely.Point(edges.loc[edge_id, "lon"], edges.loc[edge_id, "lat"])
        assert by_zone[zone].covers(point)
    shapes = list(by_zone)
    assert all(a.intersection(b).area < 1e-12 for i, a in enumerate(shapes) for b in shapes[i + 1:])
    assert len(json.loads(polygons.to_json())["features"]) == 3


def test_shared_midpoint_zone_still_gets_a_polygon():
    lonlat = to_lonlat(np.array([[0.0, 0.0], [0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]]))
    edges = pd.DataFrame({"lon": lonlat[:, 0], "lat": lonlat[:, 1]},
                         index=pd.Index(["ab", "ba", "c", "d"], name="edge_id"))
    edge_zone = pd.Series([0, 1, 0, 0], index=edges.index)
    polygons = zone_polygons(edges, edge_zone).set_index("zone_id")
    assert polygons.geometry.is_valid.all() and not polygons.geometry.is_empty.any()
    assert polygons.loc[1, "n_edges"] == 1
    assert polygons.geometry[1].covers(shapely.Point(lonlat[1]))


def test_bad_points_are_reported():
    with pytest.raises(InputError, match="not finite"):
        ZoneModel(2).fit(np.array([[LON0, LAT0], [np.nan, LAT0], [LON0, LAT0 + 0.1]]))
    with pytest.raises(InputError, match="geo-referenced"):
        ZoneModel(2).fit(np.array([[1200.0, 3400.0], [1300.0, 3500.0]]))
    with pytest.raises(InputError, match="only 2 points"):
        ZoneModel(n_zones_range=(3, 5)).fit(to_lonlat(np.array([[0.0, 0.0], [10.0, 0.0]])))
