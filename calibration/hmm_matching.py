"""An HMM map matcher on SUMO's connection graph: only the turns SUMO allows, U-turns at a cost.

Each fix's states are its candidate positions, the nearest point of each passenger edge
within the search radius. A state's emission is Gaussian in the fix's distance to the
road; a transition costs the difference between the road distance and the straight
distance of two consecutive fixes, ``|d_road - d_straight| / beta`` (Newson & Krumm, 2009).
The road distance is taken over SUMO's connections — the graph whose nodes are edges and
whose arcs are the turns a passenger car may take — so a matched route is drivable as it
comes, and a turnaround costs ``u_turn_penalty_m`` more than its length: a vehicle turns
round where its fixes go out and come back, not where noise makes one fix fall behind.

A fix that falls behind the one before on the same edge (a standing car's drifting fix)
stays on the edge for up to ``reverse_m``, at twice the cost of moving forward. Between
fixes further apart than the table's bound (a dropout) the road distances are searched
anew; fixes no drivable path joins start a new piece, which `map_matching.repair_route`
joins with SUMO's router.
"""

from __future__ import annotations

import hashlib
import heapq
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from calibration.map_matching import MatchGraph

# Segments of edge shapes are cut to this length at most, so a KD-tree over their
# midpoints finds every segment within the search radius plus half of it.
_SEGMENT_M = 20.0
_NEAREST_SEGMENTS = 24


@dataclass(frozen=True)
class HmmSettings:
    """The HMM's numbers (set from `map_matching.MatchSettings`).

    Attributes
    ----------
    gps_error_m
        Standard deviation of a fix's position (m): the emission's width.
    radius_m
        Candidate roads within this distance of a fix (m).
    max_candidates
        Candidates kept per fix, nearest first.
    beta_m
        Scale of the transition cost ``|d_road - d_straight|`` (m per unit of log-likelihood).
    u_turn_penalty_m
        Added to the road distance of each turnaround (m).
    reverse_m
        How far a fix may fall behind the one before on the same edge (m).
    end_scale_m
        A trip starts at the start of its first edge and ends at the end of its last, as
        SUMO drives a route: the first fix's candidates cost their offset from the edge's start,
        the last fix's their distance to the edge's end, divided by this (m). It decides between
        the two sides of a junction, where noise cannot.
    outlier_cost
        Log-likelihood given up by passing a fix by as an outlier (a fix 3.2 sigma off
        the road costs as much).
    min_end_edge_m, short_end_cost
        A trip starts and ends where a vehicle stands, not on the
        junction fragments netconvert leaves between OSM nodes (a third of a city's edges are
        under 16 m): a first or last edge shorter than ``min_end_edge_m`` costs ``short_end_cost``.
    """

    gps_error_m: float = 10.0
    radius_m: float = 50.0
    max_candidates: int = 8
    beta_m: float = 10.0
    u_turn_penalty_m: float = 30.0
    reverse_m: float = 20.0
    end_scale_m: float = 5.0
    outlier_cost: float = 5.0
    min_end_edge_m: float = 20.0
    short_end_cost: float = 5.0


# --- the connection graph and its table of road distances -----------------------------------------

@dataclass
class ConnectionGraph:
    """SUMO's connections as a graph of edges: arcs ``e -> f`` weighted by what entering ``f`` costs.

    ``weight_m`` of an arc is the junction's gap (straight line from the end of ``e``'s
    shape to the start of ``f``'s) plus ``f``'s length, plus the U-turn penalty when
    ``f`` leads back to where ``e`` came from.
    """

    indptr: np.ndarray
    target: np.ndarray
    weight_m: np.ndarray
    u_turn: np.ndarray
    length_m: np.ndarray
    digest: str
    arcs: list[list[tuple[int, float]]] = field(default_factory=list, repr=False)
    length_list: list[float] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        """Build the adjacency lists the shortest-path search reads."""
        # plain lists: Dijkstra in Python reads them many times faster than numpy scalars
        target, weight = self.target.tolist(), self.weight_m.tolist()
        self.arcs = [list(zip(target[a:b], weight[a:b], strict=True))
                     for a, b in zip(self.indptr[:-1].tolist(), self.indptr[1:].tolist(), strict=True)]
        self.length_list = self.length_m.tolist()

    @property
    def n_edges(self) -> int:
        """Return the number of edges."""
        return len(self.length_m)


def connection_graph(graph: MatchGraph, u_turn_penalty_m: float) -> ConnectionGraph:
    """Return the connection graph of ``graph`` with turnarounds costing ``u_turn_penalty_m`` extra."""
    n = len(graph.edge_ids)
    rows: list[tuple[int, int, float, bool]] = []
    for e, successors in graph.successors.items():
        a = graph.index[e]
        end = graph.shapes_xy[a][-1]
        for f in successors:
            b = graph.index[f]
            gap = float(np.hypot(*(graph.shapes_xy[b][0] - end)))
            turn = bool(graph.from_node[b] == graph.to_node[a] and graph.to_node[b] == graph.from_node[a])
            rows.append((a, b, gap + float(graph.shape_length_m[b]) + (u_turn_penalty_m if turn else 0.0), turn))
    rows.sort()
    source = np.array([r[0] for r in rows], dtype=np.int64)
    indptr = np.searchsorted(source, np.arange(n + 1)).astype(np.int64)
    h = hashlib.sha256(f"{graph.digest}|{u_turn_penalty_m:.3f}".encode())
    return ConnectionGraph(indptr=indptr, target=np.array([r[1] for r in rows], dtype=np.int64),
                           weight_m=np.array([r[2] for r in rows]), u_turn=np.array([r[3] for r in rows]),
                           length_m=np.asarray(graph.shape_length_m, dtype=float), digest=h.hexdigest())


def _search(cg: ConnectionGraph, source: int, bound_m: float) -> tuple[dict[int, float], dict[int, int]]:
    """Return road cost from the end of ``source`` to the start of each edge within ``bound_m``, and predecessors.

    Dijkstra over the connection graph; ``source`` itself is not a target (a loop back
    onto it is not searched).
    """
    arcs, length = cg.arcs, cg.length_list
    reached: dict[int, float] = {}  # cost to the END of an edge
    pred: dict[int, int] = {}
    heap = [(0.0, source)]
    done = set()
    while heap:
        d, e = heapq.heappop(heap)
        if e in done:
            continue
        done.add(e)
        for f, w in arcs[e]:
            nd = d + w
            if f == source or nd - length[f] > bound_m or nd >= reached.get(f, np.inf):
                continue
            reached[f] = nd
            pred[f] = e
            heapq.heappush(heap, (nd, f))
    return {f: d - length[f] for f, d in reached.items()}, pred


@dataclass
class RoadTable:
    """Road costs between edges up to a bound: end of ``src`` to start of ``dst`` (m, U-turn penalties in).

    Entries sorted by ``key = src * n_edges + dst``; ``pred`` is the edge before ``dst`` on
    the path (``src`` when ``dst`` follows it directly), so a path is read back from the table.
    """

    key: np.ndarray
    cost_m: np.ndarray
    pred: np.ndarray
    n_edges: int
    bound_m: float
    _pred: dict[int, int] | None = field(default=None, repr=False, compare=False)

    def lookup(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """Return the road cost of each pair (inf where beyond the bound or not drivable)."""
        k = np.asarray(src, dtype=np.int64) * self.n_edges + np.asarray(dst, dtype=np.int64)
        at = np.minimum(np.searchsorted(self.key, k), len(self.key) - 1)
        found = self.key[at] == k
        return np.where(found, self.cost_m[at], np.inf)

    def path(self, src: int, dst: int) -> list[int] | None:
        """Return the edges after ``src`` up to and including ``dst``, or None if not in the table."""
        if self._pred is None:  # a dict reads one entry many times faster than a searchsorted call
            self._pred = dict(zip(self.key.tolist(), self.pred.tolist(), strict=True))
        pred, n = self._pred, self.n_edges
        out = [dst]
        e = dst
        for _ in range(10_000):
            p = pred.get(src * n + e)
            if p is None:
                return None
            if p == src:
                return out[::-1]
            out.append(p)
            e = p
        return None


def build_road_table(cg: ConnectionGraph, bound_m: float, cache_dir: Path | None = None) -> RoadTable:
    """Return the road table of ``cg`` up to ``bound_m``, kept in ``cache_dir`` by the graph's content."""
    from calibration.io import atomic_path

    file = None
    if cache_dir is not None:
        file = Path(cache_dir) / f"roads-{cg.digest[:16]}-{bound_m:.0f}m.npz"
        if file.exists():
            with np.load(file) as z:
                return RoadTable(z["key"], z["cost_m"], z["pred"], cg.n_edges, bound_m)
    keys, costs, preds = [], [], []
    for src in range(cg.n_edges):
        cost, pred = _search(cg, src, bound_m)
        for dst, c in cost.items():
            keys.append(src * cg.n_edges + dst)
            costs.append(c)
            preds.append(pred[dst])
    key = np.array(keys, dtype=np.int64)
    order = np.argsort(key)
    table = RoadTable(key[order], np.array(costs)[order], np.array(preds, dtype=np.int64)[order],
                      cg.n_edges, bound_m)
    if file is not None:
        with atomic_path(file) as tmp, open(tmp, "wb") as handle:
            np.savez(handle, key=table.key, cost_m=table.cost_m, pred=table.pred)
    return table


# --- candidates ------------------------------------------------------------------------------------

@dataclass
class SegmentIndex:
    """The edge shapes cut into short segments, with a KD-tree over their midpoints."""

    a: np.ndarray
    b: np.ndarray
    edge: np.ndarray
    offset0_m: np.ndarray
    tree: Any  # scipy.spatial.cKDTree (scipy has no type information here)


def segment_index(graph: MatchGraph) -> SegmentIndex:
    """Return the segments of every edge shape, none longer than 20 m."""
    from scipy.spatial import cKDTree

    a, b, edge, offset0 = [], [], [], []
    for i, shape in enumerate(graph.shapes_xy):
        seg = np.hypot(*np.diff(shape, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        at = np.unique(np.concatenate([cum, np.arange(0.0, cum[-1], _SEGMENT_M)]))
        if len(at) < 2:
            at = np.array([0.0, max(cum[-1], 1e-3)])
        pts = np.column_stack([np.interp(at, cum, shape[:, 0]), np.interp(at, cum, shape[:, 1])])
        a.append(pts[:-1])
        b.append(pts[1:])
        edge.append(np.full(len(at) - 1, i))
        offset0.append(at[:-1])
    a_, b_ = np.concatenate(a), np.concatenate(b)
    return SegmentIndex(a_, b_, np.concatenate(edge), np.concatenate(offset0), cKDTree((a_ + b_) / 2.0))


def candidates(index: SegmentIndex, x: np.ndarray, y: np.ndarray, radius_m: float,
               max_candidates: int, block: int = 32_768) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return per candidate: fix index, edge, offset along the edge (m), distance (m); by fix, nearest first.

    Fixes are searched ``block`` at a time: the search holds a few arrays of 24 segments per
    fix, about 30 MB per 10,000 fixes, so a chunk of a week's fixes stays small in memory.
    """
    starts = range(0, len(x), block)
    parts = [_block_candidates(index, x[a:a + block], y[a:a + block], radius_m, max_candidates) for a in starts]
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0), np.zeros(0)
    fix = np.concatenate([part[0] + a for part, a in zip(parts, starts, strict=True)])
    edge, offset, dist = (np.concatenate([part[k] for part in parts]) for k in (1, 2, 3))
    return fix, edge, offset, dist


def _block_candidates(index: SegmentIndex, x: np.ndarray, y: np.ndarray, radius_m: float,
                      max_candidates: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # the nearest segments by midpoint (enough to hold the nearest edges in a dense junction)
    dist_mid, seg = index.tree.query(np.column_stack([x, y]), k=_NEAREST_SEGMENTS,
                                     distance_upper_bound=radius_m + _SEGMENT_M / 2.0)
    # One row per fix, one column per segment found: each row sorted on its own (rows of
    # 24 sort far faster than one flat sort of every fix's segments).
    found = np.isfinite(dist_mid)
    seg = np.where(found, seg, 0)
    a, b = index.a[seg], index.b[seg]
    p = np.stack([np.broadcast_to(x[:, None], seg.shape), np.broadcast_to(y[:, None], seg.shape)], axis=-1)
    ab = b - a
    ab2 = np.maximum((ab * ab).sum(axis=-1), 1e-12)
    u = np.clip(((p - a) * ab).sum(axis=-1) / ab2, 0.0, 1.0)
    foot = a + u[..., None] * ab
    dist = np.hypot(p[..., 0] - foot[..., 0], p[..., 1] - foot[..., 1])
    offset = index.offset0_m[seg] + u * np.sqrt(ab2)
    edge = index.edge[seg]
    dist = np.where(found & (dist <= radius_m), dist, np.inf)
    # the nearest point of each edge per fix (ties: the segment found first) ...
    order = np.lexsort((dist, edge), axis=-1)
    edge, dist, offset = (np.take_along_axis(v, order, axis=-1) for v in (edge, dist, offset))
    repeat = np.zeros(edge.shape, dtype=bool)
    repeat[:, 1:] = edge[:, 1:] == edge[:, :-1]
    dist = np.where(repeat, np.inf, dist)
    # ... then the nearest edges per fix (ties: the lower edge index first)
    order = np.lexsort((edge, dist), axis=-1)
    edge, dist, offset = (np.take_along_axis(v, order, axis=-1) for v in (edge, dist, offset))
    keep = np.isfinite(dist)
    keep &= np.cumsum(keep, axis=-1) <= max_candidates
    fix = np.broadcast_to(np.arange(len(x))[:, None], keep.shape)[keep]
    return fix, edge[keep], offset[keep], dist[keep]


# --- one trace -------------------------------------------------------------------------------------

@dataclass
class HmmMatcher:
    """What matching needs once per network: the graph, its segments, connections and road table."""

    graph: MatchGraph
    index: SegmentIndex
    connections: ConnectionGraph
    table: RoadTable
    settings: HmmSettings
    max_gap_m: float = 5000.0


def build_hmm_matcher(graph: MatchGraph, settings: HmmSettings, table_bound_m: float,
                      cache_dir: Path | None = None, *, max_gap_m: float = 5000.0) -> HmmMatcher:
    """Return the matcher of ``graph``; its road table is kept in ``cache_dir`` by the graph's content."""
    cg = connection_graph(graph, settings.u_turn_penalty_m)
    return HmmMatcher(graph, segment_index(graph), cg, build_road_table(cg, table_bound_m, cache_dir), settings,
                      max_gap_m)


@dataclass
class HmmPath:
    """The most likely route of one trace, and where each fix sits on it.

    ``pieces`` are the connected stretches of route (edge indices, in order); per fix,
    ``fix_piece``, ``fix_edge`` (position in its piece), ``fix_offset_m`` (along the edge) and
    ``fix_distance_m`` (fix to road) are -1 / NaN for a fix left out (no road near, or an outlier).
    """

    pieces: list[list[int]]
    fix_piece: np.ndarray
    fix_edge: np.ndarray
    fix_offset_m: np.ndarray
    fix_distance_m: np.ndarray


@dataclass
class Layers:
    """The HMM's layers of one or many traces: per fix with candidates, its states and their scores.

    ``fixes`` are the fixes that have candidates (indices into the traces' points), ``start``
    and ``count`` where their candidates sit in the candidate arrays; ``emission`` per
    candidate; ``log_t``/``log_t2`` the log transitions of every candidate pair of layers one
    and two apart (the way round an outlier), laid out per layer from ``pair_start``/``pair_start2``.
    Layers of different traces are not joined: their pairs are empty.
    """

    fixes: np.ndarray
    start: np.ndarray
    count: np.ndarray
    emission: np.ndarray
    log_t: np.ndarray
    pair_start: np.ndarray
    log_t2: np.ndarray
    pair_start2: np.ndarray


def layers(matcher: HmmMatcher, x: np.ndarray, y: np.ndarray,
           found: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], trace_of: np.ndarray) -> Layers:
    """Return the layers of the traces whose fixes are ``x``, ``y``; ``trace_of`` each fix's trace (sorted).

    Every trace at once: the transitions are a few numpy calls for a whole chunk of traces
    instead of a few per trace.
    """
    s = matcher.settings
    c_fix, c_edge, c_off, c_dist = found
    fixes = np.unique(c_fix)  # fixes with candidates, in time order
    start = np.searchsorted(c_fix, fixes, side="left")
    count = np.searchsorted(c_fix, fixes, side="right") - start
    emission = -0.5 * (c_dist / s.gps_error_m) ** 2
    length = matcher.connections.length_m
    # A trip starts at the start of its first edge and ends at the end of its last.
    layer_trace = trace_of[fixes]
    first_layer = np.concatenate([[True], layer_trace[1:] != layer_trace[:-1]]) if len(fixes) else np.zeros(0, bool)
    last_layer = np.concatenate([layer_trace[1:] != layer_trace[:-1], [True]]) if len(fixes) else np.zeros(0, bool)
    first, last = np.repeat(first_layer, count), np.repeat(last_layer, count)
    emission[first] -= c_off[first] / s.end_scale_m
    emission[last] -= np.maximum(length[c_edge[last]] - c_off[last], 0.0) / s.end_scale_m
    ends = first | last
    emission[ends] -= np.where(length[c_edge[ends]] < s.min_end_edge_m, s.short_end_cost, 0.0)
    log_t, pair_start = _layer_transitions(matcher, x, y, fixes, start, count, c_edge, c_off, layer_trace, 1)
    log_t2, pair_start2 = _layer_transitions(matcher, x, y, fixes, start, count, c_edge, c_off, layer_trace, 2)
    return Layers(fixes, start, count, emission, log_t, pair_start, log_t2, pair_start2)


def trace_layers(all_layers: Layers, lo: int, hi: int, first_fix: int) -> Layers:
    """Return layers ``lo:hi`` of ``all_layers`` (one trace's) as a trace of their own, fixes from ``first_fix``."""
    m = hi - lo
    if m == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Layers(empty, empty, empty, np.zeros(0), np.zeros(0), np.zeros(1, dtype=np.int64), np.zeros(0),
                      np.zeros(1, dtype=np.int64))
    c0 = int(all_layers.start[lo])
    start = all_layers.start[lo:hi] - c0
    count = all_layers.count[lo:hi]
    pair_start = all_layers.pair_start[lo:hi] - all_layers.pair_start[lo]  # m entries: layers lo..hi-2, and the end
    p0 = int(all_layers.pair_start[lo])
    if m > 2:
        pair_start2 = all_layers.pair_start2[lo:hi - 1] - all_layers.pair_start2[lo]
        p2 = int(all_layers.pair_start2[lo])
    else:
        pair_start2, p2 = np.zeros(1, dtype=np.int64), 0
    n_cand = int(start[-1] + count[-1])
    return Layers(all_layers.fixes[lo:hi] - first_fix, start, count, all_layers.emission[c0:c0 + n_cand],
                  all_layers.log_t[p0:p0 + int(pair_start[-1])], pair_start,
                  all_layers.log_t2[p2:p2 + int(pair_start2[-1])], pair_start2)


def match_trace(matcher: HmmMatcher, x: np.ndarray, y: np.ndarray,
                found: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                trace: Layers | None = None) -> HmmPath:
    """Return the Viterbi path of one trace (network x/y, m) on the connection graph.

    ``found`` are the trace's `candidates` and ``trace`` its `layers` if already computed
    (for many traces at once, `trace_layers` cuts one trace's out).
    """
    s = matcher.settings
    n = len(x)
    out = HmmPath([], np.full(n, -1), np.full(n, -1), np.full(n, np.nan), np.full(n, np.nan))
    if found is None:
        found = candidates(matcher.index, x, y, s.radius_m, s.max_candidates)
    c_fix, c_edge, c_off, c_dist = found
    if len(c_fix) == 0:
        return out
    if trace is None:
        trace = layers(matcher, x, y, found, np.zeros(n, dtype=np.int64))
    fixes, start, count, emission = trace.fixes, trace.start, trace.count, trace.emission
    log_t, pair_start, log_t2, pair_start2 = trace.log_t, trace.pair_start, trace.log_t2, trace.pair_start2
    m = len(fixes)
    # Viterbi, one layer at a time; a layer no finite transition reaches starts a new piece.
    # The way round a fix (an outlier) is tried only where that fix looks like one: far from
    # every road, or badly joined to the fix before or after it.
    best_t = _layer_max(log_t, pair_start)
    best_e = _layer_max(emission, np.concatenate([start, [len(emission)]]))
    suspect = best_e < -0.5 * s.outlier_cost
    suspect[1:] |= best_t < -0.5 * s.outlier_cost
    suspect[:-1] |= best_t < -0.5 * s.outlier_cost
    scores = [emission[start[0]:start[0] + count[0]]]
    back: list[np.ndarray | None] = [None]
    via: list[np.ndarray | None] = [None]  # True where the best way came from two layers back
    fallback: dict[int, dict[int, dict[int, int]]] = {}
    for j in range(m - 1):
        na, nb = count[j], count[j + 1]
        if np.isfinite(best_t[j]):
            t = log_t[pair_start[j]:pair_start[j + 1]].reshape(na, nb)
        else:
            t, preds = _searched_transition(matcher, c_edge, c_off, start, count, j, scores[j], straight_j=float(
                np.hypot(x[fixes[j + 1]] - x[fixes[j]], y[fixes[j + 1]] - y[fixes[j]])))
            fallback[j + 1] = preds
        total = scores[j][:, None] + t
        best = np.argmax(total, axis=0)
        new = total[best, np.arange(nb)]
        skip = None
        if j >= 1 and suspect[j] and back[j] is not None:
            total2 = scores[j - 1][:, None] + log_t2[pair_start2[j - 1]:pair_start2[j]].reshape(count[j - 1], nb)
            best2 = np.argmax(total2, axis=0)
            new2 = total2[best2, np.arange(nb)] - s.outlier_cost
            skip = new2 > new
            best, new = np.where(skip, best2, best), np.where(skip, new2, new)
        eb = emission[start[j + 1]:start[j + 1] + nb]
        if not np.isfinite(new).any():
            back.append(None)  # a new piece
            via.append(None)
            scores.append(eb)
        else:
            back.append(best)
            via.append(skip)
            scores.append(new + eb)
    # Back-track: the state of each fix on the path; a fix skipped as an outlier has none.
    chosen: list[tuple[int, int]] = []
    j, state = m - 1, int(np.argmax(scores[-1]))
    while True:
        chosen.append((j, state))
        if j == 0:
            break
        b, v = back[j], via[j]
        if b is None:
            j, state = j - 1, int(np.argmax(scores[j - 1]))
        else:
            j, state = (j - 2 if v is not None and v[state] else j - 1), int(b[state])
    chosen.reverse()
    on_path = np.array([c[0] for c in chosen])
    cand = start[on_path] + np.array([c[1] for c in chosen])
    breaks = [back[j] is None for j in on_path]
    _assemble(matcher, out, fixes[on_path], c_edge[cand], c_off[cand], c_dist[cand], breaks,
              [fallback.get(int(j)) for j in on_path])
    return out


def _layer_max(values: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Return the largest of ``values`` between each pair of consecutive ``bounds`` (-inf where empty)."""
    out = np.full(len(bounds) - 1, -np.inf)
    nonempty = bounds[1:] > bounds[:-1]
    if values.size:
        out[nonempty] = np.maximum.reduceat(values, bounds[:-1][nonempty])
    return out


def _layer_transitions(matcher: HmmMatcher, x: np.ndarray, y: np.ndarray, fixes: np.ndarray, start: np.ndarray,
                       count: np.ndarray, c_edge: np.ndarray, c_off: np.ndarray, layer_trace: np.ndarray, step: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Return the log transition of each candidate pair of layers ``step`` apart in one trace, and where each starts."""
    m = len(fixes)
    if m <= step:
        return np.zeros(0), np.zeros(1, dtype=np.int64)
    na, nb = count[:-step], count[step:]
    pairs = na * nb * (layer_trace[:-step] == layer_trace[step:])
    block = np.repeat(np.arange(m - step), pairs)
    k = np.arange(int(pairs.sum())) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    ia = start[block] + k // nb[block]
    ib = start[block + step] + k % nb[block]
    straight = np.hypot(x[fixes[step:]] - x[fixes[:-step]], y[fixes[step:]] - y[fixes[:-step]])[block]
    log_t = _transition(matcher, c_edge[ia], c_off[ia], c_edge[ib], c_off[ib], straight, matcher.connections.length_m)
    return log_t, np.concatenate([[0], np.cumsum(pairs)])


def _transition(matcher: HmmMatcher, ea: np.ndarray, oa: np.ndarray, eb: np.ndarray, ob: np.ndarray,
                straight: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Return the log transition probability of each candidate pair (-inf: no drivable way)."""
    s = matcher.settings
    same = ea == eb
    forward = ob - oa
    road = np.where(same, np.abs(forward), (length[ea] - oa) + matcher.table.lookup(ea, eb) + ob)
    # on the same edge: forward as far as it goes; back a little (a drifting fix), at twice the cost
    cost = np.abs(road - straight) + np.where(same & (forward < 0), -forward, 0.0)
    cost = np.where(same & (forward < -s.reverse_m), np.inf, cost)
    return -cost / s.beta_m


def _searched_transition(matcher: HmmMatcher, c_edge: np.ndarray, c_off: np.ndarray, start: np.ndarray,
                         count: np.ndarray, j: int, score: np.ndarray, *, straight_j: float
                         ) -> tuple[np.ndarray, dict]:
    """Return the transitions of layer ``j`` found by searching the road anew (fixes beyond the table's bound).

    Searched from the three likeliest candidates only: a search is the price of a dropout.
    """
    ea = c_edge[start[j]:start[j] + count[j]]
    oa = c_off[start[j]:start[j] + count[j]]
    eb = c_edge[start[j + 1]:start[j + 1] + count[j + 1]]
    ob = c_off[start[j + 1]:start[j + 1] + count[j + 1]]
    bound = min(matcher.max_gap_m, 2.0 * straight_j + 500.0)
    length = matcher.connections.length_m
    t = np.full((len(ea), len(eb)), -np.inf)
    preds: dict[int, dict[int, int]] = {}
    costs: dict[int, dict[int, float]] = {}
    for a_i in np.argsort(-score)[:3]:
        e = int(ea[a_i])
        if e not in costs:
            costs[e], preds[e] = _search(matcher.connections, e, bound)
        cost = costs[e]
        road = np.array([cost.get(int(f), np.inf) for f in eb]) + (length[e] - oa[a_i]) + ob
        road = np.where(eb == e, np.where(ob >= oa[a_i] - matcher.settings.reverse_m, np.abs(ob - oa[a_i]), np.inf),
                        road)
        t[a_i] = -np.abs(road - straight_j) / matcher.settings.beta_m
    return t, preds


def _assemble(matcher: HmmMatcher, out: HmmPath, fixes: np.ndarray, edge: np.ndarray, offset: np.ndarray,
              dist: np.ndarray, breaks: list[bool], fallback: list) -> None:
    """Fill ``out`` with the route through the chosen states: the road between consecutive ones."""
    piece: list[int] = []
    for j, fix in enumerate(fixes):
        e = int(edge[j])
        if j == 0 or breaks[j]:
            if piece:
                out.pieces.append(piece)
            piece = [e]
        elif e != piece[-1]:
            between = matcher.table.path(piece[-1], e)
            if between is None:
                between = _path_from((fallback[j] or {}).get(piece[-1]), piece[-1], e)
            if between is None:  # the search bound of the fallback can differ; search once more
                _, pred = _search(matcher.connections, piece[-1], matcher.max_gap_m)
                between = _path_from(pred, piece[-1], e)
            if between is None:
                out.pieces.append(piece)
                piece = [e]
            else:
                piece.extend(between)
        out.fix_piece[fix] = len(out.pieces)
        out.fix_edge[fix] = len(piece) - 1
        out.fix_offset_m[fix] = float(offset[j])
        out.fix_distance_m[fix] = float(dist[j])
    if piece:
        out.pieces.append(piece)


def _path_from(pred: dict[int, int] | None, src: int, dst: int) -> list[int] | None:
    if pred is None or dst not in pred:
        return None
    out = [dst]
    e = dst
    while pred[e] != src:
        e = pred[e]
        out.append(e)
    return out[::-1]
