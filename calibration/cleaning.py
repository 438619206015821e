"""Drop what is physically implausible: undrivable routes, broken time stamps, jumps, > 100 mph.

Stage 2 of the method. A trip must be drivable on the network the later stages use
(every edge known, every consecutive pair of edges joined by a junction connection), its
time stamps must be consistent (arrival after departure, the edges left in order and
within the trip), it must not jump (a long edge passed faster than ``max_speed_mph``: a
teleport-like gap in the trace), and its average speed must not exceed ``max_speed_mph``
(GPS drift). These are data errors, and the trips are dropped.

The paper also removes trips below 5 mph (parking search, idling off-street). In a
congested city most trips that slow are the queues themselves: a drivable route with
consistent time stamps at 3 mph is a car in a jam. Such trips are flagged ``too_slow``
and returned in :attr:`CleaningResult.slow`, not thrown away: they count as demand
(:meth:`CleaningResult.for_demand`) and, by default, in the travel-time comparison and
SPSA's loss (``cleaning.score_slow_trips``; the paper's rule keeps them out).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from calibration._arrays import flat_values, index_codes, list_offsets, route_codes
from calibration._errors import InputError
from calibration._validate import reject_trips, require_columns

MPS_PER_MPH = 0.44704
"""Metres per second in one mile per hour (exact)."""

DEPARTURE_BIN_S = 1800.0
"""Width of the time-of-day bins in which :meth:`CleaningResult.departure_weights` counts drops."""

DROP_REASONS = ("empty_route", "unknown_edge", "disconnected", "broken_times", "jump", "too_fast", "too_slow")
"""Why a trip is dropped, in the order the checks run; a trip gets the first that applies."""

IMPLAUSIBLE_REASONS = DROP_REASONS[:-1]
"""The reasons that are data errors; ``too_slow`` is not one of them (see the module docstring)."""

TIME_TOLERANCE_S = 1.0
"""How far an edge's exit time may lie outside the trip, or before the previous edge's, in
seconds: SUMO and map matchers round times to the step."""

JUMP_MIN_LENGTH_M = 100.0
"""Shortest edge on which a pass above ``max_speed_mph`` counts as a jump: a short edge's
exit times are too close for a speed to mean anything."""


@dataclass(frozen=True)
class CleaningResult:
    """The trips kept by :func:`clean_trips` and the ones it dropped, with the reason.

    Attributes
    ----------
    trips : the kept rows of the input, unchanged and with their original index.
    dropped : one row per dropped trip, in input order: ``trip_id``, ``depart_s``, ``reason``
        (one of :data:`DROP_REASONS`) and ``detail`` (what was found, for a human).
    slow : the input rows of the trips dropped as ``too_slow`` (None: not kept).
    """

    trips: pd.DataFrame
    dropped: pd.DataFrame
    slow: pd.DataFrame | None = None

    def for_demand(self) -> CleaningResult:
        """Return the trips that count as demand: the kept ones and the too-slow ones, in input order.

        A trip below the speed rule has a drivable route and consistent time stamps: it
        was a vehicle on that route. In a congested city most such probes are stuck in the
        worst queues, on the paths that lead into them: on the demo twin 3-6 % of the
        probes of the peak hours, and with them dropped the estimated demand no longer
        formed those queues (simulated with the true parameters, 0.1 % of its AM trips
        were that slow against 1.3 % in a true day). So they count in the zones, paths, G
        and x̃, and (unless the paper's rule is chosen) in the travel-time comparison;
        the free-flow speeds of the network update read :attr:`trips` only.
        """
        if self.slow is None or self.slow.empty:
            return self
        trips = pd.concat([self.trips, self.slow]).sort_index(kind="stable")
        dropped = self.dropped[self.dropped["reason"] != "too_slow"].reset_index(drop=True)
        return CleaningResult(trips=trips, dropped=dropped, slow=self.slow.iloc[:0])

    @property
    def n_implausible(self) -> int:
        """Return how many trips were dropped as data errors (every reason but ``too_slow``)."""
        return int(self.dropped["reason"].isin(IMPLAUSIBLE_REASONS).sum())

    def summary(self) -> pd.Series:
        """Return the number of dropped trips per reason (every reason, zeros included)."""
        counts = self.dropped["reason"].value_counts()
        return counts.reindex(list(DROP_REASONS), fill_value=0).rename("n_trips").rename_axis("reason")

    def departure_weights(
        self, intervals_s: Sequence[tuple[float, float]] | None = None, bin_s: float = DEPARTURE_BIN_S,
    ) -> np.ndarray:
        """Return, per kept trip, how many observed trips it stands for in its departure bin.

        The weight is (kept + dropped) ÷ kept among the trips departing in the same
        ``bin_s``-wide bin of the day. The speed rule drops the probes stuck in queues, so
        the drops crowd into the peak hours (on the congested demo twin 3-6 % of the probes
        of 08:00-10:00 and 17:00-19:00, under 1 % in the shoulders), on the paths that
        queue; demand built from the kept trips alone moves from the peak hour and its
        queued paths to the shoulders, and the queues shrink. Weighted, the time profile
        comes back (measured: about 60 % of the lost peak-hour demand; the queued paths
        only come back with the too-slow trips counted, :meth:`for_demand`, after which
        the weights carry the drops that remain).

        With ``intervals_s`` the weights are scaled to sum to the kept trips of each
        interval: they then move demand within an interval and leave its total to
        :meth:`effective_penetration_rates`, which already counts the drops.
        """
        if bin_s <= 0:
            msg = f"bin_s must be positive, got {bin_s}."
            raise InputError(msg)
        kept_s = self.trips["depart_s"].to_numpy(float)
        kept_bin = np.floor(kept_s / bin_s).astype(np.int64)
        dropped_bin = np.floor(self.dropped["depart_s"].to_numpy(float) / bin_s)
        dropped_bin = dropped_bin[np.isfinite(dropped_bin)].astype(np.int64)
        bins, kept_at = np.unique(kept_bin, return_inverse=True)
        kept = np.bincount(kept_at, minlength=len(bins))
        position = np.searchsorted(bins, dropped_bin)
        matched = (position < len(bins)) & (bins[np.minimum(position, len(bins) - 1)] == dropped_bin)
        lost = np.bincount(position[matched], minlength=len(bins))  # drops in a bin without kept trips are lost
        weights = ((kept + lost) / kept)[kept_at]
        for begin_s, end_s in intervals_s or ():
            inside = (kept_s >= begin_s) & (kept_s < end_s)
            if inside.any():
                weights[inside] *= np.count_nonzero(inside) / weights[inside].sum()
        return weights

    def effective_penetration_rates(
        self, intervals_s: Sequence[tuple[float, float]], penetration_rates: Sequence[float],
    ) -> np.ndarray:
        """Return each interval's penetration rate of the *kept* trips: rate × kept ÷ observed.

        Cleaning drops trajectories, not trips: a probe too slow for the speed rule was
        still a vehicle on the road. Dividing the kept trips by the probes' rate would count
        every dropped one as a trip that never happened — on the congested demo twin the
        5 mph rule drops 2.4 % of the probes, most of them in the peaks, and the AM total
        came out 5.6 % low. Intervals by departure; one without kept trips keeps its rate.
        """
        rates = np.asarray(penetration_rates, dtype=float)
        kept_s = self.trips["depart_s"].to_numpy(float)
        dropped_s = self.dropped["depart_s"].to_numpy(float)
        out = rates.copy()
        for k, (begin_s, end_s) in enumerate(intervals_s):
            kept = np.count_nonzero((kept_s >= begin_s) & (kept_s < end_s))
            if kept:
                lost = np.count_nonzero((dropped_s >= begin_s) & (dropped_s < end_s))
                out[k] = rates[k] * kept / (kept + lost)
        return out


def clean_trips(
    trips: pd.DataFrame,
    edges: pd.DataFrame,
    successors: Mapping[str, Iterable[str]],
    *,
    min_speed_mph: float = 5.0,
    max_speed_mph: float = 100.0,
) -> CleaningResult:
    """Return the trips that are drivable on the network at a plausible average speed.

    Checks run in this order and a trip is dropped for the first that fails:

    1. ``empty_route``: the trip has no edges.
    2. ``unknown_edge``: an edge is not in ``edges``.
    3. ``disconnected``: some consecutive pair ``(e_i, e_i+1)`` has ``e_i+1`` not in
       ``successors[e_i]``.
    4. ``broken_times``: ``arrival_s`` is not after ``depart_s``, or (with
       ``exit_times_s``) an edge is left before the previous one, before the departure or
       after the arrival (by more than :data:`TIME_TOLERANCE_S`).
    5. ``jump``: (with ``exit_times_s``) an edge of at least :data:`JUMP_MIN_LENGTH_M`
       after the first is passed faster than ``max_speed_mph``.
    6. ``too_fast`` / ``too_slow``: the average speed is above ``max_speed_mph`` or below
       ``min_speed_mph`` (the bounds themselves are kept). The too-slow trips are
       plausible (a queue) and come back in :attr:`CleaningResult.slow`.

    The average speed is the route length over ``arrival_s - depart_s``, where the route
    length is the sum of the full lengths of its edges. SUMO's own ``routeLength``
    leaves out the part of the first edge before the departure position; probes do not
    tell where on its first edge a trip started, so the full length is used here. On a
    trip of a few edges this overstates the speed by up to one edge length over the
    travel time.

    Parameters
    ----------
    trips : validated trips with ``trip_id``, ``depart_s``, ``arrival_s`` and ``edges``
        (SUMO edge ids in driving order).
    edges : edge table indexed by ``edge_id`` with ``length_m``.
    successors : edge id → the edge ids reachable from it through a junction connection.
    min_speed_mph, max_speed_mph : plausible average speeds in miles per hour.

    Returns
    -------
    CleaningResult
        The kept trips and a table of the dropped ones with their reasons.

    Raises
    ------
    InputError
        If a required column is missing, ``depart_s`` or ``arrival_s`` is not finite,
        or the speed bounds are not ``0 <= min_speed_mph < max_speed_mph``.
    """
    require_columns(trips, ("trip_id", "depart_s", "arrival_s", "edges"), "trips")
    require_columns(edges, ("length_m",), "edges")
    if not 0 <= min_speed_mph < max_speed_mph:
        msg = (
            f"speed bounds must satisfy 0 <= min_speed_mph < max_speed_mph, got "
            f"min_speed_mph={min_speed_mph} and max_speed_mph={max_speed_mph}."
        )
        raise InputError(msg)
    depart_s = trips["depart_s"].to_numpy(dtype=float)
    arrival_s = trips["arrival_s"].to_numpy(dtype=float)
    reject_trips(trips, ~(np.isfinite(depart_s) & np.isfinite(arrival_s)),
                 "have a missing or infinite depart_s/arrival_s",
                 "fill in the times or drop these trips before cleaning")

    edge_ids = edges.index.astype(str)
    routes = trips["edges"]
    codes, offsets = route_codes(routes, edge_ids)
    n_trips = len(trips)
    n_edges = np.diff(offsets)
    trip_of = np.repeat(np.arange(n_trips), n_edges)
    dropped: dict[int, tuple[str, str]] = {}  # trip row -> (reason, detail)

    for trip in np.flatnonzero(n_edges == 0).tolist():
        dropped[trip] = ("empty_route", "the route has no edges")

    unknown_at = np.flatnonzero(codes < 0)
    for trip, at in _first_per_trip(trip_of[unknown_at], unknown_at).items():
        position = at - offsets[trip]
        dropped[trip] = ("unknown_edge",
                         f"edge {routes.iloc[trip][position]!r} (position {position}) is not in the network")

    # A pair is (flat position i, i + 1) within one trip; encode it as from * N + to.
    routable = np.ones(n_trips, dtype=bool)
    routable[list(dropped)] = False
    pair_at = np.flatnonzero((trip_of[:-1] == trip_of[1:]) & routable[trip_of[:-1]])
    pair_key = codes[pair_at] * len(edge_ids) + codes[pair_at + 1]
    broken_at = pair_at[~np.isin(pair_key, _successor_keys(successors, edge_ids))]
    for trip, at in _first_per_trip(trip_of[broken_at], broken_at).items():
        position = at - offsets[trip]
        route = routes.iloc[trip]
        dropped[trip] = ("disconnected",
                         f"no junction connection from edge {route[position]!r} to "
                         f"{route[position + 1]!r} (positions {position}-{position + 1})")
        routable[trip] = False

    lengths_m = edges["length_m"].to_numpy(dtype=float)
    known = codes >= 0
    route_length_m = np.bincount(trip_of[known], weights=lengths_m[codes[known]], minlength=n_trips)
    duration_s = arrival_s - depart_s
    for trip in np.flatnonzero(routable & (duration_s <= 0)).tolist():
        dropped[trip] = ("broken_times", f"arrival_s {arrival_s[trip]:g} is not after depart_s {depart_s[trip]:g}")
        routable[trip] = False
    if "exit_times_s" in trips.columns:
        _check_exit_times(trips, routable, offsets, codes, lengths_m, depart_s, arrival_s,
                          max_speed_mph * MPS_PER_MPH, dropped)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed_mph = np.where(duration_s > 0, route_length_m / duration_s, np.inf) / MPS_PER_MPH
    implausible = routable & ((speed_mph < min_speed_mph) | (speed_mph > max_speed_mph))
    for trip in np.flatnonzero(implausible).tolist():
        slow = speed_mph[trip] < min_speed_mph
        dropped[trip] = ("too_slow" if slow else "too_fast",
                         f"average speed {speed_mph[trip]:.1f} mph ({route_length_m[trip]:.0f} m in "
                         f"{duration_s[trip]:.0f} s) is {'below' if slow else 'above'} "
                         f"{min_speed_mph if slow else max_speed_mph:g} mph")

    rows = sorted(dropped)
    kept = np.ones(n_trips, dtype=bool)
    kept[rows] = False
    table = pd.DataFrame({
        "trip_id": trips["trip_id"].to_numpy()[rows],
        "depart_s": trips["depart_s"].to_numpy(float)[rows],
        "reason": [dropped[r][0] for r in rows],
        "detail": [dropped[r][1] for r in rows],
    }, columns=["trip_id", "depart_s", "reason", "detail"])
    too_slow = np.array([r for r in rows if dropped[r][0] == "too_slow"], dtype=np.int64)
    return CleaningResult(trips=trips.loc[kept], dropped=table, slow=trips.iloc[too_slow])


def _check_exit_times(
    trips: pd.DataFrame, routable: np.ndarray, offsets: np.ndarray, codes: np.ndarray,
    lengths_m: np.ndarray, depart_s: np.ndarray, arrival_s: np.ndarray, max_speed_mps: float,
    dropped: dict[int, tuple[str, str]],
) -> None:
    """Flag ``broken_times`` and ``jump`` from the edges' exit times (trips without them pass).

    Broken: an edge left more than :data:`TIME_TOLERANCE_S` before the one before it, before
    the departure or after the arrival. A jump: an edge of at least
    :data:`JUMP_MIN_LENGTH_M` (not the first, whose start position a trace does not give)
    left faster than ``max_speed_mps`` after the one before. Trips found are marked not
    ``routable`` in place and get their reason in ``dropped``.
    """
    exits_col = trips["exit_times_s"]
    n_exits = np.diff(list_offsets(exits_col))
    has = routable & (n_exits == np.diff(offsets)) & (n_exits > 0)
    if not has.any():
        return
    flat = np.asarray(flat_values(exits_col), dtype=float)
    exit_offsets = list_offsets(exits_col)
    trip_of = np.repeat(np.arange(len(trips)), n_exits)
    use = has[trip_of]
    # Each exit time's step from the one before it; a trip's first edge steps from the departure.
    first = np.zeros(len(flat), dtype=bool)
    first[exit_offsets[:-1][n_exits > 0]] = True
    previous = np.empty_like(flat)
    previous[1:] = flat[:-1]
    previous[first] = depart_s[trip_of[first]]
    step_s = flat - previous
    back = use & ((step_s < -TIME_TOLERANCE_S) | (flat > arrival_s[trip_of] + TIME_TOLERANCE_S))
    for trip, at in _first_per_trip(trip_of[back], np.flatnonzero(back)).items():
        position = at - exit_offsets[trip]
        before = "the departure" if position == 0 else f"edge {position - 1}"
        dropped[trip] = ("broken_times", f"edge {position} is left at {flat[at]:g} s, "
                         f"{-step_s[at]:.0f} s before {before}" if step_s[at] < -TIME_TOLERANCE_S else
                         f"edge {position} is left at {flat[at]:g} s, after the arrival {arrival_s[trip]:g} s")
        routable[trip] = False
        has[trip] = False
    # the route position of each exit time (the lists are as long as the routes where ``has``)
    route_at = offsets[trip_of] + np.arange(len(flat)) - exit_offsets[trip_of]
    code = np.where(has[trip_of], codes[np.clip(route_at, 0, max(len(codes) - 1, 0))], -1)
    edge_length = np.where(code >= 0, lengths_m[np.maximum(code, 0)], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        jumped = (has[trip_of] & ~first & (edge_length >= JUMP_MIN_LENGTH_M)
                  & (edge_length > max_speed_mps * np.maximum(step_s, 0.0)))
    for trip, at in _first_per_trip(trip_of[jumped], np.flatnonzero(jumped)).items():
        position = at - exit_offsets[trip]
        dropped[trip] = ("jump", f"edge {position} ({edge_length[at]:.0f} m) is passed in {max(step_s[at], 0):.1f} s, "
                         f"faster than {max_speed_mps / MPS_PER_MPH:g} mph")
        routable[trip] = False


def _successor_keys(successors: Mapping[str, Iterable[str]], edge_ids: pd.Index) -> np.ndarray:
    """Return every connection ``from -> to`` between known edges as ``from * N + to``."""
    frm = [edge for edge, targets in successors.items() for _ in targets]
    to = [nxt for targets in successors.values() for nxt in targets]
    frm_code, to_code = index_codes(frm, edge_ids), index_codes(to, edge_ids)
    known = (frm_code >= 0) & (to_code >= 0)
    return frm_code[known] * len(edge_ids) + to_code[known]


def _first_per_trip(trip_of_hit: np.ndarray, flat_at: np.ndarray) -> dict[int, int]:
    """Return trip → the first flat position among its hits (``flat_at`` is ascending)."""
    trips, first = np.unique(trip_of_hit, return_index=True)
    return dict(zip(trips.tolist(), flat_at[first].tolist(), strict=True))
