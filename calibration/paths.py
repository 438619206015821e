"""Path sets from realised routes: length-weighted Jaccard similarity and clustering per OD pair.

Stage 4 of the method. The distinct routes the probes drove between two zones are the
candidate paths; near-identical ones are noise around one choice (a detour of a block,
a different slip road), so hierarchical clustering on ``1 - J`` groups them and each
cluster keeps one representative path. The flow estimation works on these paths.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.cluster import hierarchy
from scipy.spatial.distance import squareform

from calibration._arrays import route_codes
from calibration._errors import InputError
from calibration._validate import reject_trips, require_columns

LINKAGES = ("average", "complete", "single", "weighted")
"""Linkage methods that are sound for a non-Euclidean distance such as ``1 - J``."""


@dataclass(frozen=True)
class PathSet:
    """Representative paths per OD pair and which one each observed trip stands for.

    Attributes
    ----------
    paths : one row per representative path, ordered by OD pair and then by trips
        (most first): ``path_id`` (0 .. M-1), ``od_id``, ``origin_zone``,
        ``destination_zone``, ``edges`` (list of edge ids), ``length_m`` (sum of the
        lengths of its edges in driving order), ``n_trips`` (observed trips in its
        cluster) and ``n_variants`` (distinct edge sequences in its cluster).
    trip_path : trip_id → path_id of the representative of the trip's cluster.
    od_pairs : one row per OD pair, sorted by origin then destination zone:
        ``od_id`` (0 .. N-1), ``origin_zone``, ``destination_zone``, ``n_trips`` and
        ``n_paths``.
    """

    paths: pd.DataFrame
    trip_path: pd.Series
    od_pairs: pd.DataFrame


def path_similarity(
    edges_a: Iterable[str], edges_b: Iterable[str], edge_length_m: Mapping[str, float] | pd.Series,
) -> float:
    """Return the length-weighted Jaccard index of the edge sets of two paths.

    ``J = l(A ∩ B) / l(A ∪ B)`` where ``l`` sums edge lengths; an edge driven twice
    counts once. 1 for the same set of edges, 0 for paths without a common edge.

    Raises
    ------
    InputError
        If a path is empty or uses an edge with no positive length in ``edge_length_m``.
    """
    lengths = _length_lookup(edge_length_m)
    routes = pd.Series([list(edges_a), list(edges_b)], dtype=object)
    codes, offsets = route_codes(routes, lengths.index)
    _check_routes(codes, offsets, routes, lengths, label=("edges_a", "edges_b").__getitem__)
    a, b = set(codes[:offsets[1]].tolist()), set(codes[offsets[1]:].tolist())
    length_m = lengths.to_numpy()
    return float(length_m[list(a & b)].sum() / length_m[list(a | b)].sum())


def similarity_matrix(
    paths: Sequence[Sequence[str]], edge_length_m: Mapping[str, float] | pd.Series,
) -> np.ndarray:
    """Return the (M, M) matrix of length-weighted Jaccard indices between paths.

    Computed at once from the path-edge incidence ``B`` and ``W = B diag(l)``: the
    shared length is ``W Bᵀ`` and the union ``l_i + l_j - shared``. Memory grows with
    M², so cluster per OD pair rather than over all paths at once.
    """
    routes = pd.Series(list(paths), dtype=object)
    lengths = _length_lookup(edge_length_m)
    codes, offsets = route_codes(routes, lengths.index)
    _check_routes(codes, offsets, routes, lengths, label=lambda row: f"path {row}")
    shared, total = _shared_length(codes, offsets, lengths.to_numpy())
    return _similarity(shared.toarray(), total)


def build_path_set(
    trips: pd.DataFrame,
    edge_length_m: Mapping[str, float] | pd.Series,
    *,
    linkage: str = "average",
    distance_threshold: float = 0.1,
    max_paths_per_od: int | None = None,
    keep_first_edge: bool = True,
) -> PathSet:
    """Return the representative paths of every OD pair and the path of every trip.

    For each OD pair (``origin_zone``, ``destination_zone``) the distinct edge sequences
    its trips drove are clustered hierarchically on the distance ``1 - J`` (see
    :func:`path_similarity`) and the tree is cut at ``distance_threshold``. With
    ``"complete"`` linkage no two paths of a cluster are farther apart than that; with
    the default ``"average"``, no merge joins groups whose mean distance exceeds it. If
    ``max_paths_per_od`` is given and the cut leaves more clusters, the same tree is cut
    higher so that at most that many remain.

    The representative of a cluster is its trip-weighted medoid: the member sequence
    ``i`` that minimises ``Σ_j n_j (1 - J_ij)`` over the members ``j``, with ``n_j`` the
    trips that drove ``j``. It is the path the cluster's trips are closest to on
    average, and since a sequence is at distance 0 from itself, a heavily used one wins.
    Ties go to the sequence with more trips, then to the one seen first.

    With ``keep_first_edge`` two sequences that start on different edges never share a
    cluster: a vehicle enters the network on its path's first edge, and a queue to get on
    forms there. Merged onto a representative that starts elsewhere, the demo twin's
    trips moved 23 % more AM flow onto one access edge and 9 % less onto the one where
    the truth's insertion queues were (up to half an hour), which then hardly queued.

    Identical sequences are merged before clustering, so the cost follows the distinct
    sequences per OD pair, not the trips. An OD pair with a single trip keeps that trip's
    route as its one path; intra-zonal trips (origin zone equal to destination zone) are
    an OD pair like any other.

    Parameters
    ----------
    trips : cleaned trips with ``trip_id``, ``edges``, ``origin_zone`` and
        ``destination_zone`` (e.g. from :func:`calibration.zoning.trip_zones`).
    edge_length_m : edge id → length in metres (``edges["length_m"]``).
    linkage : ``scipy.cluster.hierarchy.linkage`` method, one of :data:`LINKAGES`.
    distance_threshold : cut height on ``1 - J``, in [0, 1].
    max_paths_per_od : most representative paths per OD pair, or None for no limit.
    keep_first_edge : never cluster sequences that start on different edges.

    Returns
    -------
    PathSet
        The paths, the trip → path mapping and the OD pairs.

    Raises
    ------
    InputError
        If a column is missing or has missing zones, a trip has no edges or uses an
        edge without a positive length, or an option is out of range.
    """
    require_columns(trips, ("trip_id", "edges", "origin_zone", "destination_zone"), "trips")
    if linkage not in LINKAGES:
        msg = f"linkage must be one of {LINKAGES} (a non-Euclidean distance), got {linkage!r}."
        raise InputError(msg)
    if not 0 <= distance_threshold <= 1:
        msg = f"distance_threshold is a cut on 1 - Jaccard and must lie in [0, 1], got {distance_threshold}."
        raise InputError(msg)
    if max_paths_per_od is not None and max_paths_per_od < 1:
        msg = f"max_paths_per_od must be at least 1 or None, got {max_paths_per_od}."
        raise InputError(msg)
    if trips.empty:
        msg = "trips is empty; a path set needs at least one trip."
        raise InputError(msg)
    zones = trips[["origin_zone", "destination_zone"]]
    reject_trips(trips, zones.isna().any(axis=1).to_numpy(), "have no origin or destination zone",
                 "assign zones to every trip")
    lengths = _length_lookup(edge_length_m)
    codes, offsets = route_codes(trips["edges"], lengths.index)
    _check_routes(codes, offsets, trips["edges"], lengths,
                  label=lambda row: f"trip_id {trips['trip_id'].iloc[row]!r}")
    length_m = lengths.to_numpy()

    # Merge identical sequences within an OD pair: a variant is (od, sequence).
    od_of_trip = zones.groupby(list(zones.columns), sort=True).ngroup().to_numpy()
    as_bytes = codes.tobytes()
    width = codes.itemsize
    sequence = [as_bytes[s * width:e * width] for s, e in zip(offsets[:-1], offsets[1:], strict=True)]
    variant_of_trip = (pd.DataFrame({"od": od_of_trip, "sequence": sequence})
                       .groupby(["od", "sequence"], sort=False).ngroup().to_numpy())
    n_variants = int(variant_of_trip.max()) + 1
    _, first_trip = np.unique(variant_of_trip, return_index=True)
    variant_trips = np.bincount(variant_of_trip, minlength=n_variants)
    variant_od = od_of_trip[first_trip]
    # Within an OD pair, variants run from most driven to least, then by first sighting.
    order = np.lexsort((first_trip, -variant_trips, variant_od))
    od_start = np.searchsorted(variant_od[order], np.arange(variant_od.max() + 2))

    # One block-diagonal product gives the shared lengths within every OD pair at once.
    variant_codes, variant_offsets = _gather(codes, offsets, first_trip[order])
    shared, total = _shared_length(variant_codes, variant_offsets, length_m, group=variant_od[order])
    cluster_of_variant = np.empty(n_variants, dtype=np.int64)
    representative: list[int] = []
    for od in range(len(od_start) - 1):
        start, stop = od_start[od], od_start[od + 1]
        members = order[start:stop]
        if len(members) == 1:
            labels, medoids = np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
        else:
            distance = 1.0 - _similarity(_dense_block(shared, start, stop), total[start:stop])
            if keep_first_edge:
                first = codes[offsets[first_trip[members]]]
                distance = np.where(first[:, None] == first[None, :], distance, 1.0)
            labels, medoids = _cluster(
                distance, variant_trips[members], linkage=linkage,
                distance_threshold=distance_threshold, max_clusters=max_paths_per_od)
        cluster_of_variant[members] = len(representative) + labels
        representative.extend(members[medoids].tolist())

    # Number the paths by OD pair, then by trips (most first).
    n_paths = len(representative)
    path_of_trip = cluster_of_variant[variant_of_trip]
    path_trips = np.bincount(path_of_trip, minlength=n_paths)
    path_variants = np.bincount(cluster_of_variant, minlength=n_paths)
    path_od = variant_od[representative]
    perm = np.lexsort((np.arange(n_paths), -path_trips, path_od))
    path_id = np.empty(n_paths, dtype=np.int64)
    path_id[perm] = np.arange(n_paths)
    rep_trip = first_trip[np.asarray(representative, dtype=np.int64)[perm]]
    rep_codes = [codes[offsets[t]:offsets[t + 1]] for t in rep_trip]
    edge_names = np.asarray(lengths.index, dtype=object)
    paths = pd.DataFrame({
        "path_id": np.arange(n_paths, dtype=np.int64),
        "od_id": path_od[perm].astype(np.int64),
        "origin_zone": zones["origin_zone"].to_numpy()[rep_trip],
        "destination_zone": zones["destination_zone"].to_numpy()[rep_trip],
        "edges": [edge_names[c].tolist() for c in rep_codes],
        "length_m": [float(length_m[c].sum()) for c in rep_codes],
        "n_trips": path_trips[perm].astype(np.int64),
        "n_variants": path_variants[perm].astype(np.int64),
    })
    trip_path = pd.Series(path_id[path_of_trip], index=pd.Index(trips["trip_id"].to_numpy(), name="trip_id"),
                          name="path_id")
    od_pairs = (paths.groupby("od_id", sort=True)
                .agg(origin_zone=("origin_zone", "first"), destination_zone=("destination_zone", "first"),
                     n_trips=("n_trips", "sum"), n_paths=("path_id", "size"))
                .reset_index())
    return PathSet(paths=paths, trip_path=trip_path, od_pairs=od_pairs)


def _cluster(
    distance: np.ndarray,
    n_trips: np.ndarray,
    *,
    linkage: str,
    distance_threshold: float,
    max_clusters: int | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Return the cluster (0 .. k-1) of each path and the position of each cluster's medoid.

    Paths come most driven first, so a tie in cost goes to the more driven path.
    """
    tree = hierarchy.linkage(squareform(distance, checks=False), method=linkage)
    labels = hierarchy.fcluster(tree, distance_threshold, criterion="distance")
    if max_clusters is not None and labels.max() > max_clusters:
        labels = hierarchy.fcluster(tree, max_clusters, criterion="maxclust")
    _, labels = np.unique(labels, return_inverse=True)
    cost = (distance * (labels[:, None] == labels[None, :])) @ n_trips
    ranked = np.lexsort((np.arange(len(labels)), cost, labels))
    _, first_of_cluster = np.unique(labels[ranked], return_index=True)
    return labels.astype(np.int64), ranked[first_of_cluster]


def _shared_length(
    codes: np.ndarray, offsets: np.ndarray, length_m: np.ndarray, *, group: np.ndarray | None = None,
) -> tuple[sparse.csr_matrix, np.ndarray]:
    """Return the length two routes share (sparse, routes x routes) and each route's length.

    Route ``i`` is ``codes[offsets[i]:offsets[i + 1]]``; an edge it drives twice counts
    once. Routes of different ``group`` share nothing, so routes sorted by group give a
    block-diagonal matrix with one block per group.
    """
    n_routes = len(offsets) - 1
    rows = np.repeat(np.arange(n_routes), np.diff(offsets))
    key = codes if group is None else group[rows].astype(np.int64) * len(length_m) + codes
    used, cols = np.unique(key, return_inverse=True)
    incidence = sparse.csr_matrix((np.ones(len(codes)), (rows, cols)), shape=(n_routes, len(used)))
    incidence.data[:] = 1.0  # duplicates were summed
    weighted = incidence @ sparse.diags(length_m[used % len(length_m)])
    shared = (weighted @ incidence.T).tocsr()
    shared.sort_indices()
    return shared, np.asarray(weighted.sum(axis=1)).ravel()


def _similarity(shared: np.ndarray, total: np.ndarray) -> np.ndarray:
    """Return the Jaccard matrix from shared lengths and route lengths: shared / union."""
    similarity = shared / (total[:, None] + total[None, :] - shared)
    np.fill_diagonal(similarity, 1.0)
    return np.clip(similarity, 0.0, 1.0)


def _dense_block(matrix: sparse.csr_matrix, start: int, stop: int) -> np.ndarray:
    """Return ``matrix[start:stop, start:stop]`` dense, for a block-diagonal CSR ``matrix``."""
    lo, hi = matrix.indptr[start], matrix.indptr[stop]
    block = np.zeros((stop - start, stop - start))
    rows = np.repeat(np.arange(stop - start), np.diff(matrix.indptr[start:stop + 1]))
    block[rows, matrix.indices[lo:hi] - start] = matrix.data[lo:hi]
    return block


def _gather(codes: np.ndarray, offsets: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the routes of ``rows``, in that order, as codes and offsets of their own."""
    n_edges = offsets[rows + 1] - offsets[rows]
    new_offsets = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(n_edges, out=new_offsets[1:])
    at = np.repeat(offsets[rows] - new_offsets[:-1], n_edges) + np.arange(new_offsets[-1])
    return codes[at], new_offsets


def _length_lookup(edge_length_m: Mapping[str, float] | pd.Series) -> pd.Series:
    lengths = edge_length_m if isinstance(edge_length_m, pd.Series) else pd.Series(dict(edge_length_m))
    return lengths.astype(float).set_axis(lengths.index.astype(str))


def _check_routes(
    codes: np.ndarray, offsets: np.ndarray, routes: pd.Series, lengths: pd.Series, *,
    label: Callable[[int], str],
) -> None:
    """Raise on an empty route or an edge without a positive length; ``label(row)`` names the route."""
    empty = np.flatnonzero(np.diff(offsets) == 0)
    if len(empty):
        msg = f"{label(int(empty[0]))} has no edges ({len(empty)} empty route(s)); drop empty routes first."
        raise InputError(msg)
    positive = np.isfinite(lengths.to_numpy()) & (lengths.to_numpy() > 0)
    bad = (codes < 0) | ~positive[np.maximum(codes, 0)]
    if bad.any():
        at = int(np.flatnonzero(bad)[0])
        row = int(np.searchsorted(offsets, at, side="right") - 1)
        msg = (
            f"{label(row)} uses edge {routes.iloc[row][at - offsets[row]]!r}, which has no positive "
            f"length in edge_length_m; give the lengths of every edge in the network."
        )
        raise InputError(msg)
