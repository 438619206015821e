"""Map matching on constructed traces with known routes.

Straight, U-turns, a parallel service road, a gap, a standing car, an outlier; the HMM's road
table against SUMO's connections.
"""

from __future__ import annotations

import datetime as dt
import itertools
import subprocess

import numpy as np
import pandas as pd
import pytest

from calibration import map_matching as mm
from calibration.network import bundled_network
from calibration.simulation import sumo_binary
from twincity.gps import GpsTraceSpec, synthesize_gps

DAY = dt.date(2024, 3, 4)
QUIET = dict(outlier_share=0.0, dropout_share=0.0, gap_share=0.0)


@pytest.fixture(scope="module")
def graph() -> mm.MatchGraph:
    return mm.build_graph(bundled_network())


def _trip(graph: mm.MatchGraph, edges: list[str], *, speed_mps: float = 10.0, t0: float = 30_000.0) -> pd.DataFrame:
    lengths = np.array([graph.shape_length_m[graph.index[e]] for e in edges])
    exits = t0 + np.cumsum(lengths) / speed_mps
    return pd.DataFrame({"trip_id": ["t"], "date": [DAY], "depart_s": [t0], "arrival_s": [exits[-1]],
                         "edges": [edges], "exit_times_s": [list(exits)]})


def _shortest(graph: mm.MatchGraph, a: str, b: str) -> list[str]:
    path, _ = graph.net.getShortestPath(graph.net.getEdge(a), graph.net.getEdge(b), vClass="passenger")
    return [e.getID() for e in path]


def _match(graph, trip, tmp_path, *, noise_m=5.0, interval_s=5.0, keep=None, seed=0, **settings):
    spec = GpsTraceSpec(interval_s=interval_s, noise_m=noise_m, seed=seed, **QUIET)
    points = synthesize_gps(trip, graph, spec)
    if keep is not None:
        points = points[keep(points)].reset_index(drop=True)
    result = mm.match_trips(points, graph.net_file, mm.MatchSettings(gps_error_m=max(noise_m, 5.0), **settings),
                            cache_dir=tmp_path / "table", graph=graph)
    return result, points


def _long_route(graph: mm.MatchGraph, min_m: float) -> list[str]:
    """A shortest path of at least min_m between two edges of the network (deterministic)."""
    ids = sorted(graph.edge_ids)
    for a in ids[::7]:
        for b in ids[::-11]:
            if a == b:
                continue
            path, cost = graph.net.getShortestPath(graph.net.getEdge(a), graph.net.getEdge(b), vClass="passenger")
            if path and min_m <= cost <= 2 * min_m and len(path) >= 5:
                return [e.getID() for e in path]
    raise AssertionError("no long route found")


def test_a_noisy_trace_gives_back_its_route_and_exit_times(graph, tmp_path):
    route = _long_route(graph, 1200.0)
    trip = _trip(graph, route)
    result, points = _match(graph, trip, tmp_path, noise_m=10.0)
    matched = result.trips.iloc[0]
    assert list(matched["edges"]) == route
    assert matched["depart_s"] == points["time_s"].iloc[0] and matched["arrival_s"] == points["time_s"].iloc[-1]
    exits = np.asarray(matched["exit_times_s"])
    assert (np.diff(exits) >= 0).all() and exits[-1] == matched["arrival_s"]
    # each edge left within a few seconds of when it truly was (10 m/s, 10 m noise)
    assert np.median(np.abs(exits - np.asarray(trip["exit_times_s"].iloc[0]))) < 3.0
    quality = result.quality.iloc[0]
    assert quality["status"] == "matched" and quality["matched_share"] == 1.0
    assert quality["mean_distance_m"] < 20


def _u_turn_route(graph: mm.MatchGraph) -> list[str]:
    """Out along a street of at least 300 m, a U-turn SUMO allows, and back the same way."""
    for e in sorted(graph.edge_ids):
        i = graph.index[e]
        back = [b for b in graph.successors[e]
                if graph.from_node[graph.index[b]] == graph.to_node[i]
                and graph.to_node[graph.index[b]] == graph.from_node[i]]
        if not back:
            continue
        out = [e]
        while sum(graph.shape_length_m[graph.index[x]] for x in out) < 300:
            preds = [p for p, succ in graph.successors.items() if out[0] in succ and p not in out
                     and graph.from_node[graph.index[p]] != graph.to_node[graph.index[out[0]]]]
            if not preds:
                break
            out.insert(0, sorted(preds)[0])
        if sum(graph.shape_length_m[graph.index[x]] for x in out) < 300:
            continue
        reverse = []
        for x in reversed(out):
            j = graph.index[x]
            rev = [r for r in graph.edge_ids if graph.from_node[graph.index[r]] == graph.to_node[j]
                   and graph.to_node[graph.index[r]] == graph.from_node[j]]
            if not rev:
                break
            reverse.append(rev[0])
        route = out + reverse
        if len(reverse) == len(out) and mm.repair_route(graph, route).inserted == 0 and all(
                b in graph.successors[a] for a, b in zip(route, route[1:], strict=False)):
            return route
    raise AssertionError("no U-turn street found")


def test_a_u_turn_is_kept(graph, tmp_path):
    route = _u_turn_route(graph)
    result, _ = _match(graph, _trip(graph, route), tmp_path, noise_m=5.0)
    assert list(result.trips.iloc[0]["edges"]) == route


def test_a_gap_is_filled_by_the_router(graph, tmp_path):
    route = _long_route(graph, 2000.0)
    trip = _trip(graph, route)
    t0 = float(trip["depart_s"].iloc[0])
    # 100 s without fixes in the middle (1 km at 10 m/s, past the table's 300 m)
    result, _ = _match(graph, trip, tmp_path, keep=lambda p: ~p["time_s"].between(t0 + 40, t0 + 140))
    # the HMM searches the road between the fixes either side of the gap anew: one piece
    assert result.quality.iloc[0]["pieces"] == 1
    assert list(result.trips.iloc[0]["edges"]) == route
    # fastmm's table ends at its bound: two pieces, joined by SUMO's router
    result, _ = _match(graph, trip, tmp_path, keep=lambda p: ~p["time_s"].between(t0 + 40, t0 + 140),
                       matcher="fastmm")
    quality = result.quality.iloc[0]
    assert quality["pieces"] >= 2 or quality["inserted_edges"] > 0
    assert list(result.trips.iloc[0]["edges"]) == route


def _u_turn_start(graph: mm.MatchGraph, route: list[str]) -> list[str] | None:
    """``route`` begun by driving the reverse of its first edge and turning round, if SUMO allows it."""
    first, second = graph.index[route[0]], graph.index[route[1]]
    if graph.from_node[second] == graph.to_node[first] and graph.to_node[second] == graph.from_node[first]:
        return None  # turns round already
    for r in graph.edge_ids:
        j = graph.index[r]
        if (graph.from_node[j] == graph.to_node[first] and graph.to_node[j] == graph.from_node[first]
                and route[0] in graph.successors[r] and graph.shape_length_m[j] >= 40):
            return [r, *route]
    return None


def test_a_trip_that_turns_round_at_its_start_keeps_its_u_turn(graph, tmp_path):
    # SUMO's trips often do: the departure edge points away from the destination
    ids = sorted(graph.edge_ids)
    paths = (graph.net.getShortestPath(graph.net.getEdge(a), graph.net.getEdge(b), vClass="passenger")[0]
             for a in ids[::13] for b in ids[::-17] if a != b)
    routes = ([e.getID() for e in p] for p in paths if p and len(p) >= 6)
    route = next(u for r in routes if (u := _u_turn_start(graph, r)) is not None)
    for seed in range(3):
        result, _ = _match(graph, _trip(graph, route), tmp_path, noise_m=10.0, seed=seed)
        assert list(result.trips.iloc[0]["edges"]) == route


def test_a_standing_car_does_not_turn_round_or_loop(graph, tmp_path):
    route = _long_route(graph, 1200.0)
    trip = _trip(graph, route)
    # a minute standing at the end of the third edge (a red light, a queue): its fixes drift
    exits = np.asarray(trip["exit_times_s"].iloc[0])
    exits[2:] += 60.0
    trip = trip.assign(exit_times_s=[list(exits)], arrival_s=exits[-1])
    for seed in range(3):
        result, _ = _match(graph, trip, tmp_path, noise_m=10.0, interval_s=1.0, seed=seed)
        assert list(result.trips.iloc[0]["edges"]) == route


def test_an_outlier_fix_is_passed_by(graph, tmp_path):
    route = _long_route(graph, 1200.0)
    trip = _trip(graph, route)
    spec = GpsTraceSpec(interval_s=5.0, noise_m=5.0, seed=0, **QUIET)
    points = synthesize_gps(trip, graph, spec)
    # one fix in the middle thrown 45 m sideways (multipath): within the search radius of other roads
    k = len(points) // 2
    x, y = graph.lonlat_to_xy(points["lon"].to_numpy(), points["lat"].to_numpy())
    dx, dy = x[k + 1] - x[k - 1], y[k + 1] - y[k - 1]
    norm = max(float(np.hypot(dx, dy)), 1e-6)
    x[k], y[k] = x[k] - 45.0 * dy / norm, y[k] + 45.0 * dx / norm
    lon, lat = graph.xy_to_lonlat(x, y)
    points = points.assign(lon=lon, lat=lat)
    result = mm.match_trips(points, graph.net_file, mm.MatchSettings(gps_error_m=5.0), cache_dir=tmp_path / "t",
                            graph=graph)
    assert list(result.trips.iloc[0]["edges"]) == route


def test_the_hmm_turns_only_where_sumo_connects_and_its_table_reads_back_paths(graph, tmp_path):
    from calibration import hmm_matching as hmm

    cg = hmm.connection_graph(graph, u_turn_penalty_m=30.0)
    table = hmm.build_road_table(cg, 300.0, tmp_path)
    # read back from the cache: the same table
    again = hmm.build_road_table(cg, 300.0, tmp_path)
    assert np.array_equal(table.key, again.key) and np.allclose(table.cost_m, again.cost_m)
    weight = {(int(a), int(b)): float(w) for a in range(cg.n_edges)
              for b, w in zip(cg.target[cg.indptr[a]:cg.indptr[a + 1]], cg.weight_m[cg.indptr[a]:cg.indptr[a + 1]],
                              strict=True)}
    rng = np.random.default_rng(0)
    for k in rng.choice(len(table.key), size=200, replace=False):
        src, dst = divmod(int(table.key[k]), cg.n_edges)
        path = table.path(src, dst)
        chain = [src, *path]
        # every step is a connection SUMO has, and the cost is what its arcs add up to (to dst's start)
        assert all(graph.edge_ids[b] in graph.successors[graph.edge_ids[a]] for a, b in itertools.pairwise(chain))
        cost = sum(weight[(a, b)] for a, b in itertools.pairwise(chain)) - graph.shape_length_m[dst]
        assert cost == pytest.approx(table.cost_m[k]) and cost <= 300.0 + 1e-6
    # and a turnaround costs its penalty: an edge and its reverse, joined by a U-turn connection
    a, b = next((a, b) for (a, b) in weight if graph.from_node[b] == graph.to_node[a]
                and graph.to_node[b] == graph.from_node[a])
    gap = float(np.hypot(*(graph.shapes_xy[b][0] - graph.shapes_xy[a][-1])))
    assert table.lookup(np.array([a]), np.array([b]))[0] == pytest.approx(gap + 30.0)


@pytest.fixture(scope="module")
def service_road_net(tmp_path_factory):
    """A two-way main road with a one-way service road 28 m beside it, joined at both ends."""
    folder = tmp_path_factory.mktemp("service")
    (folder / "n.nod.xml").write_text("""<nodes>
  <node id="w" x="13.5000" y="52.4300"/> <node id="a" x="13.5030" y="52.4300"/>
  <node id="b" x="13.5090" y="52.4300"/> <node id="e" x="13.5120" y="52.4300"/>
  <node id="sa" x="13.5033" y="52.43025"/> <node id="sb" x="13.5087" y="52.43025"/>
</nodes>""")
    (folder / "n.edg.xml").write_text("""<edges>
  <edge id="w_a" from="w" to="a" numLanes="2" speed="13.9"/> <edge id="a_w" from="a" to="w" numLanes="2" speed="13.9"/>
  <edge id="a_b" from="a" to="b" numLanes="2" speed="13.9"/> <edge id="b_a" from="b" to="a" numLanes="2" speed="13.9"/>
  <edge id="b_e" from="b" to="e" numLanes="2" speed="13.9"/> <edge id="e_b" from="e" to="b" numLanes="2" speed="13.9"/>
  <edge id="a_sa" from="a" to="sa" speed="5.5"/> <edge id="sa_sb" from="sa" to="sb" speed="5.5"/>
  <edge id="sb_b" from="sb" to="b" speed="5.5"/>
</edges>""")
    net = folder / "n.net.xml"
    subprocess.run([sumo_binary("netconvert"), "--node-files", str(folder / "n.nod.xml"), "--edge-files",
                    str(folder / "n.edg.xml"), "--proj.plain-geo", "true", "--proj.utm", "true", "-o", str(net)],
                   check=True, capture_output=True)
    return mm.build_graph(net)


@pytest.mark.parametrize("route", [["w_a", "a_b", "b_e"], ["w_a", "a_sa", "sa_sb", "sb_b", "b_e"]],
                         ids=["main road", "service road"])
def test_the_main_road_and_its_parallel_service_road_are_told_apart(service_road_net, route, tmp_path):
    result, _ = _match(service_road_net, _trip(service_road_net, route, speed_mps=8.0), tmp_path, noise_m=5.0)
    assert list(result.trips.iloc[0]["edges"]) == route


def test_repair_routes_gaps_and_illegal_turns_with_sumos_router(graph):
    route = _long_route(graph, 800.0)
    # a disconnected match: two edges of the route left out
    repaired = mm.repair_route(graph, [route[0]] + route[3:])
    assert repaired.edges == route and repaired.inserted == 2 and not repaired.reason
    # every pair of the repaired route is a connection SUMO has
    assert all(b in graph.successors[a] for a, b in zip(repaired.edges, repaired.edges[1:], strict=False))
    # an edge that no path reaches from the route is left out, and said so
    island = next(e for e in sorted(graph.edge_ids) if all(e not in s for s in graph.successors.values()))
    dead = mm.repair_route(graph, route[:3] + [island])
    assert dead.edges[:3] == route[:3] and dead.dropped >= 1


def test_exit_times_interpolate_fixes_along_the_route():
    lengths = np.array([100.0, 50.0, 150.0])
    # fixes at 0, 125 and 300 m at t = 0, 25 and 40 s; one fix falling back is held
    exits = mm.exit_times_s(lengths, np.array([0.0, 125.0, 120.0, 300.0]), np.array([0.0, 25.0, 30.0, 40.0]))
    # (the car stood at 125 m from 25 to 30 s, so it reached 150 m at 30 + 25/175 x 10 s)
    assert exits == pytest.approx([20.0, 30.0 + 25.0 / 175.0 * 10.0, 40.0])


def test_table_bound_grows_with_the_sampling_interval():
    assert mm.table_bound_for(1) == 300.0
    assert mm.table_bound_for(15) == 800.0
    assert mm.table_bound_for(30) == 1500.0


@pytest.mark.parametrize("group_fixes", [20_000, 50])
def test_the_hmm_matches_a_chunk_of_traces_as_it_matches_each_alone(graph, tmp_path, monkeypatch, group_fixes):
    """The layers of many traces are built at once (in groups of whole traces); no transition may join two traces."""
    from calibration import hmm_matching as hmm

    monkeypatch.setattr(mm, "_LAYER_GROUP_FIXES", group_fixes)

    routes = [_long_route(graph, 1500.0), _u_turn_route(graph), _long_route(graph, 700.0)]
    trips = pd.concat([_trip(graph, r, t0=30_000.0 + 600 * k).assign(trip_id=f"t{k}") for k, r in enumerate(routes)],
                      ignore_index=True)
    # outliers, dropouts and gaps on: the ways round an outlier and the searched gaps are in play
    points = synthesize_gps(trips, graph, GpsTraceSpec(interval_s=5.0, noise_m=10.0, seed=3, outlier_share=0.05,
                                                       dropout_share=0.1, gap_share=0.05))
    settings = mm.MatchSettings(gps_error_m=10.0)
    together = mm.match_trips(points, graph.net_file, settings, cache_dir=tmp_path, graph=graph)
    assert len(together.trips) == len(routes)
    for trip_id, row in together.trips.set_index("trip_id").iterrows():
        at = (points["trip_id"] == trip_id).to_numpy()
        alone = mm.match_trips(points[at].reset_index(drop=True), graph.net_file, settings, cache_dir=tmp_path,
                               graph=graph)
        assert list(alone.trips.iloc[0]["edges"]) == list(row["edges"])
        assert alone.trips.iloc[0]["exit_times_s"] == pytest.approx(row["exit_times_s"])
        # and the trace through hmm_matching alone, its candidates and layers its own
        x, y = graph.lonlat_to_xy(points.loc[at, "lon"].to_numpy(), points.loc[at, "lat"].to_numpy())
        path = hmm.match_trace(mm._matcher(graph, settings, together.table_bound_m, tmp_path), x, y)
        assert path.pieces and np.all(path.fix_distance_m[path.fix_piece >= 0] <= 50.0)
