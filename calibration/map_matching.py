"""Map matching: GPS trips onto the SUMO network, drivable routes, exit times, match quality.

The matcher is Fast Map Matching (``fastmm``: an HMM whose transitions come from a
precomputed table of shortest paths up to a distance bound, the UBODT) on a graph built
from the SUMO network itself — edge shapes in the network's projected coordinates, only
the edges a passenger car may use — so that a matched edge is a SUMO edge id.
``sumolib.route.mapTrace`` is the alternative (``matcher: sumolib``); docs/benchmarks.md
has the measurement that chose between them.

fastmm's graph is one of nodes and edges: it knows nothing of SUMO's connections, so a
matched route may take a turn SUMO forbids, and a gap between two matched pieces of a
trace (a dropout longer than the table's bound) leaves it disconnected. Every matched
route is therefore checked pair by pair against the network's connections and repaired
with SUMO's router (sumolib's Dijkstra over connections, passenger class); a trip that
cannot be repaired is rejected with the reason.
"""

from __future__ import annotations

import hashlib
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from calibration._errors import InputError

VCLASS = "passenger"
MatcherKind = Literal["hmm", "fastmm", "sumolib"]

# Reasons a trip is rejected after matching (the quality table's ``reason``).
NO_CANDIDATES = "no road within the search radius of its fixes"
UNREPAIRABLE = "matched pieces not joined by any drivable path"
POOR_MATCH = "poorly matched"


@dataclass(frozen=True)
class MatchSettings:
    """How traces are matched (the numbers of the configuration's ``matching`` section).

    Attributes
    ----------
    matcher
        ``hmm`` (default: `calibration.hmm_matching`, on SUMO's connections), ``fastmm`` or
        ``sumolib`` (``sumolib.route.mapTrace``).
    gps_error_m
        Standard deviation of a fix's position (m); the HMM's emission width.
    search_radius_m
        Candidate roads around a fix (m); None: max(50, 4 x gps_error_m).
    max_candidates
        Candidate roads per fix.
    reverse_tolerance_m
        How far a fix may fall back along the same edge (noise, m); None: gps_error_m.
    table_bound_m
        The shortest-path table's distance bound (m); None: sized from the sampling
        interval (`table_bound_for`).
    max_mean_distance_m
        Trips whose fixes lie further from the matched road on average are
        rejected as poorly matched (m).
    min_matched_share
        Trips with a smaller share of fixes on the matched route are rejected.
    max_repair_m
        Longest path the router may insert to join two matched pieces (m).
    max_loop_m
        A route back onto an edge it drove less than this before is a matching loop, cut (m).
    max_spur_m
        An out-and-back into a side street shorter than this, where a direct turn exists,
        is a matching spur, cut (m).
    end_tolerance_m
        A trip's first (last) fix this close to its edge's end (start) puts the
        trip's start (end) on the next (previous) edge (m); None: 2.5 x gps_error_m.
    transition_beta_m
        ``hmm``: scale of the transition cost |road - straight distance| (m); None:
        max(10, 2 x the sampling interval in s), as the difference grows with the distance between fixes.
    u_turn_penalty_m
        ``hmm``: what a turnaround costs beyond its length (m).
    """

    matcher: MatcherKind = "hmm"
    gps_error_m: float = 10.0
    search_radius_m: float | None = None
    max_candidates: int = 8
    reverse_tolerance_m: float | None = None
    table_bound_m: float | None = None
    max_mean_distance_m: float = 40.0
    min_matched_share: float = 0.6
    max_repair_m: float = 5000.0
    max_loop_m: float = 400.0
    max_spur_m: float = 150.0
    end_tolerance_m: float | None = None
    transition_beta_m: float | None = None
    u_turn_penalty_m: float = 30.0
    end_scale_m: float = 5.0
    outlier_cost: float = 5.0
    min_end_edge_m: float = 20.0
    hmm_cleanup: bool = True

    @property
    def radius_m(self) -> float:
        """Return the candidate search radius in metres (default: 4 GPS errors, at least 50 m)."""
        return self.search_radius_m if self.search_radius_m is not None else max(50.0, 4.0 * self.gps_error_m)

    @property
    def reverse_m(self) -> float:
        """Return the reverse-movement tolerance in metres (default: the GPS error)."""
        return self.reverse_tolerance_m if self.reverse_tolerance_m is not None else self.gps_error_m

    def hmm_settings(self, sampling_interval_s: float = 5.0):
        """Return the numbers of `calibration.hmm_matching`'s HMM for fixes every ``sampling_interval_s``."""
        from calibration.hmm_matching import HmmSettings

        beta = self.transition_beta_m if self.transition_beta_m is not None else max(10.0, 2.0 * sampling_interval_s)
        reverse = self.reverse_tolerance_m if self.reverse_tolerance_m is not None else 2.0 * self.gps_error_m
        return HmmSettings(gps_error_m=self.gps_error_m, radius_m=self.radius_m, max_candidates=self.max_candidates,
                           beta_m=beta, u_turn_penalty_m=self.u_turn_penalty_m, reverse_m=reverse,
                           end_scale_m=self.end_scale_m, outlier_cost=self.outlier_cost,
                           min_end_edge_m=self.min_end_edge_m)


def table_bound_for(sampling_interval_s: float, *, speed_mps: float = 25.0, factor: float = 2.0,
                    floor_m: float = 300.0, cap_m: float = 3000.0) -> float:
    """Return the shortest-path table's bound for fixes every ``sampling_interval_s`` (m).

    Two fixes are at most ``speed_mps × interval`` apart as the crow flies; the road
    between them is longer, so ``factor`` of it, rounded up to 100 m, within
    [``floor_m``, ``cap_m``]. The table grows with the square of the bound on a grid
    network, so it is not made larger than the data need; a longer gap (a dropout) is
    joined by the router (`repair_route`).
    """
    bound = factor * speed_mps * max(float(sampling_interval_s), 1.0)
    return float(min(cap_m, max(floor_m, math.ceil(bound / 100.0) * 100.0)))


# --- the graph --------------------------------------------------------------------------------

@dataclass
class MatchGraph:
    """The passenger network as the matcher sees it: SUMO edges, their shapes in network x/y.

    Attributes
    ----------
    net_file
        The SUMO network.
    edge_ids
        SUMO edge id of each graph edge (its integer id is the position).
    shapes_xy
        Each edge's shape in the network's projected coordinates (m).
    shape_length_m
        Each shape's length (positions along a route are measured on shapes).
    successors
        Edge id → edge ids a passenger car may turn into (SUMO's connections).
    digest
        SHA-256 of the graph's contents (ids, nodes, shapes): the table cache's key.
    """

    net_file: Path
    edge_ids: list[str]
    shapes_xy: list[np.ndarray]
    shape_length_m: np.ndarray
    from_node: np.ndarray
    to_node: np.ndarray
    successors: dict[str, set[str]]
    digest: str
    index: dict[str, int] = field(repr=False)
    net: Any = field(repr=False)  # sumolib.net.Net (sumolib has no type information)
    _tree: object = field(default=None, repr=False)
    _predecessors: dict | None = field(default=None, repr=False)

    def _points(self):
        """Return a KD-tree over the shapes densified to 5 m, each point's edge and offset (m)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            xy, edge, offset = [], [], []
            for i, shape in enumerate(self.shapes_xy):
                seg = np.hypot(*np.diff(shape, axis=0).T) if len(shape) > 1 else np.zeros(0)
                cum = np.concatenate([[0.0], np.cumsum(seg)])
                at = np.linspace(0.0, cum[-1], max(2, int(np.ceil(cum[-1] / 5.0)) + 1))
                xy.append(np.column_stack([np.interp(at, cum, shape[:, 0]), np.interp(at, cum, shape[:, 1])]))
                edge.append(np.full(len(at), i))
                offset.append(at)
            self._tree = (cKDTree(np.concatenate(xy)), np.concatenate(edge), np.concatenate(offset))
        return self._tree

    def nearby_edges(self, x: float, y: float, radius_m: float) -> list[tuple[int, float, float]]:
        """Return (edge index, distance m, offset m) of each edge within ``radius_m`` of a point, nearest first."""
        tree, edge, offset = self._points()
        hits = tree.query_ball_point([x, y], radius_m)
        best: dict[int, tuple[float, float]] = {}
        for h in hits:
            d = float(np.hypot(*(tree.data[h] - (x, y))))
            if edge[h] not in best or d < best[edge[h]][0]:
                best[int(edge[h])] = (d, float(offset[h]))
        return sorted(((e, d, o) for e, (d, o) in best.items()), key=lambda r: r[1])

    def lonlat_to_xy(self, lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return network x/y (m) of WGS84 points, as netconvert projected the network."""
        proj = self.net.getGeoProj()
        x, y = proj(np.asarray(lon, dtype=float), np.asarray(lat, dtype=float))
        x_off, y_off = self.net.getLocationOffset()
        return np.asarray(x) + x_off, np.asarray(y) + y_off

    def xy_to_lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return WGS84 lon/lat of network x/y points."""
        proj = self.net.getGeoProj()
        x_off, y_off = self.net.getLocationOffset()
        lon, lat = proj(np.asarray(x, dtype=float) - x_off, np.asarray(y, dtype=float) - y_off, inverse=True)
        return np.asarray(lon), np.asarray(lat)


def build_graph(net_file: Path) -> MatchGraph:
    """Return the matching graph of a SUMO network: passenger edges, shapes in network x/y."""
    import sumolib

    net_file = Path(net_file)
    if not net_file.exists():
        msg = f"network file {net_file} does not exist."
        raise InputError(msg)
    net = sumolib.net.readNet(str(net_file), withInternal=False)
    if not net.hasGeoProj():
        msg = (f"{net_file} is not geo-referenced, so GPS points (lon/lat) cannot be placed on it. Build it "
               f"from OSM (network: city.osm) or with netconvert --proj.utm.")
        raise InputError(msg)
    edges = [e for e in net.getEdges() if e.getFunction() != "internal" and e.allows(VCLASS)]
    ids = [e.getID() for e in edges]
    known = set(ids)
    nodes: dict[str, int] = {}
    shapes, from_node, to_node = [], [], []
    h = hashlib.sha256()
    for edge in edges:
        shape = np.asarray(edge.getShape(), dtype=float)
        shapes.append(shape)
        from_node.append(nodes.setdefault(edge.getFromNode().getID(), len(nodes)))
        to_node.append(nodes.setdefault(edge.getToNode().getID(), len(nodes)))
        h.update(edge.getID().encode() + b"\0" + np.round(shape, 2).tobytes())
        h.update(f"{from_node[-1]},{to_node[-1]}".encode())
    successors = {
        e.getID(): {to.getID() for to, conns in e.getOutgoing().items()
                    if to.getID() in known and any(c.getFromLane().allows(VCLASS) for c in conns)}
        for e in edges
    }
    lengths = np.array([float(np.hypot(*np.diff(s, axis=0).T).sum()) if len(s) > 1 else 0.0 for s in shapes])
    return MatchGraph(net_file=net_file, edge_ids=ids, shapes_xy=shapes, shape_length_m=lengths,
                      from_node=np.array(from_node), to_node=np.array(to_node), successors=successors,
                      digest=h.hexdigest(), index={e: i for i, e in enumerate(ids)}, net=net)


def build_fastmm_matcher(graph: MatchGraph, table_bound_m: float, cache_dir: Path):
    """Return a ``fastmm.FastMapMatch`` on ``graph``; its table is kept in ``cache_dir`` by graph content.

    fastmm keys its own cache by a hash of sampled edges; here the folder is named by the
    SHA-256 of the whole graph and the bound, so a changed network never meets a stale table.
    """
    import fastmm

    network = fastmm.Network()
    for i, (shape, a, b) in enumerate(zip(graph.shapes_xy, graph.from_node, graph.to_node, strict=True)):
        network.add_edge(i, source=int(a), target=int(b), geom=[(float(x), float(y)) for x, y in shape])
    network.finalize()
    folder = Path(cache_dir) / f"{graph.digest[:16]}-{table_bound_m:.0f}m"
    folder.mkdir(parents=True, exist_ok=True)
    matcher = fastmm.FastMapMatch(network, fastmm.TransitionMode.SHORTEST,
                                  max_distance_between_candidates=float(table_bound_m), cache_dir=folder)
    # The matcher holds the network by reference only: keep it alive as long as the matcher.
    return _FastmmMatcher(matcher, network)


@dataclass(frozen=True)
class _FastmmMatcher:
    matcher: Any  # fastmm's matcher and network (fastmm has no type information)
    network: Any

    def match(self, *args, **kwargs):
        return self.matcher.match(*args, **kwargs)


# --- one trace ----------------------------------------------------------------------------

@dataclass
class MatchedTrace:
    """One trace matched: pieces of route and where each fix sits on them.

    ``pieces`` is a list of edge-index lists (one per connected matched piece, in order);
    ``fix_piece``, ``fix_edge`` (position in its piece), ``fix_offset_m`` (along the edge's
    shape) and ``fix_distance_m`` (fix to road) are -1 / NaN for an unmatched fix.
    """

    pieces: list[list[int]]
    fix_piece: np.ndarray
    fix_edge: np.ndarray
    fix_offset_m: np.ndarray
    fix_distance_m: np.ndarray


def _empty_trace(n: int) -> MatchedTrace:
    return MatchedTrace([], np.full(n, -1), np.full(n, -1), np.full(n, np.nan), np.full(n, np.nan))


def match_fastmm(matcher, x: np.ndarray, y: np.ndarray, t: np.ndarray, settings: MatchSettings) -> MatchedTrace:
    """Return the fastmm match of one trace (network x/y in m, times in s)."""
    import fastmm

    trace = _empty_trace(len(x))
    trajectory = fastmm.Trajectory.from_xyt_tuples(list(zip(x.tolist(), y.tolist(), t.tolist(), strict=True)))
    result = matcher.match(trajectory, max_candidates=settings.max_candidates,
                           candidate_search_radius=settings.radius_m, gps_error=settings.gps_error_m,
                           reverse_tolerance=settings.reverse_m)
    for sub in result.subtrajectories:
        if sub.error_code != fastmm.MatchErrorCode.SUCCESS or not sub.segments:
            continue
        piece: list[int] = []
        k = len(trace.pieces)
        for segment in sub.segments:
            ids = [e.edge_id for e in segment.edges]
            if not piece:
                piece.extend(ids)
                _place(trace, segment.p0, k, 0)
            else:  # a segment starts on the edge the one before ended on
                piece.extend(ids[1:] if ids and ids[0] == piece[-1] else ids)
            _place(trace, segment.p1, k, len(piece) - 1)
        trace.pieces.append(piece)
    return trace


def _place(trace: MatchedTrace, candidate, piece: int, edge_pos: int) -> None:
    i = int(candidate.trajectory_index)
    trace.fix_piece[i] = piece
    trace.fix_edge[i] = edge_pos
    trace.fix_offset_m[i] = float(candidate.offset_from_start_of_edge)
    trace.fix_distance_m[i] = float(candidate.perpendicular_distance_to_matched_geometry)


def match_sumolib(graph: MatchGraph, x: np.ndarray, y: np.ndarray, settings: MatchSettings,
                  table_bound_m: float) -> MatchedTrace:
    """Return the ``sumolib.route.mapTrace`` match of one trace (network x/y in m)."""
    from sumolib.geomhelper import polygonOffsetWithMinimumDistanceToPoint, positionAtShapeOffset
    from sumolib.route import mapTrace

    trace = _empty_trace(len(x))
    indices: list[int | None] = []
    route = mapTrace(list(zip(x.tolist(), y.tolist(), strict=True)), graph.net, settings.radius_m,
                     vClass=VCLASS, fillGaps=table_bound_m, resultIndices=indices)
    if not route:
        return trace
    piece = [graph.index[e.getID()] for e in route if e.getID() in graph.index]
    trace.pieces.append(piece)
    for i, r in enumerate(indices[:len(x)]):
        if r is None or r >= len(route):
            continue
        shape = route[r].getShape()
        offset = polygonOffsetWithMinimumDistanceToPoint((x[i], y[i]), shape, perpendicular=False)
        px, py = positionAtShapeOffset(shape, offset)
        trace.fix_piece[i], trace.fix_edge[i] = 0, r
        trace.fix_offset_m[i] = offset
        trace.fix_distance_m[i] = math.hypot(px - x[i], py - y[i])
    return trace


def place_lone_fixes(graph: MatchGraph, trace: MatchedTrace, x: np.ndarray, y: np.ndarray,
                     settings: MatchSettings) -> MatchedTrace:
    """Return ``trace`` with each fix the matcher left out (alone after a gap) put on a road of its own piece.

    fastmm splits a trace where two fixes are further apart than its table reaches (a
    dropout); a fix left alone between two gaps — often the trip's last — has no segment
    and is dropped. Here each such fix goes to the nearby edge (within the search radius)
    that is cheapest to reach from the piece before it (or to reach the piece after it, at
    the start): road distance by SUMO's router plus twice the fix's distance to the edge.
    """
    lone = np.flatnonzero(trace.fix_piece < 0)
    if lone.size == 0 or not trace.pieces:
        return trace
    # Pieces as records ordered by their first fix, so new pieces fall in between by time.
    records = []
    for k, piece in enumerate(trace.pieces):
        fixes = np.flatnonzero(trace.fix_piece == k)
        records.append((int(fixes.min()) if fixes.size else -1, piece, fixes))
    for i in lone:
        before = [r for r in records if r[0] >= 0 and r[0] < i]
        after = [r for r in records if r[0] > i]
        nearby = graph.nearby_edges(float(x[i]), float(y[i]), settings.radius_m)[:settings.max_candidates]
        if not nearby or not (before or after):
            continue
        # One search over SUMO's connections from the piece before (or, at the start, backwards
        # from the piece after) reaches every candidate.
        if before:
            reach = road_distances_m(graph, before[-1][1][-1], settings.max_repair_m)
        else:
            reach = road_distances_m(graph, after[0][1][0], settings.max_repair_m, backwards=True)
        best, best_cost = None, np.inf
        for edge, d, offset in nearby:
            cost = reach.get(edge, np.inf) + 2.0 * d
            if cost < best_cost:
                best, best_cost = (edge, d, offset), cost
        if best is None:
            continue
        records.append((int(i), [best[0]], np.array([i])))
        records.sort(key=lambda r: r[0])
        trace.fix_edge[i] = 0
        trace.fix_offset_m[i] = best[2]
        trace.fix_distance_m[i] = best[1]
        trace.fix_piece[i] = -2  # placed; numbered below
    # Renumber the pieces in time order.
    order = sorted(range(len(records)), key=lambda k: records[k][0])
    new_pieces, fix_piece = [], np.full(len(x), -1)
    for new_k, k in enumerate(order):
        new_pieces.append(records[k][1])
        fix_piece[records[k][2]] = new_k
    trace.pieces = new_pieces
    trace.fix_piece = fix_piece
    return trace


def road_distances_m(graph: MatchGraph, source: int, max_m: float, *, backwards: bool = False) -> dict[int, float]:
    """Return the road distance (m) from the end of edge ``source`` to the end of each edge within ``max_m``.

    Dijkstra over SUMO's connections for the passenger class (the graph's successors);
    ``backwards`` searches against the driving direction, to the *start* of ``source``.
    """
    import heapq

    if backwards:
        if graph._predecessors is None:
            preds: dict[str, set[str]] = {}
            for a, succ in graph.successors.items():
                for b in succ:
                    preds.setdefault(b, set()).add(a)
            graph._predecessors = preds
        links = graph._predecessors
    else:
        links = graph.successors
    lengths = graph.shape_length_m
    dist = {source: 0.0}
    heap = [(0.0, source)]
    while heap:
        d, e = heapq.heappop(heap)
        if d > dist.get(e, np.inf) or d > max_m:
            continue
        for nxt_id in links.get(graph.edge_ids[e], ()):
            nxt = graph.index[nxt_id]
            nd = d + float(lengths[nxt if not backwards else e])
            if nd < dist.get(nxt, np.inf):
                dist[nxt] = nd
                heapq.heappush(heap, (nd, nxt))
    return dist


# --- drivable routes and exit times -----------------------------------------------------------

@dataclass
class Repair:
    """A route checked against SUMO's connections: the drivable edges, or why there are none."""

    edges: list[str]
    inserted: int
    # position in ``edges`` of each edge of the input sequence (-1 where it was dropped)
    position: list[int]
    reason: str = ""
    dropped: int = 0


def repair_route(graph: MatchGraph, sequence: list[str], *, max_repair_m: float = 5000.0) -> Repair:
    """Return ``sequence`` made drivable in SUMO: each pair not joined by a connection is routed.

    SUMO's router (sumolib's Dijkstra over the network's connections, passenger class)
    fills every gap and replaces every turn SUMO does not allow by the shortest legal way
    between the two edges. An edge no path leaves or reaches (the matcher turned round at a
    dead end SUMO has no turnaround for) is left out; more than a tenth of the edges (and
    more than two) left out makes the trip unrepairable (``reason`` says why).
    """
    if not sequence:
        return Repair([], 0, [], NO_CANDIDATES)
    edges = [sequence[0]]
    position = [0]
    inserted = dropped = 0
    for nxt in sequence[1:]:
        last = edges[-1]
        if nxt == last:
            position.append(len(edges) - 1)
            continue
        if nxt in graph.successors.get(last, ()):
            edges.append(nxt)
            position.append(len(edges) - 1)
            continue
        path = _router(graph, last, nxt, max_repair_m)
        if path is None and len(edges) > 1:
            # A matched edge no drivable path leaves (a dead end the matcher turned round in):
            # route from the edge before it instead, the edge dropped.
            path = _router(graph, edges[-2], nxt, max_repair_m)
            if path is not None:
                edges.pop()
                position = [min(p, len(edges) - 1) for p in position]
                dropped += 1
        if path is None:
            # an edge no path reaches from here: leave it out (its fixes stay on the edge before)
            dropped += 1
            position.append(len(edges) - 1)
            continue
        middle = [e.getID() for e in path[1:-1]]
        inserted += len(middle)
        edges.extend(middle + [nxt])
        position.append(len(edges) - 1)
    if dropped > max(2, len(sequence) // 10):
        return Repair(edges, inserted, position,
                      f"{UNREPAIRABLE} ({dropped} matched edges reached by no drivable path)")
    return Repair(edges, inserted, position, dropped=dropped)


def _router(graph: MatchGraph, source: str, target: str, max_m: float) -> list | None:
    """Return SUMO's shortest path (sumolib, passenger class, over connections) from source to target, or None."""
    path, _ = graph.net.getShortestPath(graph.net.getEdge(source), graph.net.getEdge(target), maxCost=max_m,
                                        vClass=VCLASS)
    return path


def remove_short_loops(edges: list[str], lengths_m: np.ndarray,
                       max_loop_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Return each edge's position in the route without short loops (-1: cut), and the kept mask.

    A route that comes back onto an edge it has just driven, within ``max_loop_m``, went
    round a block or back and forth on a two-way street only in the matcher: a fix
    fallen a few metres behind looks like a car that turned round. A U-turn trip drives
    the opposite edge, never the same one twice, so it keeps its U-turn.
    """
    n = len(edges)
    keep = np.ones(n, dtype=bool)
    last_seen: dict[str, int] = {}
    i = 0
    cum = np.concatenate([[0.0], np.cumsum(lengths_m)])
    while i < n:
        e = edges[i]
        j = last_seen.get(e)
        if j is not None and keep[j] and cum[i] - cum[j + 1] <= max_loop_m:
            keep[j + 1:i + 1] = False  # the loop and the repeated edge: edge j stands for both
            for k in range(j + 1, i + 1):
                if last_seen.get(edges[k]) == k:
                    del last_seen[edges[k]]
        else:
            last_seen[e] = i
        i += 1
    # an edge cut stands at the last kept edge before it
    kept_position = np.cumsum(keep) - 1
    return np.where(keep, kept_position, -1), keep


def remove_short_spurs(graph: MatchGraph, edges: list[str], max_spur_m: float) -> np.ndarray:
    """Return a keep-mask of ``edges`` without short out-and-back spurs.

    Near a junction a noisy fix can pull the route a few metres into a side street and
    back (a U-turn at the end of it): ``p, a, …, reverse(a), n`` where ``p`` turns into
    ``n`` directly. Such a spur of at most ``max_spur_m`` is cut. A U-turn at a trip's
    start or end, or one with no direct turn around it, stays.
    """
    keep = np.ones(len(edges), dtype=bool)
    changed = True
    while changed:
        changed = False
        route = [e for e, k in zip(edges, keep, strict=True) if k]
        where = np.flatnonzero(keep)
        idx = [graph.index[e] for e in route]
        for k in range(1, len(route) - 2):
            a, b = idx[k], idx[k + 1]
            if not (graph.from_node[b] == graph.to_node[a] and graph.to_node[b] == graph.from_node[a]):
                continue  # no U-turn here
            lo, hi = k, k + 1  # widen while the route retraces itself
            while lo - 1 >= 1 and hi + 1 <= len(route) - 2 and (
                    graph.from_node[idx[hi + 1]] == graph.to_node[idx[lo - 1]]
                    and graph.to_node[idx[hi + 1]] == graph.from_node[idx[lo - 1]]):
                lo, hi = lo - 1, hi + 1
            length = float(graph.shape_length_m[idx[lo:hi + 1]].sum())
            if length <= max_spur_m and route[hi + 1] in graph.successors.get(route[lo - 1], ()):
                keep[where[lo:hi + 1]] = False
                changed = True
                break
    return keep


def exit_times_s(route_length_m: np.ndarray, fix_position_m: np.ndarray, fix_time_s: np.ndarray) -> np.ndarray:
    """Return the time each route edge is left, from fixes placed along the route.

    ``route_length_m`` are the edges' lengths in driving order; ``fix_position_m`` the
    matched fixes' distance along the route (made non-decreasing: a fix that falls back
    is noise), ``fix_time_s`` their times. An edge end between two fixes is passed at the
    time interpolated linearly in distance; the last edge is left at the last fix.
    """
    ends = np.cumsum(route_length_m)
    position = np.maximum.accumulate(np.asarray(fix_position_m, dtype=float))
    times = np.interp(ends, position, np.asarray(fix_time_s, dtype=float))
    times[-1] = fix_time_s[-1]
    return np.maximum.accumulate(times)


# --- trips ------------------------------------------------------------------------------------

@dataclass
class MatchResult:
    """What matching a set of GPS trips gives back.

    Attributes
    ----------
    trips
        The matched trips in the trip contract (``trip_id``, ``date``, ``depart_s``,
        ``arrival_s``, ``edges``, ``exit_times_s``, origin and destination lon/lat).
    quality
        One row per trip, matched or rejected: ``n_fixes``, ``matched_share``,
        ``mean_distance_m``, ``p95_distance_m``, ``inserted_edges`` (by the router),
        ``dropped_edges`` (reached by no drivable path), ``pieces``, ``status``
        (``matched`` / ``rejected``), ``reason``, first fix ``lon``/``lat``.
    match_s
        Seconds spent matching (not counting the table build).
    table_build_s
        Seconds spent building or loading the shortest-path table.
    table_bound_m
        The table's bound.
    worker_peak_rss_mb
        The largest peak RSS of a worker process (`match_trips_parallel`), MB.
    """

    trips: pd.DataFrame
    quality: pd.DataFrame
    match_s: float
    table_build_s: float
    table_bound_m: float
    worker_peak_rss_mb: float = 0.0


def sampling_interval_s(points: pd.DataFrame) -> float:
    """Return the median time between consecutive fixes of a trip (s)."""
    t = points["time_s"].to_numpy(float)
    same = points["trip_id"].to_numpy()[1:] == points["trip_id"].to_numpy()[:-1]
    dt = np.diff(t)[same]
    return float(np.median(dt)) if dt.size else 1.0


# hmm: the fixes whose layers (every candidate pair of consecutive fixes) are built at once
_LAYER_GROUP_FIXES = 20_000


def match_trips(points: pd.DataFrame, net_file: Path, settings: MatchSettings = MatchSettings(), *,
                cache_dir: Path, table_bound_m: float | None = None, graph: MatchGraph | None = None
                ) -> MatchResult:
    """Return the trips of ``points`` (valid GPS fixes, `calibration.gps.GpsPoints.points`) matched.

    One process; `match_trips_parallel` spreads chunks of trips over worker processes.
    """
    import time

    graph = graph or _graph(str(net_file))
    interval_s = sampling_interval_s(points)
    bound = table_bound_m or settings.table_bound_m or table_bound_for(interval_s)
    start = time.perf_counter()
    matcher = _matcher(graph, settings, bound, cache_dir, interval_s)
    table_s = time.perf_counter() - start
    x, y = graph.lonlat_to_xy(points["lon"].to_numpy(), points["lat"].to_numpy())
    t = points["time_s"].to_numpy(float)
    ids = points["trip_id"].to_numpy()
    cut = np.flatnonzero(np.concatenate([[True], ids[1:] != ids[:-1], [True]]))
    dates = points["date"].to_numpy()
    lon, lat = points["lon"].to_numpy(float), points["lat"].to_numpy(float)
    trips, quality = [], []
    start = time.perf_counter()
    if settings.matcher == "hmm":  # the candidates and transitions of every fix in a few numpy calls
        from calibration.hmm_matching import candidates, layers, trace_layers

        found = candidates(matcher.index, x, y, matcher.settings.radius_m, matcher.settings.max_candidates)
        c_cut = np.searchsorted(found[0], cut)
        trace_of = np.repeat(np.arange(len(cut) - 1), np.diff(cut))
        # The layers of a group of whole traces at a time: every candidate pair of a chunk at
        # once would hold about 5 kB per fix.
        group_end = np.searchsorted(cut, cut + _LAYER_GROUP_FIXES, side="right") - 1
        group_stop = 0  # the layers of traces up to this one (excluded) are built
    for k, (a, b) in enumerate(zip(cut[:-1], cut[1:], strict=True)):
        if settings.matcher == "hmm":
            if k >= group_stop:
                group_stop = max(int(group_end[k]), k + 1)
                lo_g, hi_g = c_cut[k], c_cut[group_stop]
                g_found = (found[0][lo_g:hi_g], found[1][lo_g:hi_g], found[2][lo_g:hi_g], found[3][lo_g:hi_g])
                g_layers = layers(matcher, x, y, g_found, trace_of)
                l_cut = np.searchsorted(g_layers.fixes, cut)
            lo, hi = c_cut[k], c_cut[k + 1]
            trace = match_hmm(matcher, x[a:b], y[a:b], (found[0][lo:hi] - a, found[1][lo:hi], found[2][lo:hi],
                                                        found[3][lo:hi]),
                              trace_layers(g_layers, int(l_cut[k]), int(l_cut[k + 1]), int(a)))
        elif settings.matcher == "fastmm":
            trace = place_lone_fixes(graph, match_fastmm(matcher, x[a:b], y[a:b], t[a:b], settings), x[a:b], y[a:b],
                                     settings)
        else:
            trace = place_lone_fixes(graph, match_sumolib(graph, x[a:b], y[a:b], settings, bound), x[a:b], y[a:b],
                                     settings)
        trip, row = _trip_from_trace(graph, trace, t[a:b], settings)
        row |= {"trip_id": ids[a], "date": dates[a], "lon": lon[a], "lat": lat[a]}
        quality.append(row)
        if trip is not None:
            trips.append(trip | {"trip_id": ids[a], "date": dates[a], "origin_lon": lon[a], "origin_lat": lat[a],
                                 "destination_lon": lon[b - 1], "destination_lat": lat[b - 1]})
    match_s = time.perf_counter() - start
    columns = ["trip_id", "date", "depart_s", "arrival_s", "edges", "exit_times_s",
               "origin_lon", "origin_lat", "destination_lon", "destination_lat"]
    trip_frame = pd.DataFrame(trips, columns=columns)
    quality_columns = ["trip_id", "date", "n_fixes", "matched_share", "mean_distance_m", "p95_distance_m",
                       "inserted_edges", "dropped_edges", "pieces", "status", "reason", "lon", "lat"]
    return MatchResult(trips=trip_frame, quality=pd.DataFrame(quality, columns=quality_columns),
                       match_s=match_s, table_build_s=table_s, table_bound_m=bound)


def _matcher(graph: MatchGraph, settings: MatchSettings, bound_m: float, cache_dir: Path,
             sampling_interval_s: float = 5.0):
    """Return the matcher ``settings`` name on ``graph`` (None for sumolib, which needs none)."""
    if settings.matcher == "hmm":
        from calibration.hmm_matching import build_hmm_matcher

        return build_hmm_matcher(graph, settings.hmm_settings(sampling_interval_s), bound_m, cache_dir,
                                 max_gap_m=settings.max_repair_m)
    if settings.matcher == "fastmm":
        return build_fastmm_matcher(graph, bound_m, cache_dir)
    return None


def match_hmm(matcher, x: np.ndarray, y: np.ndarray, found: tuple | None = None, layers=None) -> MatchedTrace:
    """Return the `calibration.hmm_matching` match of one trace (network x/y in m; ``found``, ``layers``: its own)."""
    from calibration.hmm_matching import match_trace

    path = match_trace(matcher, x, y, found, layers)
    return MatchedTrace(path.pieces, path.fix_piece, path.fix_edge, path.fix_offset_m, path.fix_distance_m)


@lru_cache(maxsize=2)
def _graph(net_file: str) -> MatchGraph:
    return build_graph(Path(net_file))


def _trip_from_trace(graph: MatchGraph, trace: MatchedTrace, t: np.ndarray,
                     settings: MatchSettings) -> tuple[dict | None, dict]:
    """Return the trip (route, times) of one matched trace and its quality row."""
    n = len(t)
    matched = trace.fix_piece >= 0
    distance = trace.fix_distance_m[matched]
    row: dict[str, Any]  # counts, shares and the status text of one trip
    row = {"n_fixes": n, "matched_share": float(matched.mean()) if n else 0.0,
           "mean_distance_m": float(distance.mean()) if distance.size else np.nan,
           # np.percentile costs more than the rest of a trip's bookkeeping; the same 95th percentile (linear)
           "p95_distance_m": _p95(distance),
           "inserted_edges": 0, "dropped_edges": 0, "pieces": len(trace.pieces), "status": "rejected",
           "reason": ""}
    if not trace.pieces or matched.sum() < 2:
        row["reason"] = NO_CANDIDATES
        return None, row
    # The pieces in order, one edge sequence; each fix's edge found in it after repair.
    sequence: list[str] = []
    start_of_piece = []
    for piece in trace.pieces:
        start_of_piece.append(len(sequence))
        sequence.extend(graph.edge_ids[i] for i in piece)
    repair = repair_route(graph, sequence, max_repair_m=settings.max_repair_m)
    row["inserted_edges"] = repair.inserted
    row["dropped_edges"] = repair.dropped
    if repair.reason:
        row["reason"] = repair.reason
        return None, row
    if row["matched_share"] < settings.min_matched_share or row["mean_distance_m"] > settings.max_mean_distance_m:
        row["reason"] = (f"{POOR_MATCH} ({row['matched_share']:.0%} of fixes matched, mean distance "
                         f"{row['mean_distance_m']:.0f} m)")
        return None, row
    # Drop the route's edges before the first matched fix and after the last (a repair cannot add them,
    # but fastmm's first segment may begin on an edge the trip only touched).
    fix_seq = np.array([start_of_piece[p] + e for p, e in zip(trace.fix_piece[matched], trace.fix_edge[matched],
                                                                 strict=True)])
    fix_route = np.array(repair.position)[fix_seq]
    lengths = np.array([graph.shape_length_m[graph.index[e]] for e in repair.edges])
    offsets = np.clip(trace.fix_offset_m[matched], 0.0, lengths[fix_route])
    # Matching artefacts out: short loops, then short out-and-back spurs. A fix on a cut edge
    # stands at the end of the last kept edge before it (on a loop's repeated edge, at its own offset).
    edges = list(repair.edges)
    cleanup = settings.matcher != "hmm"
    if cleanup or settings.hmm_cleanup:
        _, keep = remove_short_loops(edges, lengths, settings.max_loop_m)
        edges, lengths, fix_route, offsets = _drop_edges(keep, edges, lengths, fix_route, offsets)
        keep = remove_short_spurs(graph, edges, settings.max_spur_m)
        edges, lengths, fix_route, offsets = _drop_edges(keep, edges, lengths, fix_route, offsets)
    repair.edges = edges
    # A trip's ends: a fix within end_tolerance_m of an edge's far end at the start (or of its
    # near end at the finish) is on the next (previous) edge as far as noise can tell.
    order = np.argsort(fix_route, kind="stable")
    tol = settings.end_tolerance_m if settings.end_tolerance_m is not None else 2.5 * settings.gps_error_m
    first_i, last_i = order[0], order[-1]
    first_length, last_length = lengths[fix_route[first_i]], lengths[fix_route[last_i]]
    trim = cleanup or settings.end_tolerance_m is not None
    if trim and fix_route[last_i] > fix_route[first_i] and offsets[first_i] > max(first_length - tol,
                                                                                      first_length / 2):
        at = fix_route == fix_route[first_i]
        offsets = np.where(at, lengths[fix_route[first_i]], offsets)
    if trim and fix_route[last_i] > fix_route[first_i] and offsets[last_i] < min(tol, last_length / 2):
        at = fix_route == fix_route[last_i]
        fix_route = np.where(at, fix_route[last_i] - 1, fix_route)
        offsets = np.where(at, lengths[fix_route[last_i]], offsets)
    cum_start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    position = cum_start[fix_route] + offsets
    first, last = int(fix_route.min()), int(fix_route.max())
    if first < last and offsets[fix_route == first].min() >= lengths[first] - 1e-6:
        first += 1  # the trip only touched the end of its first matched edge
    edges = repair.edges[first:last + 1]
    position = position - cum_start[first]
    fix_t = t[matched]
    exits = exit_times_s(lengths[first:last + 1], position, fix_t)
    row["status"] = "matched"
    # The trip starts and ends with its first and last fix, matched or not.
    exits[-1] = t[-1]
    return {"depart_s": float(t[0]), "arrival_s": float(t[-1]), "edges": edges,
            "exit_times_s": [float(v) for v in exits]}, row


def _p95(values: np.ndarray) -> float:
    """Return the 95th percentile (linear interpolation, as numpy's default), NaN if empty."""
    if values.size == 0:
        return float("nan")
    v = np.sort(values)
    at = 0.95 * (len(v) - 1)
    lo = int(at)
    hi = min(lo + 1, len(v) - 1)
    return float(v[lo] + (v[hi] - v[lo]) * (at - lo))


def _drop_edges(keep: np.ndarray, edges: list[str], lengths: np.ndarray, fix_route: np.ndarray,
                offsets: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Return the route without the edges ``keep`` is False for, its fixes moved onto the kept ones."""
    if keep.all():
        return edges, lengths, fix_route, offsets
    keep = keep.copy()
    keep[0] = True  # the first edge always stays (loops and spurs start after it)
    kept_before = np.maximum.accumulate(np.where(keep, np.arange(len(keep)), 0))
    names = np.array(edges, dtype=object)
    target = kept_before[fix_route]
    cut = ~keep[fix_route]
    same_edge = names[fix_route] == names[target]
    offsets = np.where(cut & ~same_edge, lengths[target], offsets)
    fix_route = (np.cumsum(keep) - 1)[target]
    return [e for e, k in zip(edges, keep, strict=True) if k], lengths[keep], fix_route, offsets


def _match_chunk(args: tuple) -> MatchResult:
    from calibration.profiling import own_peak_rss_mb

    points, net_file, settings, cache_dir, bound = args
    result = match_trips(points, Path(net_file), settings, cache_dir=Path(cache_dir), table_bound_m=bound)
    # measured in the worker, from its exec on: both getrusage figures count the fork's copy of the parent
    result.worker_peak_rss_mb = own_peak_rss_mb()
    return result


def match_trips_parallel(points: pd.DataFrame, net_file: Path, settings: MatchSettings = MatchSettings(), *,
                         cache_dir: Path, workers: int = 2, chunk_trips: int = 2000,
                         progress=None) -> MatchResult:
    """Return `match_trips` of ``points``, chunks of ``chunk_trips`` trips spread over ``workers`` processes.

    The shortest-path table is built once here and read from its cache by each worker.
    ``progress`` is called with a line after each chunk.
    """
    import time

    bound = settings.table_bound_m or table_bound_for(sampling_interval_s(points))
    start = time.perf_counter()
    graph = _graph(str(net_file))
    _matcher(graph, settings, bound, cache_dir)
    table_s = time.perf_counter() - start
    ids = points["trip_id"].to_numpy()
    trip_start = np.flatnonzero(np.concatenate([[True], ids[1:] != ids[:-1]]))
    bounds = list(trip_start[::chunk_trips]) + [len(points)]
    chunks = [points.iloc[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    args = [(c, str(net_file), settings, str(cache_dir), bound) for c in chunks]
    start = time.perf_counter()
    results = []
    if workers <= 1 or len(chunks) <= 1:
        for i, a in enumerate(args):
            results.append(_match_chunk(a))
            if progress:
                progress(f"matched chunk {i + 1}/{len(args)}")
    else:
        # spawn, not fork: the caller may run threads (Prefect), which a fork would copy half-way
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            for i, result in enumerate(pool.map(_match_chunk, args)):
                results.append(result)
                if progress:
                    progress(f"matched chunk {i + 1}/{len(args)}")
    wall = time.perf_counter() - start
    trips = pd.concat([r.trips for r in results], ignore_index=True)
    quality = pd.concat([r.quality for r in results], ignore_index=True)
    return MatchResult(trips=trips, quality=quality, match_s=wall, table_build_s=table_s, table_bound_m=bound,
                       worker_peak_rss_mb=max(r.worker_peak_rss_mb for r in results))

