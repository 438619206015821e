"""The twin's raw GPS: fixes along the true route at the trip's own times, with the configured noise."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest
from shapely.geometry import LineString, Point

from calibration import map_matching as mm
from calibration.network import bundled_network
from twincity.gps import GpsTraceSpec, synthesize_gps


@pytest.fixture(scope="module")
def graph() -> mm.MatchGraph:
    return mm.build_graph(bundled_network())


def _trip(graph, n_edges=12):
    route = [sorted(graph.successors)[0]]
    while len(route) < n_edges:
        nxt = sorted(s for s in graph.successors[route[-1]] if s not in route)
        if not nxt:
            break
        route.append(nxt[0])
    lengths = np.array([graph.shape_length_m[graph.index[e]] for e in route])
    exits = 1000.0 + np.cumsum(lengths) / 10.0
    return pd.DataFrame({"trip_id": ["t"], "date": [dt.date(2024, 3, 4)], "depart_s": [1000.0],
                         "arrival_s": [exits[-1]], "edges": [route], "exit_times_s": [list(exits)]}), route


def _distance_to_route(graph, route, points):
    x, y = graph.lonlat_to_xy(points["lon"].to_numpy(), points["lat"].to_numpy())
    lines = [LineString(graph.shapes_xy[graph.index[e]]) for e in route]
    return np.array([min(line.distance(Point(a, b)) for line in lines) for a, b in zip(x, y, strict=True)])


def test_fixes_start_and_end_with_the_trip_and_lie_on_its_route(graph):
    trip, route = _trip(graph)
    spec = GpsTraceSpec(interval_s=5.0, noise_m=0.0, outlier_share=0, dropout_share=0, gap_share=0)
    points = synthesize_gps(trip, graph, spec)
    t = points["time_s"].to_numpy()
    assert t[0] == 1000.0 and t[-1] == pytest.approx(trip["arrival_s"].iloc[0])
    assert np.allclose(np.diff(t)[:-1], 5.0)
    assert _distance_to_route(graph, route, points).max() < 0.5


def test_noise_outliers_and_dropouts_are_as_configured(graph):
    trip, route = _trip(graph, 40)
    quiet = GpsTraceSpec(interval_s=1.0, noise_m=10.0, noise_correlation_s=0.0, outlier_share=0,
                                  dropout_share=0, gap_share=0)
    points = synthesize_gps(trip, graph, quiet)
    # the distance to the road is |N(0, σ)| across it: its RMS is σ
    rms = np.sqrt(np.mean(_distance_to_route(graph, route, points) ** 2))
    assert 7.0 < rms < 11.0
    noisy = synthesize_gps(trip, graph, quiet.model_copy(update={"outlier_share": 0.05,
                                                                          "dropout_share": 0.1}))
    assert 0.85 * len(points) < len(noisy) < 0.95 * len(points)
    assert (_distance_to_route(graph, route, noisy) > 40).mean() > 0.02
