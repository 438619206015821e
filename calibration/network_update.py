"""New speed limits from the free-flow speeds that probe vehicles drove on each edge.

Stage 1 of the method: OpenStreetMap speed limits are often outdated or wrong, so each
edge the probes cover well takes the 80th percentile of its observed free-flow speeds.
Writing the patched network is :func:`calibration.network.write_speed_patched_network`.

By default the percentile is read *relative to the network*: an edge's limit changes
only when its ratio of free-flow speed to posted limit stands out from the typical
(median) ratio of covered edges of its own kind — those that end at a traffic light and
those that do not. The typical ratio is the drivers' speed factor and the delay at
junctions, which the supply stage calibrates (``speed_factor``, the meso junction and
signal penalties); copying it into every limit counts it twice. On the demo twin, whose
limits are right, the absolute rule lowered 99 edges by a median 11 % (the true speed
factor is 0.9) and travel times on the patched network came out 8 % longer under the
true parameters. One network-wide ratio (0.89) still lowered 16 signal approaches, most
to the 0.5 × floor: their off-peak 80th percentile includes the red phase (median ratio
0.37 against 0.90 for the other edges), which meso's signal penalty already charges. Read
against each other, 14 edges change, up and down.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from calibration._arrays import flat_values, list_offsets, route_codes
from calibration._errors import InputError
from calibration._validate import reject_trips, require_columns
from calibration.units import DAY_S, HOUR_S

if TYPE_CHECKING:
    from calibration.junction_delay import MinorLinkDelay, SignalDelay

FREE_FLOW_INTERVALS_S: tuple[tuple[float, float], ...] = (
    (22 * HOUR_S, 6 * HOUR_S),
    (10 * HOUR_S, 15 * HOUR_S),
)
"""Off-peak windows as (start_s, end_s) since midnight: night 22:00-06:00 and midday 10:00-15:00."""


@dataclass(frozen=True)
class SpeedUpdate:
    """Free-flow speed limits per edge, from :func:`free_flow_speed_limits`.

    Attributes
    ----------
    speeds
        One row per edge of the edge table, in its order: ``edge_id``,
        ``observations`` (off-peak traversals used), ``free_flow_speed_mps`` (the
        percentile of those traversal speeds, NaN without any), ``signalised``
        (the edge ends at a traffic light), ``typical_ratio`` (the ratio its speed was
        read against), ``relative_speed`` (free-flow speed ÷ old limit ÷
        ``typical_ratio``), ``old_speed_mps``, ``new_speed_mps`` and ``updated``
        (whether the edge took a new limit).
    percentile
        The percentile of the off-peak speeds that was used.
    min_observations
        The fewest off-peak traversals an edge needed to be updated.
    typical_ratios
        Kind of edge (``"signalised"``, ``"unsignalised"``) → the median
        ratio of free-flow speed to limit over its covered edges, which the relative
        rule reads its edges against (the absolute rule reads every edge against 1.0);
        NaN for a kind with too few covered edges to tell (under the relative rule its
        edges keep their limits). The unsignalised ratio is the drivers' speed factor as
        the probes show it (:attr:`speed_factor`).
    typical_spread
        The median over the unsignalised edges read of their ``relative_spread`` (the
        interquartile range of the off-peak traversal speeds ÷ 1.349 ÷ their median): the
        spread of the drivers' speed factors relative to their mean (:attr:`speed_dev`);
        NaN where the unsignalised ratio is.
    minor_delay
        The time a minor turn costs as the same traversals show it
        (:func:`calibration.junction_delay.minor_link_delay`), or None when not read.
    signal_delay
        The signal penalty as the same traversals show it
        (:func:`calibration.junction_delay.signal_delay`), or None when not read.
    """

    speeds: pd.DataFrame
    percentile: float
    min_observations: int
    typical_ratios: dict[str, float]
    typical_spread: float = float("nan")
    minor_delay: MinorLinkDelay | None = None
    signal_delay: SignalDelay | None = None

    @property
    def speed_factor(self) -> float:
        """Return the probes' typical free-flow speed ÷ limit away from signals (NaN if unknown).

        On the demo twin it is 0.902 where the drivers' true speedFactor is 0.9: the
        spread of the drivers' factors (speedDev 0.1) lifts the 80th percentile, and
        whatever else slows a free-flowing car on an edge lowers it, by about as much.
        On real trajectories the ratio carries everything but the signals that keeps free
        traffic under the limit, which in meso (no junction delay off signals by default)
        only the speed factor can stand for.
        """
        return float(self.typical_ratios.get("unsignalised", float("nan")))

    @property
    def speed_dev(self) -> float:
        """Return the spread of the drivers' speed factors as the probes show it (NaN if unknown).

        Each unsignalised edge's off-peak speeds spread as its drivers' speed factors do:
        their interquartile range ÷ 1.349 is a normal's standard deviation, read relative
        to the edge's median (a junction delay slows every driver of an edge alike), and
        times :attr:`speed_factor` it is SUMO's ``speedDev``. The quartiles leave out the
        tails, where trucks and a queue at the junction sit. On the demo and jam twins
        (true speedDev 0.2, 8 % trucks) it reads 0.188 and 0.198; on SUMO meso runs of the
        demo's calibrated scenario with speedDev 0.1, 0.2 and 0.3 it reads about 0.097,
        0.195 and 0.31. SPSA had left it at 0.05-0.21, and at 0.09 every main interval of
        the demo's draw 4 was 13-25 % short of the truth's time loss (within 4 % at 0.2).
        """
        return float(self.speed_factor * self.typical_spread)

    @property
    def minor_penalty_s(self) -> float:
        """Return the time a minor turn costs as the probes show it, SUMO's ``--meso-minor-penalty`` (NaN if unknown).

        On the demo twin's days (truth 0.5 s), samples of the size of its probes read 0.45-0.54 s.
        """
        return float("nan") if self.minor_delay is None else float(self.minor_delay.penalty_s)

    @property
    def tls_penalty(self) -> float:
        """Return the signal penalty as the probes show it, SUMO's ``--meso-tls-penalty`` (NaN if unknown).

        On the demo twin (truth 0.5) its draw-4 probes read 0.52, samples of that size from its days 0.51-0.53.
        """
        return float("nan") if self.signal_delay is None else float(self.signal_delay.penalty)

    @property
    def new_speed_mps(self) -> dict[str, float]:
        """Return edge id → new speed limit in m/s, for the updated edges only."""
        updated = self.speeds[self.speeds["updated"]]
        return dict(zip(updated["edge_id"], updated["new_speed_mps"].astype(float), strict=True))


def free_flow_speed_limits(
    trips: pd.DataFrame,
    edges: pd.DataFrame,
    *,
    percentile: float = 80.0,
    min_observations: int = 10,
    free_flow_intervals_s: Sequence[tuple[float, float]] = FREE_FLOW_INTERVALS_S,
    max_speed_ratio: float | None = 1.3,
    min_speed_ratio: float | None = 0.5,
    min_edge_time_s: float = 5.0,
    relative: bool = True,
    tolerance: float = 0.1,
    min_kind_edges: int = 5,
) -> SpeedUpdate:
    """Return each edge's speed limit replaced by a percentile of its off-peak probe speeds.

    A traversal of edge ``i`` of a trip runs from the exit time of edge ``i - 1`` to
    the exit time of edge ``i``; its speed is the edge length over that time. The first
    and last edge of every trip are skipped, since the vehicle drives only part of them.
    Traversals with a non-positive or missing duration are skipped too.

    Free flow is taken as "off-peak": a traversal counts if it enters the edge inside
    one of ``free_flow_intervals_s`` (by default night 22:00-06:00 and midday
    10:00-15:00). Night alone is free flow for certain but too thin a sample at a
    probe penetration of a few percent; midday adds most of the coverage at speeds
    close to free flow, and taking a high percentile rather than the mean discounts the
    traversals that still met some congestion or a red light.

    An edge with at least ``min_observations`` such traversals gets the
    ``percentile``-th percentile of their speeds (linear interpolation), capped at
    ``max_speed_ratio`` times its current limit; every other edge keeps its limit. The
    cap guards against timing noise on short edges (one second of error on a 20 m edge
    is several m/s) and against map-matching errors; pass ``None`` to drop it where the
    posted limits are known to be badly wrong. Limits are lowered down to
    ``min_speed_ratio`` times the current one (None: no floor, as in the paper).

    With ``relative`` (the default) the free-flow speed is first divided by the typical
    ratio r of its kind = median over the edges of that kind with enough observations
    of (free-flow speed ÷ limit): such an edge's new limit is limit × ratio ÷ r, and it
    keeps its limit unless that differs from it by more than ``tolerance`` (a share;
    percentile noise on a well-observed edge is a few per cent). The kinds are the
    edges that end at a traffic light (``edges["signalised"]``; without that column
    every edge is of one kind) and the others: a signal approach's off-peak speeds
    include the red phase, so only another approach tells whether its limit is wrong.
    A kind with fewer than ``min_kind_edges`` such edges keeps its limits. The absolute
    rule of the paper, new limit = free-flow speed, is ``relative=False, tolerance=0``.

    Edges that take less than ``min_edge_time_s`` to cross at their current limit keep
    it: probe timestamps (and SUMO meso's exit times) come in whole seconds, so on a
    10 m edge one second more or less is a factor of two in speed — such edges got
    limits of 0.2 m/s and jammed the whole network before this rule.

    Parameters
    ----------
    trips
        Validated trips with ``edges`` and ``exit_times_s`` (one exit time per
        edge, seconds since that day's midnight).
    edges
        Edge table indexed by ``edge_id`` with ``length_m`` and ``speed_limit_mps``,
        and optionally ``signalised`` (bool, as :func:`calibration.network.read_network`
        gives it).
    percentile
        Which percentile of the off-peak speeds becomes the limit, in [0, 100].
    min_observations
        Fewest off-peak traversals an edge needs to be updated.
    free_flow_intervals_s
        ``(start_s, end_s)`` windows since midnight, start
        inclusive and end exclusive; a window with ``start_s > end_s`` wraps midnight.
        Entry times past midnight (``>= 86400``) are taken modulo one day.
    max_speed_ratio
        Cap on the new limit as a multiple of the current one, or None.
    min_speed_ratio
        Floor on the new limit as a multiple of the current one, or None.
    min_edge_time_s
        Edges crossed faster than this at their current limit are not updated.
    relative
        Read the free-flow speeds against the network's typical ratio to the limits.
    tolerance
        Smallest relative change of a limit that is made, in [0, 1).
    min_kind_edges
        Fewest covered edges of a kind for its typical ratio to be read.

    Returns
    -------
    SpeedUpdate
        The per-edge table of observations and old and new limits.

    Raises
    ------
    InputError
        If a column is missing, a trip's ``exit_times_s`` does not hold one time per
        edge, a trip uses an edge not in ``edges``, or an option is out of range.
    """
    require_columns(trips, ("trip_id", "edges", "exit_times_s"), "trips")
    require_columns(edges, ("length_m", "speed_limit_mps"), "edges")
    _check_options(percentile, min_observations, free_flow_intervals_s, max_speed_ratio, tolerance)
    if min_kind_edges < 1:
        msg = f"min_kind_edges must be at least 1, got {min_kind_edges}."
        raise InputError(msg)

    edge_ids = edges.index.astype(str)
    lengths_m = edges["length_m"].to_numpy(dtype=float)
    old_mps = edges["speed_limit_mps"].to_numpy(dtype=float)
    signalised = signalised_edges(edges)

    edge_code, _, duration_s = off_peak_traversals(trips, edge_ids, free_flow_intervals_s)
    speed_mps = pd.Series(lengths_m[edge_code] / duration_s)
    observations, free_flow_mps, spread = _edge_percentiles(edge_code, speed_mps, len(edge_ids), percentile)
    # An edge is read when it has enough traversals and takes long enough to time at its limit.
    timeable = time_at_limit_s(edges) >= min_edge_time_s
    eligible = (observations >= min_observations) & timeable
    ratio = free_flow_mps / np.maximum(old_mps, 1e-9)
    typical_ratios, typical, eligible = _typical_ratios(ratio, eligible, signalised, min_kind_edges=min_kind_edges,
                                                        relative=relative)
    read_unsignalised = eligible & ~signalised
    typical_spread = (float(np.median(spread[read_unsignalised]))
                      if np.isfinite(typical_ratios.get("unsignalised", np.nan)) else float("nan"))
    new_mps, updated = _new_limits(old_mps, ratio, typical, eligible, max_speed_ratio=max_speed_ratio,
                                   min_speed_ratio=min_speed_ratio, tolerance=tolerance)
    speeds = pd.DataFrame({
        "edge_id": np.asarray(edge_ids, dtype=object),
        "observations": observations.astype(np.int64),
        "free_flow_speed_mps": free_flow_mps,
        "signalised": signalised,
        "typical_ratio": typical,
        "relative_speed": ratio / typical,
        "relative_spread": spread,
        "old_speed_mps": old_mps,
        "new_speed_mps": new_mps,
        "updated": updated,
    })
    return SpeedUpdate(speeds=speeds, percentile=float(percentile), min_observations=min_observations,
                       typical_ratios=typical_ratios, typical_spread=typical_spread)


def time_at_limit_s(edges: pd.DataFrame) -> np.ndarray:
    """Return each edge's time at its speed limit, s (in the table's order)."""
    return (edges["length_m"].to_numpy(dtype=float)
            / np.maximum(edges["speed_limit_mps"].to_numpy(dtype=float), 1e-9))


def signalised_edges(edges: pd.DataFrame) -> np.ndarray:
    """Return whether each edge ends at a traffic light (all False without a ``signalised`` column)."""
    return (edges["signalised"].to_numpy(dtype=bool) if "signalised" in edges
            else np.zeros(len(edges), dtype=bool))


def interior_traversals(
    trips: pd.DataFrame, edge_ids: pd.Index,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return the trip, edge, next edge (positions in ``edge_ids``), entry time and duration in s of every traversal.

    Interior edges only (not a trip's first or last, which it drives only part of); a
    traversal runs from the previous edge's exit to its own; those without finite times are
    left out. Raises an InputError when a trip's exit times are not one per edge or it uses an
    unknown edge.
    """
    codes, offsets = route_codes(trips["edges"], edge_ids)
    n_edges = np.diff(offsets)
    reject_trips(trips, n_edges != np.diff(list_offsets(trips["exit_times_s"])),
                 "have exit_times_s of another length than edges", "give one exit time per edge")
    trip_of = np.repeat(np.arange(len(trips)), n_edges)
    if (codes < 0).any():
        at = int(np.flatnonzero(codes < 0)[0])
        trip = int(trip_of[at])
        msg = (
            f"trip_id {trips['trip_id'].iloc[trip]!r} uses edge "
            f"{trips['edges'].iloc[trip][at - offsets[trip]]!r}, which is not in the edge table; "
            f"drop such trips with calibration.cleaning.clean_trips first."
        )
        raise InputError(msg)
    exit_s = np.asarray(flat_values(trips["exit_times_s"]), dtype=float)
    position = np.arange(len(codes)) - offsets[trip_of]
    interior = np.flatnonzero((position >= 1) & (position <= n_edges[trip_of] - 2))
    entry_s = exit_s[interior - 1]
    duration_s = exit_s[interior] - entry_s
    timed = np.isfinite(duration_s) & (duration_s >= 0)
    at = interior[timed]
    return trip_of[at], codes[at], codes[at + 1], entry_s[timed], duration_s[timed]


def off_peak_traversals(
    trips: pd.DataFrame, edge_ids: pd.Index, free_flow_intervals_s: Sequence[tuple[float, float]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the edge, the next edge (positions in ``edge_ids``) and the duration in s of every off-peak traversal.

    Interior edges only (`interior_traversals`) that take some time and enter inside
    ``free_flow_intervals_s``.
    """
    _, edge_code, next_code, entry_s, duration_s = interior_traversals(trips, edge_ids)
    off_peak = (duration_s > 0) & _in_intervals(np.mod(entry_s, DAY_S), free_flow_intervals_s)
    return edge_code[off_peak], next_code[off_peak], duration_s[off_peak]


def _edge_percentiles(edge_code: np.ndarray, speed_mps: pd.Series, n_edges: int,
                      percentile: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return per edge the number of traversals, the ``percentile`` of their speeds and their relative spread.

    The spread is the interquartile range ÷ 1.349 (a normal's standard deviation) ÷ the
    median; NaN without traversals.
    """
    by_edge = speed_mps.groupby(edge_code)
    observations = by_edge.size().reindex(range(n_edges), fill_value=0).to_numpy()
    # one pass over the traversals for all the quantiles (the percentile may be one of the quartiles)
    levels = sorted({percentile / 100, 0.25, 0.5, 0.75})
    quantiles = by_edge.quantile(levels).unstack().reindex(range(n_edges))
    free_flow_mps, q25, q50, q75 = (quantiles[q].to_numpy() for q in (percentile / 100, 0.25, 0.5, 0.75))
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = (q75 - q25) / 1.349 / q50
    return observations, free_flow_mps, spread


def _typical_ratios(
    ratio: np.ndarray, eligible: np.ndarray, signalised: np.ndarray, *, min_kind_edges: int, relative: bool,
) -> tuple[dict[str, float], np.ndarray, np.ndarray]:
    """Return each kind's median free-flow ratio, the ratio every edge is read against, and the edges still eligible.

    Under the relative rule an edge is read against its kind's median, and a kind with fewer than
    ``min_kind_edges`` eligible edges is not updated; under the absolute rule every edge is read against 1.
    """
    typical_ratios: dict[str, float] = {}
    typical = np.ones(len(ratio))
    eligible = eligible.copy()
    for kind, members in (("unsignalised", ~signalised), ("signalised", signalised)):
        if not members.any():
            continue
        known = eligible & members
        typical_ratios[kind] = float(np.median(ratio[known])) if known.sum() >= min_kind_edges else float("nan")
        if relative:
            typical[members] = typical_ratios[kind]
            if known.sum() < min_kind_edges:
                eligible &= ~members
    return typical_ratios, typical, eligible


def _new_limits(
    old_mps: np.ndarray, ratio: np.ndarray, typical: np.ndarray, eligible: np.ndarray, *,
    max_speed_ratio: float | None, min_speed_ratio: float | None, tolerance: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Return every edge's limit after the update (m/s) and whether it changed.

    The target is the old limit × ``ratio`` ÷ ``typical``, clipped to ``[min_speed_ratio,
    max_speed_ratio]`` times the old limit; an eligible edge takes it when it differs from
    the old limit by more than ``tolerance``.
    """
    target_mps = old_mps * ratio / typical
    capped_mps = target_mps if max_speed_ratio is None else np.minimum(target_mps, max_speed_ratio * old_mps)
    if min_speed_ratio is not None:
        capped_mps = np.maximum(capped_mps, min_speed_ratio * old_mps)
    with np.errstate(invalid="ignore"):
        updated = eligible & (np.abs(capped_mps / old_mps - 1.0) > tolerance)
    return np.where(updated, capped_mps, old_mps), updated


def _in_intervals(time_of_day_s: np.ndarray, intervals_s: Sequence[tuple[float, float]]) -> np.ndarray:
    """Return whether each time of day lies in one of the windows (wrapping midnight if start > end)."""
    inside = np.zeros(len(time_of_day_s), dtype=bool)
    for start_s, end_s in intervals_s:
        if start_s < end_s:
            inside |= (time_of_day_s >= start_s) & (time_of_day_s < end_s)
        else:
            inside |= (time_of_day_s >= start_s) | (time_of_day_s < end_s)
    return inside


def _check_options(
    percentile: float,
    min_observations: int,
    intervals_s: Sequence[tuple[float, float]],
    max_speed_ratio: float | None,
    tolerance: float = 0.0,
) -> None:
    if not 0 <= tolerance < 1:
        msg = f"tolerance must lie in [0, 1) (a share of the limit), got {tolerance}."
        raise InputError(msg)
    if not 0 <= percentile <= 100:
        msg = f"percentile must lie in [0, 100], got {percentile}."
        raise InputError(msg)
    if min_observations < 1:
        msg = f"min_observations must be at least 1, got {min_observations}."
        raise InputError(msg)
    if not intervals_s:
        msg = "free_flow_intervals_s is empty; give at least one (start_s, end_s) off-peak window."
        raise InputError(msg)
    for start_s, end_s in intervals_s:
        if not (0 <= start_s <= DAY_S and 0 <= end_s <= DAY_S) or start_s == end_s:
            msg = (
                f"free-flow window ({start_s}, {end_s}) is not a window of the day: give "
                f"0 <= start_s, end_s <= 86400 with start_s != end_s (start_s > end_s wraps midnight)."
            )
            raise InputError(msg)
    if max_speed_ratio is not None and max_speed_ratio <= 0:
        msg = f"max_speed_ratio must be positive or None, got {max_speed_ratio}."
        raise InputError(msg)
