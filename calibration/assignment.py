"""Assignment mapping G and the per-interval data of the flow program (stage 6).

For each time-of-day interval this module turns probe trips on representative
paths, link counts and the edge table into an :class:`IntervalSystem`: the index
sets, the incidence matrices Φ (OD-path) and Ω (link-path), the assignment
matrix G, the total trips x̃, the count prior z̃ with weights W, and the bounds
α, β, C of the paper's program 2. :mod:`calibration.flow_estimation` solves it.

No file I/O and no Prefect here: DataFrames in, frozen result objects out.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import scipy.sparse as sp

from calibration._arrays import interval_of
from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.units import HOUR_S, PAPER_INTERVALS_S

__all__ = [
    "DEFAULT_INTERVALS_S",
    "IntervalSystem",
    "build_interval_systems",
    "format_interval",
]

#: The paper's six time-of-day intervals, (begin_s, end_s) since midnight.
DEFAULT_INTERVALS_S: tuple[tuple[float, float], ...] = PAPER_INTERVALS_S

# A count window covering less than this share of an interval earns a note.
_FULL_COVERAGE = 1.0 - 1e-9


def format_interval(interval: int, begin_s: float, end_s: float) -> str:
    """Return a label such as ``"interval 2 (07:00-10:00)"`` for messages.

    ``interval`` is the 0-based index; the label counts from 1, as the paper
    numbers its intervals, and carries the clock times so it is unambiguous.
    """

    def hhmm(seconds: float) -> str:
        minutes = int(round(seconds / 60.0))
        return f"{minutes // 60:02d}:{minutes % 60:02d}"

    return f"interval {interval + 1} ({hhmm(begin_s)}-{hhmm(end_s)})"


@dataclass(frozen=True, eq=False)
class IntervalSystem:
    """The data of the flow program for one time-of-day interval.

    All flows are vehicles per interval on an average weekday at full scale.
    Arrays are aligned with ``od_ids`` (length N), ``path_ids`` (M) or
    ``edge_ids`` (E); each path belongs to exactly one OD pair.

    Attributes
    ----------
    interval : int
        Index of the interval in the list it was built from (0-based; messages
        and :attr:`label` count from 1, as the paper does).
    begin_s, end_s : float
        Interval bounds in seconds since midnight, ``[begin_s, end_s)``.
    od_ids : numpy.ndarray
        OD ids (``od_pairs.od_id``), the order of the rows of Φ.
    path_ids : numpy.ndarray
        Path ids (``paths.path_id``), the order of the columns of Φ and Ω.
    edge_ids : numpy.ndarray
        Edge ids of every link used by some path, the order of the rows of Ω.
    od_path_incidence : scipy.sparse.csr_matrix
        Φ, N×M, ``Φ[i, j] = 1`` if path j connects OD pair i.
    link_path_incidence : scipy.sparse.csr_matrix
        Ω, E×M, number of times path j traverses link e (1 for loop-free paths).
    assignment_matrix : scipy.sparse.csr_matrix
        G, M×N, share of OD pair i's trips on path j; each column sums to 1 and
        is supported on the OD pair's own paths.
    total_trips : float
        x̃, observed trips in the interval per observed day ÷ penetration rate.
    od_prior : numpy.ndarray
        Observed trips of each OD pair in the interval per day ÷ penetration
        rate (uniform up-sampling of the probes); sums to ``total_trips``.
        Not a term of the program: it starts the solver and is the paper's
        baseline demand.
    link_count : numpy.ndarray
        z̃, counted vehicles per link in the interval, 0 where not counted.
    link_weight : numpy.ndarray
        Diagonal of W, the confidence of each count; 0 where not counted.
    od_upper : numpy.ndarray
        α, upper bound of each OD flow (``inf`` allowed).
    path_upper : numpy.ndarray
        β, upper bound of each path flow (``inf`` allowed).
    link_capacity : numpy.ndarray
        C, vehicles a link can carry in the interval (``inf`` allowed).
    penetration_rate : float
        Share of all trips that the probes observe in this interval.
    n_days : int
        Number of observed days the probe trips were pooled over.
    notes : tuple of str
        What could not be used or was filled in, e.g. counts on links no path
        uses (they cannot be fit) or OD pairs whose shares fell back to all-day
        shares. Warnings for the user, not errors.
    """

    interval: int
    begin_s: float
    end_s: float
    od_ids: np.ndarray
    path_ids: np.ndarray
    edge_ids: np.ndarray
    od_path_incidence: sp.csr_matrix
    link_path_incidence: sp.csr_matrix
    assignment_matrix: sp.csr_matrix
    total_trips: float
    od_prior: np.ndarray
    link_count: np.ndarray
    link_weight: np.ndarray
    od_upper: np.ndarray
    path_upper: np.ndarray
    link_capacity: np.ndarray
    penetration_rate: float = 1.0
    n_days: int = 1
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n_od, n_paths, n_links = len(self.od_ids), len(self.path_ids), len(self.edge_ids)
        expected = {
            "od_path_incidence": (self.od_path_incidence.shape, (n_od, n_paths)),
            "link_path_incidence": (self.link_path_incidence.shape, (n_links, n_paths)),
            "assignment_matrix": (self.assignment_matrix.shape, (n_paths, n_od)),
            "od_prior": (np.shape(self.od_prior), (n_od,)),
            "link_count": (np.shape(self.link_count), (n_links,)),
            "link_weight": (np.shape(self.link_weight), (n_links,)),
            "od_upper": (np.shape(self.od_upper), (n_od,)),
            "path_upper": (np.shape(self.path_upper), (n_paths,)),
            "link_capacity": (np.shape(self.link_capacity), (n_links,)),
        }
        for name, (got, want) in expected.items():
            if tuple(got) != want:
                msg = (
                    f"{self.label}: `{name}` has shape {tuple(got)}, expected {want} "
                    f"for {n_od} OD pairs, {n_paths} paths and {n_links} links."
                )
                raise InputError(msg)
        per_path = np.asarray(self.od_path_incidence.sum(axis=0)).ravel()
        if n_paths and not np.allclose(per_path, 1.0):
            bad = self.path_ids[~np.isclose(per_path, 1.0)][:5].tolist()
            msg = f"{self.label}: paths {bad} do not belong to exactly one OD pair in Φ."
            raise InputError(msg)
        # G may only send an OD pair's flow onto that OD pair's own paths.
        off_support = self.assignment_matrix - self.assignment_matrix.multiply(
            self.od_path_incidence.T
        )
        if n_paths and abs(off_support).sum() > 1e-9:
            msg = f"{self.label}: G assigns OD flow to paths of other OD pairs."
            raise InputError(msg)

    @property
    def label(self) -> str:
        """Return the interval's name for messages, e.g. ``interval 2 (07:00-10:00)`` for index 1."""
        return format_interval(self.interval, self.begin_s, self.end_s)

    @property
    def duration_h(self) -> float:
        """Return the interval length in hours."""
        return (self.end_s - self.begin_s) / HOUR_S

    @property
    def path_od_index(self) -> np.ndarray:
        """Return, for each path, the position of its OD pair in ``od_ids``."""
        return self.od_path_incidence.tocsc().indices.copy()

    @property
    def counted(self) -> np.ndarray:
        """Return a boolean mask of the links with a count (``link_weight > 0``)."""
        return np.asarray(self.link_weight) > 0


def build_interval_systems(
    trips_with_paths: pd.DataFrame,
    paths: pd.DataFrame,
    od_pairs: pd.DataFrame,
    counts: pd.DataFrame | None,
    edges: pd.DataFrame,
    *,
    penetration_rate: float | Sequence[float],
    intervals: Sequence[tuple[float, float]] = DEFAULT_INTERVALS_S,
    n_days: int | None = None,
    saturation_flow_vph_per_lane: float = 1800.0,
    od_upper_factor: float | None = 3.0,
    path_upper_factor: float | None = None,
) -> list[IntervalSystem]:
    """Return one :class:`IntervalSystem` per time-of-day interval.

    Parameters
    ----------
    trips_with_paths : pandas.DataFrame
        Probe trips with columns ``trip_id``, ``date``, ``depart_s`` (seconds
        since midnight) and ``path_id``. A trip belongs to the interval its
        departure falls in, ``begin_s <= depart_s < end_s``. Trips without a
        path (``path_id`` missing) are left out with a warning. An optional
        ``weight`` column says how many probe trips each one counts for in G,
        x̃ and the bounds (default 1; see
        :meth:`calibration.cleaning.CleaningResult.departure_weights`).
    paths : pandas.DataFrame
        The path set: ``path_id``, ``origin_zone``, ``destination_zone``,
        ``edges`` (list of edge ids).
    od_pairs : pandas.DataFrame
        ``od_id``, ``origin_zone``, ``destination_zone``.
    counts : pandas.DataFrame or None
        Link counts: ``edge_id``, ``begin_s``, ``end_s``, ``count`` (vehicles in
        the window on an average weekday) and optionally ``weight`` (confidence,
        default 1). Windows of one edge must not overlap.
    edges : pandas.DataFrame
        Indexed by edge id, with ``lanes`` (passenger lanes); every edge of
        every path must be listed.
    penetration_rate : float or sequence of float
        Share of all trips the probes observe, in (0, 1]; one value for all
        intervals or one per interval.
    intervals : sequence of (float, float)
        ``(begin_s, end_s)`` per interval, in order and not overlapping.
        Defaults to the paper's six intervals 0-7, 7-10, 10-15, 15-19, 19-22,
        22-24 h.
    n_days : int, optional
        Number of observed days the trips were pooled over. Defaults to the
        number of distinct ``date`` values in ``trips_with_paths``.
    saturation_flow_vph_per_lane : float
        Saturation flow per lane, veh/h, for the capacity C.
    od_upper_factor : float or None
        Factor of the OD upper bound α (see Notes); ``None`` for no bound.
    path_upper_factor : float or None
        Factor of the path upper bound β (see Notes); ``None`` (default) for no
        bound other than the OD's.

    Returns
    -------
    list of IntervalSystem
        In the order of ``intervals``.

    Raises
    ------
    InputError
        If a column is missing, ids do not match between the tables, an
        interval or rate is invalid, an edge of a path is not in ``edges`` or
        has no lanes, count windows overlap, or an interval has no probe trip.

    Warns
    -----
    UserWarning
        For probe trips without a path or departing outside every interval,
        and OD pairs without a path; all are left out.

    Notes
    -----
    *Index sets.* Every interval uses the same OD pairs (those with at least
    one path), paths and links (every edge some path uses, sorted by id), so
    results of different intervals line up.

    *Assignment matrix G.* For OD pair i and its path j, ``G[j, i]`` is the
    share of i's probe trips departing in the interval that used j, pooled
    over all observed days (trips are counted, not days averaged). An OD pair
    with no probe trip in the interval but some in others takes its all-day
    shares (all its trips, any departure time); one with no probe trip at all
    splits evenly over its paths. Both fall-backs are listed in ``notes``.

    *Total trips.* ``x̃ = n_k / n_days / p_k`` with ``n_k`` the probe trips on
    paths departing in interval k and ``p_k`` its penetration rate; the OD
    prior is the same per OD pair.

    *Counts.* A count whose window ``[b, e)`` overlaps the interval contributes
    ``count × overlap / (e - b)``, i.e. vehicles are assumed spread evenly over
    the window; the link weight is the overlap-weighted mean of the
    contributing weights, and W holds it as given (the program squares it).
    A count that covers only part of the interval is the count of that part,
    which pulls the link flow low: a note says so. Counts on edges that no
    path uses cannot be fit and are listed in ``notes`` rather than raised.

    *Bounds.* With ``k_i`` the probe trips of OD pair i in the interval,
    ``α_i = od_upper_factor × max(k_i, 1) / n_days / p_k``: the factor
    (default 3) allows for the penetration rate varying in space around its
    mean, and the floor of one trip lets an OD pair not seen in this interval
    carry about what a single probe trip would imply.
    ``Σ α ≥ od_upper_factor × x̃``, so the total can always be met. β follows the same rule per path when
    ``path_upper_factor`` is given; by default it is infinite, since a path's
    flow is already bounded by its OD pair's (``0 ≤ y``, ``Φy ≤ α``) and a
    per-path bound from a handful of probe trips would fight the shares in
    G. ``C_e = lanes_e × saturation_flow_vph_per_lane × interval hours``, a
    static bound on the vehicles departing in the interval whose path uses e.
    """
    bounds = _validate_intervals(intervals)
    rates = _validate_penetration(penetration_rate, len(bounds))
    for name, factor in (("od_upper_factor", od_upper_factor), ("path_upper_factor", path_upper_factor)):
        if factor is not None and not (math.isfinite(factor) and factor > 0):
            msg = f"`{name}` must be a positive number or None, got {factor!r}."
            raise InputError(msg)
    if not (math.isfinite(saturation_flow_vph_per_lane) and saturation_flow_vph_per_lane > 0):
        msg = (
            "`saturation_flow_vph_per_lane` must be a positive number of veh/h, "
            f"got {saturation_flow_vph_per_lane!r}."
        )
        raise InputError(msg)

    path_ids, od_ids, od_of_path = _index_paths(paths, od_pairs)
    edge_ids, link_path = _link_path_incidence(paths, path_ids)
    lanes = _lanes(edges, edge_ids)
    n_od, n_paths = len(od_ids), len(path_ids)
    od_path = sp.csr_matrix(
        (np.ones(n_paths), (od_of_path, np.arange(n_paths))), shape=(n_od, n_paths)
    )

    trip_path, trip_depart_s, trip_weight, days = _index_trips(trips_with_paths, path_ids)
    if n_days is None:
        n_days = days
    if not (isinstance(n_days, (int, np.integer)) and n_days >= 1):
        msg = f"`n_days` must be a positive whole number of observed days, got {n_days!r}."
        raise InputError(msg)

    trip_interval = interval_of(trip_depart_s, bounds)
    outside = int((trip_interval < 0).sum())
    if outside:
        msg = (
            f"{outside} probe trips depart outside every interval and are left out; "
            "extend the intervals to cover them if they matter."
        )
        warnings.warn(msg, stacklevel=2)

    all_day_path = np.bincount(trip_path, weights=trip_weight, minlength=n_paths)
    all_day_od = od_path @ all_day_path
    n_paths_of_od = np.bincount(od_of_path, minlength=n_od).astype(float)

    count_prior = _counts_by_interval(counts, bounds, edge_ids)

    systems = []
    for k, (begin_s, end_s) in enumerate(bounds):
        label = format_interval(k, begin_s, end_s)
        in_k = trip_interval == k
        observed_path = np.bincount(trip_path[in_k], weights=trip_weight[in_k], minlength=n_paths)
        observed_od = od_path @ observed_path
        n_observed = float(observed_path.sum())
        if n_observed == 0:
            msg = (
                f"{label} has no probe trip on any path, so its total demand cannot be "
                "estimated; merge it with a neighbouring interval or use fewer, longer intervals."
            )
            raise InputError(msg)

        notes: list[str] = []
        shares, fallback_all_day, fallback_uniform = _path_shares(
            observed_path, observed_od, all_day_path, all_day_od, od_of_path, n_paths_of_od
        )
        if fallback_all_day:
            notes.append(
                f"{label}: {fallback_all_day} OD pairs have no probe trip in the interval; "
                "their path shares in G are their all-day shares."
            )
        if fallback_uniform:
            notes.append(
                f"{label}: {fallback_uniform} OD pairs have no probe trip at all; "
                "G splits them evenly over their paths."
            )
        assignment = sp.csr_matrix(
            (shares, (np.arange(n_paths), od_of_path)), shape=(n_paths, n_od)
        )
        assignment.eliminate_zeros()

        upscale = 1.0 / (n_days * rates[k])
        od_upper = _upper_bound(observed_od, od_upper_factor, upscale)
        path_upper = _upper_bound(observed_path, path_upper_factor, upscale)
        duration_h = (end_s - begin_s) / HOUR_S
        capacity = lanes * saturation_flow_vph_per_lane * duration_h

        link_count, link_weight, count_notes = count_prior[k]
        notes.extend(f"{label}: {note}" for note in count_notes)

        systems.append(
            IntervalSystem(
                interval=k,
                begin_s=begin_s,
                end_s=end_s,
                od_ids=od_ids,
                path_ids=path_ids,
                edge_ids=edge_ids,
                od_path_incidence=od_path,
                link_path_incidence=link_path,
                assignment_matrix=assignment,
                total_trips=n_observed * upscale,
                od_prior=observed_od * upscale,
                link_count=link_count,
                link_weight=link_weight,
                od_upper=od_upper,
                path_upper=path_upper,
                link_capacity=capacity,
                penetration_rate=float(rates[k]),
                n_days=int(n_days),
                notes=tuple(notes),
            )
        )
    return systems


def _validate_intervals(intervals: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Return the intervals as floats after checking order and overlap."""
    bounds = [(float(b), float(e)) for b, e in intervals]
    if not bounds:
        msg = "`intervals` is empty; give at least one (begin_s, end_s) pair."
        raise InputError(msg)
    for k, (begin_s, end_s) in enumerate(bounds):
        if not (math.isfinite(begin_s) and math.isfinite(end_s) and begin_s < end_s):
            msg = f"interval {k + 1} is ({begin_s}, {end_s}); it needs begin_s < end_s in seconds."
            raise InputError(msg)
        if k and begin_s < bounds[k - 1][1]:
            msg = (
                f"interval {k + 1} begins at {begin_s} s, before interval {k} ends "
                f"({bounds[k - 1][1]} s); intervals must be in order and not overlap."
            )
            raise InputError(msg)
    return bounds


def _validate_penetration(penetration_rate: float | Sequence[float], n_intervals: int) -> np.ndarray:
    """Return one penetration rate per interval, each in (0, 1]."""
    rates = np.atleast_1d(np.asarray(penetration_rate, dtype=float))
    if rates.size == 1:
        rates = np.full(n_intervals, rates[0])
    if rates.shape != (n_intervals,):
        msg = (
            f"`penetration_rate` has {rates.size} values for {n_intervals} intervals; "
            "give one value, or one per interval."
        )
        raise InputError(msg)
    bad = np.flatnonzero(~((rates > 0) & (rates <= 1)))
    if bad.size:
        msg = (
            f"penetration rate of interval {bad[0] + 1} is {rates[bad[0]]}; it must be a share "
            "in (0, 1], e.g. 0.075 for 7.5%."
        )
        raise InputError(msg)
    return rates


def _index_paths(
    paths: pd.DataFrame, od_pairs: pd.DataFrame
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return path ids, the OD ids that have paths, and each path's OD position."""
    require_columns(paths, ["path_id", "origin_zone", "destination_zone", "edges"], "paths")
    require_columns(od_pairs, ["od_id", "origin_zone", "destination_zone"], "od_pairs")
    if paths.empty:
        msg = "`paths` is empty; build the path set before the assignment mapping."
        raise InputError(msg)
    if paths["path_id"].duplicated().any():
        dup = paths.loc[paths["path_id"].duplicated(), "path_id"].head(5).tolist()
        msg = f"`paths.path_id` has duplicates, e.g. {dup}."
        raise InputError(msg)
    keys = ["origin_zone", "destination_zone"]
    if od_pairs.duplicated(keys).any():
        dup = od_pairs.loc[od_pairs.duplicated(keys), keys].head(3).to_dict("records")
        msg = f"`od_pairs` lists the same zone pair twice, e.g. {dup}."
        raise InputError(msg)
    ordered = paths.sort_values("path_id")
    merged = ordered[["path_id", *keys]].merge(od_pairs[["od_id", *keys]], on=keys, how="left")
    if merged["od_id"].isna().any():
        bad = merged.loc[merged["od_id"].isna(), "path_id"].head(5).tolist()
        msg = (
            f"paths {bad} join zone pairs that are not in `od_pairs`; "
            "rebuild the path set and OD table together."
        )
        raise InputError(msg)
    path_ids = merged["path_id"].to_numpy()
    path_od = merged["od_id"].to_numpy()
    od_ids, od_of_path = np.unique(path_od, return_inverse=True)
    dropped = len(od_pairs) - len(od_ids)
    if dropped:
        msg = f"{dropped} OD pairs have no path and are left out of the flow program."
        warnings.warn(msg, stacklevel=3)
    return path_ids, od_ids, od_of_path


def _link_path_incidence(paths: pd.DataFrame, path_ids: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """Return the sorted edge ids used by any path and Ω (edges × paths)."""
    by_id = paths.set_index("path_id")["edges"].reindex(path_ids)
    lengths = by_id.map(len).to_numpy()
    if (lengths == 0).any():
        bad = path_ids[lengths == 0][:5].tolist()
        msg = f"paths {bad} have no edges; every path needs at least one edge."
        raise InputError(msg)
    flat = np.concatenate([np.asarray(e, dtype=object) for e in by_id.to_numpy()]).astype(str)
    edge_ids, edge_of_entry = np.unique(flat, return_inverse=True)
    column = np.repeat(np.arange(len(path_ids)), lengths)
    # Duplicate (edge, path) entries are summed: a loop counts each traversal.
    link_path = sp.csr_matrix(
        (np.ones(len(flat)), (edge_of_entry, column)), shape=(len(edge_ids), len(path_ids))
    )
    return edge_ids.astype(object), link_path


def _lanes(edges: pd.DataFrame, edge_ids: np.ndarray) -> np.ndarray:
    """Return the passenger lanes of each link, checked to be positive."""
    require_columns(edges, ["lanes"], "edges")
    index = edges.index.astype(str)
    if index.duplicated().any():
        dup = index[index.duplicated()][:5].tolist()
        msg = f"the edge table lists edges {dup} more than once; give one row per edge."
        raise InputError(msg)
    lanes = pd.Series(pd.to_numeric(edges["lanes"], errors="coerce").to_numpy(dtype=float), index=index)
    missing = [e for e in edge_ids if e not in lanes.index]
    if missing:
        msg = (
            f"edges {missing[:5]} ({len(missing)} in all) are used by paths but missing "
            "from the edge table; read the network the paths were matched to."
        )
        raise InputError(msg)
    values = lanes.loc[list(edge_ids)].to_numpy()
    bad = ~(np.isfinite(values) & (values > 0))
    if bad.any():
        msg = (
            f"edges {list(edge_ids[bad][:5])} have no passenger lanes (lanes = "
            f"{values[bad][:5].tolist()}) but paths use them; fix the edge table."
        )
        raise InputError(msg)
    return values


def _index_trips(trips: pd.DataFrame, path_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Return each usable trip's path position, departure and weight, and the number of dates."""
    require_columns(trips, ["trip_id", "date", "depart_s", "path_id"], "trips_with_paths")
    n_dates = int(trips["date"].nunique())
    depart_s = pd.to_numeric(trips["depart_s"], errors="coerce").to_numpy(dtype=float)
    if not np.isfinite(depart_s).all():
        bad = trips.loc[~np.isfinite(depart_s), "trip_id"].head(5).tolist()
        msg = f"trips {bad} have no numeric `depart_s` (seconds since midnight)."
        raise InputError(msg)
    has_path = trips["path_id"].notna().to_numpy()
    if not has_path.all():
        msg = (
            f"{int((~has_path).sum())} probe trips have no path in the path set and are "
            "left out of G and x̃."
        )
        warnings.warn(msg, stacklevel=3)
    position = pd.Series(np.arange(len(path_ids)), index=path_ids)
    trip_path = position.reindex(trips.loc[has_path, "path_id"].to_numpy())
    if trip_path.isna().any():
        bad = trips.loc[has_path, "trip_id"].to_numpy()[trip_path.isna().to_numpy()][:5].tolist()
        msg = f"trips {bad} name a path_id that is not in `paths`; merge trip_path from the same path set."
        raise InputError(msg)
    weight = np.ones(len(trips)) if "weight" not in trips else pd.to_numeric(
        trips["weight"], errors="coerce").to_numpy(dtype=float)
    if not (np.isfinite(weight) & (weight > 0)).all():
        bad = trips.loc[~(np.isfinite(weight) & (weight > 0)), "trip_id"].head(5).tolist()
        msg = f"trips {bad} have a `weight` that is not a positive number (trips it stands for)."
        raise InputError(msg)
    return trip_path.to_numpy(dtype=np.int64), depart_s[has_path], weight[has_path], n_dates


def _path_shares(
    observed_path: np.ndarray,
    observed_od: np.ndarray,
    all_day_path: np.ndarray,
    all_day_od: np.ndarray,
    od_of_path: np.ndarray,
    n_paths_of_od: np.ndarray,
) -> tuple[np.ndarray, int, int]:
    """Return each path's share of its OD pair and the counts of fall-back OD pairs."""
    seen_here = observed_od > 0
    seen_any = all_day_od > 0
    od_here = seen_here[od_of_path]
    od_any = seen_any[od_of_path]
    with np.errstate(divide="ignore", invalid="ignore"):
        shares = np.where(
            od_here,
            observed_path / observed_od[od_of_path],
            np.where(od_any, all_day_path / all_day_od[od_of_path], 1.0 / n_paths_of_od[od_of_path]),
        )
    return shares, int((~seen_here & seen_any).sum()), int((~seen_any).sum())


def _upper_bound(observed: np.ndarray, factor: float | None, upscale: float) -> np.ndarray:
    """Return ``factor × max(observed, 1) × upscale``, or infinity without a factor."""
    if factor is None:
        return np.full(observed.shape, np.inf)
    return factor * np.maximum(observed, 1.0) * upscale


def _counts_by_interval(
    counts: pd.DataFrame | None, bounds: list[tuple[float, float]], edge_ids: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, list[str]]]:
    """Return (z̃, W diagonal, notes) per interval from counts split pro-rata by overlap."""
    n_links = len(edge_ids)
    empty = [(np.zeros(n_links), np.zeros(n_links), []) for _ in bounds]
    if counts is None or counts.empty:
        return empty
    require_columns(counts, ["edge_id", "begin_s", "end_s", "count"], "counts")
    frame = counts.copy()
    frame["edge_id"] = frame["edge_id"].astype(str)
    if "weight" not in frame.columns:
        frame["weight"] = 1.0
    frame["weight"] = frame["weight"].fillna(1.0)
    for column in ("begin_s", "end_s", "count", "weight"):
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        if not np.isfinite(values).all():
            row = int(np.flatnonzero(~np.isfinite(values))[0])
            msg = f"counts row {row} (edge {frame['edge_id'].iloc[row]!r}) has a non-numeric `{column}`."
            raise InputError(msg)
        frame[column] = values
    for condition, what in (
        (frame["end_s"] <= frame["begin_s"], "a window with end_s <= begin_s"),
        (frame["count"] < 0, "a negative count"),
        (frame["weight"] < 0, "a negative weight"),
    ):
        if condition.any():
            row = int(np.flatnonzero(condition.to_numpy())[0])
            msg = f"counts row {row} (edge {frame['edge_id'].iloc[row]!r}) has {what}."
            raise InputError(msg)
    # Sorted by edge and start, a window overlaps the next one of its edge when that starts before it ends.
    ordered = frame.sort_values(["edge_id", "begin_s"])
    same_edge = ordered["edge_id"].to_numpy()[1:] == ordered["edge_id"].to_numpy()[:-1]
    overlaps = same_edge & (ordered["begin_s"].to_numpy()[1:] < ordered["end_s"].to_numpy()[:-1])
    if overlaps.any():
        i = int(np.flatnonzero(overlaps)[0])
        first, second = ordered.iloc[i], ordered.iloc[i + 1]
        msg = (
            f"counts on edge {first['edge_id']!r} overlap: [{first['begin_s']}, {first['end_s']}) "
            f"and [{second['begin_s']}, {second['end_s']}) s; keep one source per edge and time "
            "so vehicles are not counted twice."
        )
        raise InputError(msg)

    # Each count row's link position (NaN: a counted edge that no path uses).
    position = pd.Series(np.arange(n_links), index=pd.Index(edge_ids.astype(str)))
    link = position.reindex(frame["edge_id"].to_numpy()).to_numpy()
    used = ~np.isnan(link)
    begin, end = frame["begin_s"].to_numpy(), frame["end_s"].to_numpy()
    count, weight = frame["count"].to_numpy(), frame["weight"].to_numpy()

    result = []
    for begin_s, end_s in bounds:
        overlap_s = np.clip(np.minimum(end, end_s) - np.maximum(begin, begin_s), 0.0, None)
        touches = overlap_s > 0
        notes = []
        unused = touches & ~used
        if unused.any():
            names = sorted(set(frame["edge_id"].to_numpy()[unused]))
            notes.append(
                f"{int(unused.sum())} count(s) on edge(s) {names[:5]} that no path uses "
                "cannot be fit; add paths through them or drop the counts."
            )
        # A window counts pro rata to its overlap with the interval; W is the mean weight over the covered time.
        rows = touches & used
        idx = link[rows].astype(np.int64)
        share = overlap_s[rows] / (end[rows] - begin[rows])
        link_count = np.bincount(idx, weights=count[rows] * share, minlength=n_links)
        covered_s = np.bincount(idx, weights=overlap_s[rows], minlength=n_links)
        weighted = np.bincount(idx, weights=weight[rows] * overlap_s[rows], minlength=n_links)
        with np.errstate(invalid="ignore", divide="ignore"):
            link_weight = np.where(covered_s > 0, weighted / covered_s, 0.0)
        partial = (covered_s > 0) & (covered_s < _FULL_COVERAGE * (end_s - begin_s))
        for e in np.flatnonzero(partial):
            notes.append(
                f"counts on edge {edge_ids[e]!r} cover {covered_s[e] / HOUR_S:.2f} h of the "
                f"interval's {(end_s - begin_s) / HOUR_S:.2f} h; z̃ is the count of the covered "
                "part only and pulls the link flow low. Give counts for the whole interval."
            )
        result.append((link_count, link_weight, notes))
    return result
