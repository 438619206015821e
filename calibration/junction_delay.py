"""The time a minor link costs, read from the probes' off-peak traversals.

SUMO meso charges a fixed time, ``--meso-minor-penalty``, to every vehicle that leaves an
edge by a turn without priority (a yield, a stop, right before left). That time shows in
the probes: off-peak, an edge left by a minor turn takes longer than one left by a major
turn, beyond what its length and speed limit explain. Left to SPSA, the penalty stands in
for what the loss wants and the probes do not show: with the interval-mean term on the
demo twin, SPSA raised it to 2.0-2.4 s (truth 0.5 s), lifting every interval's mean
travel time without a queue. Measured, it is fixed as the speed factor and spread are
(``supply.minor_penalty_from_probes``).

The measure: each (edge, kind of turn out of it) with enough off-peak traversals gives
the median of their durations; a median (least absolute deviation) regression across
them of ``median_s = pace × time_at_limit_s + intercept + penalty × minor`` reads the
penalty apart from the drivers' pace (1 / their median speed factor) and a fixed time
per edge (timing in whole seconds, the step at each segment). Only edges off traffic
lights count, since a signal's delay is the signal penalty's.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.optimize import linprog

from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.network_update import (
    FREE_FLOW_INTERVALS_S,
    off_peak_traversals,
    signalised_edges,
    time_at_limit_s,
)


@dataclass(frozen=True)
class MinorLinkDelay:
    """The minor-link delay the probes show, from :func:`minor_link_delay`.

    Attributes
    ----------
    penalty_s
        The time a minor turn adds to an edge's traversal, in s (not clipped; NaN when
        too few edges of either kind of turn have enough traversals).
    pace
        Traversal time per second of the edge's time at its limit: 1 / the drivers'
        median speed factor, as the same fit reads it.
    intercept_s
        The fixed time per traversal the fit reads, in s.
    groups
        One row per (edge, kind of turn) read: ``edge_id``, ``minor``, ``observations``,
        ``median_s``, ``time_at_limit_s`` and ``residual_s`` (NaN without a fit).
    """

    penalty_s: float
    pace: float
    intercept_s: float
    groups: pd.DataFrame

    @property
    def n_minor(self) -> int:
        """Return how many edges left by a minor turn were read."""
        return int(self.groups["minor"].sum())

    @property
    def n_major(self) -> int:
        """Return how many edges left by a major turn were read."""
        return int((~self.groups["minor"]).sum())


def minor_link_delay(
    trips: pd.DataFrame,
    edges: pd.DataFrame,
    minor_turns: Collection[tuple[str, str]],
    *,
    min_observations: int = 10,
    min_edge_time_s: float = 3.0,
    min_groups: int = 5,
    free_flow_intervals_s: Sequence[tuple[float, float]] = FREE_FLOW_INTERVALS_S,
) -> MinorLinkDelay:
    """Return the minor-link penalty the probes' off-peak traversals show.

    Parameters
    ----------
    trips
        Validated trips with ``edges`` and ``exit_times_s`` (one exit time per edge).
    edges
        Edge table indexed by ``edge_id`` with ``length_m``, ``speed_limit_mps`` and
        optionally ``signalised`` (edges ending at a traffic light are left out).
    minor_turns
        The (from edge, to edge) turns without priority
        (:attr:`calibration.network.Network.minor_turns`); every other turn is major.
    min_observations
        Fewest off-peak traversals of an (edge, kind of turn) for it to be read.
    min_edge_time_s
        Edges crossed faster than this at their limit are left out: timestamps come in
        whole seconds.
    min_groups
        Fewest (edge, kind of turn) read of each kind for a penalty to be read.
    free_flow_intervals_s
        The off-peak windows, as in :func:`calibration.network_update.free_flow_speed_limits`.

    Raises
    ------
    InputError
        If a column is missing, a trip's exit times are not one per edge, a trip uses an
        unknown edge, or an option is out of range.
    """
    require_columns(trips, ("trip_id", "edges", "exit_times_s"), "trips")
    require_columns(edges, ("length_m", "speed_limit_mps"), "edges")
    _check_minimums(min_observations, min_groups)

    edge_ids = edges.index.astype(str)
    at_limit_s = time_at_limit_s(edges)
    signalised = signalised_edges(edges)
    edge_code, next_code, duration_s = off_peak_traversals(trips, edge_ids, free_flow_intervals_s)
    read = ~signalised[edge_code] & (at_limit_s[edge_code] >= min_edge_time_s)
    edge_code, next_code, duration_s = edge_code[read], next_code[read], duration_s[read]
    turn_ids = pd.MultiIndex.from_arrays([np.asarray(edge_ids)[edge_code], np.asarray(edge_ids)[next_code]])
    minor = turn_ids.isin(list(minor_turns)) if len(turn_ids) else np.zeros(0, dtype=bool)

    traversals = pd.DataFrame({"edge": edge_code, "minor": minor, "duration_s": duration_s})
    grouped = traversals.groupby(["edge", "minor"])["duration_s"].agg(["size", "median"]).reset_index()
    grouped = grouped[grouped["size"] >= min_observations]
    groups = pd.DataFrame({
        "edge_id": np.asarray(edge_ids, dtype=object)[grouped["edge"].to_numpy(dtype=int)],
        "minor": grouped["minor"].to_numpy(dtype=bool),
        "observations": grouped["size"].to_numpy(dtype=np.int64),
        "median_s": grouped["median"].to_numpy(dtype=float),
        "time_at_limit_s": at_limit_s[grouped["edge"].to_numpy(dtype=int)],
    })
    if min(int(groups["minor"].sum()), int((~groups["minor"]).sum())) < min_groups:
        return MinorLinkDelay(penalty_s=float("nan"), pace=float("nan"), intercept_s=float("nan"),
                              groups=groups.assign(residual_s=np.nan))
    design = np.column_stack([groups["time_at_limit_s"], np.ones(len(groups)), groups["minor"].astype(float)])
    coef = least_absolute_deviations(design, groups["median_s"].to_numpy(dtype=float))
    pace, intercept_s, penalty_s = (float(c) for c in coef)
    return MinorLinkDelay(penalty_s=penalty_s, pace=pace, intercept_s=intercept_s,
                          groups=groups.assign(residual_s=groups["median_s"] - design @ coef))


@dataclass(frozen=True)
class SignalDelay:
    """The signal penalty the probes show, from :func:`signal_delay`.

    Attributes
    ----------
    penalty
        The scale of SUMO meso's signal penalty, ``--meso-tls-penalty``: the median over the
        signalised turns read of their mean off-peak extra time ÷ their mean wait for the red
        (NaN when fewer than ``min_groups`` turns are read).
    groups
        One row per signalised turn read: ``edge_id``, ``to_edge_id``, ``observations``,
        ``extra_s`` (mean off-peak time beyond the pace and fixed time of the minor-link
        fit), ``red_wait_s`` and ``ratio``.
    """

    penalty: float
    groups: pd.DataFrame


def signal_delay(
    trips: pd.DataFrame,
    edges: pd.DataFrame,
    red_wait_s: Mapping[tuple[str, str], float],
    minor: MinorLinkDelay,
    *,
    min_observations: int = 10,
    min_edge_time_s: float = 3.0,
    min_red_wait_s: float = 1.0,
    min_groups: int = 5,
    free_flow_intervals_s: Sequence[tuple[float, float]] = FREE_FLOW_INTERVALS_S,
) -> SignalDelay:
    """Return the signal penalty the probes' off-peak crossings of traffic lights show.

    Meso charges a car that crosses a signal ``--meso-tls-penalty`` × the mean wait for the
    red of a random arrival (:attr:`calibration.network.Network.signal_red_wait_s`). Off-peak,
    an arrival is random to the cycle, so the mean extra time of a signalised turn's
    traversals over what the same edge would take off signals (the minor-link fit's pace
    and fixed time, ``minor``) is that penalty × the red wait. A turn is read with at least
    ``min_observations`` traversals and a red wait of at least ``min_red_wait_s``; the
    median of their ratios is robust to a turn whose signal runs otherwise than its
    programme (actuated) or whose queue reaches back.
    """
    _check_minimums(min_observations, min_groups)
    edge_ids = edges.index.astype(str)
    at_limit_s = time_at_limit_s(edges)
    columns = ["edge_id", "to_edge_id", "observations", "extra_s", "red_wait_s", "ratio"]
    if not np.isfinite(minor.pace) or not red_wait_s:
        return SignalDelay(penalty=float("nan"), groups=pd.DataFrame(columns=columns))
    edge_code, next_code, duration_s = off_peak_traversals(trips, edge_ids, free_flow_intervals_s)
    names = np.asarray(edge_ids, dtype=object)
    turns = pd.MultiIndex.from_arrays([names[edge_code], names[next_code]])
    waits = pd.Series(red_wait_s, dtype=float)
    wait = waits.reindex(turns).to_numpy() if len(waits) else np.full(len(turns), np.nan)
    read = np.isfinite(wait) & (at_limit_s[edge_code] >= min_edge_time_s)
    extra_s = duration_s - (minor.pace * at_limit_s[edge_code] + minor.intercept_s)
    traversals = pd.DataFrame({"edge_id": names[edge_code][read], "to_edge_id": names[next_code][read],
                               "extra_s": extra_s[read], "red_wait_s": wait[read]})
    grouped = (traversals.groupby(["edge_id", "to_edge_id"])
               .agg(observations=("extra_s", "size"), extra_s=("extra_s", "mean"), red_wait_s=("red_wait_s", "first"))
               .reset_index())
    grouped = grouped[(grouped["observations"] >= min_observations) & (grouped["red_wait_s"] >= min_red_wait_s)]
    groups = grouped.assign(ratio=grouped["extra_s"] / grouped["red_wait_s"])[columns].reset_index(drop=True)
    penalty = float(np.median(groups["ratio"])) if len(groups) >= min_groups else float("nan")
    return SignalDelay(penalty=penalty, groups=groups)


def _check_minimums(min_observations: int, min_groups: int) -> None:
    if min_observations < 1 or min_groups < 1:
        msg = f"min_observations and min_groups must be at least 1, got {min_observations} and {min_groups}."
        raise InputError(msg)


def least_absolute_deviations(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Return the coefficients β that minimise Σ |target − design β| (median regression, a linear program).

    With u, v ≥ 0 the positive and negative residuals: minimise Σ (u + v) subject to
    design β + u − v = target, β free (HiGHS).
    """
    n, k = design.shape
    cost = np.concatenate([np.zeros(k), np.ones(2 * n)])
    identity = sparse.identity(n, format="csr")
    equality = sparse.hstack([sparse.csr_matrix(design), identity, -identity], format="csr")
    bounds = [(None, None)] * k + [(0, None)] * (2 * n)
    solution = linprog(cost, A_eq=equality, b_eq=target, bounds=bounds, method="highs")
    if not solution.success:  # pragma: no cover - a feasible LP with a bounded optimum always solves
        msg = f"the median regression of the minor-link delay did not solve: {solution.message}"
        raise InputError(msg)
    return np.asarray(solution.x[:k], dtype=float)
