"""Rounding of continuous path flows to whole vehicles, keeping OD and interval totals.

The flow program gives path flows in vehicles as real numbers; SUMO needs a
whole number of vehicles per route. Rounding each path on its own lets the
totals drift (3,000 paths at 0.4 vehicle round to nothing), so the vehicles
are apportioned top-down with the largest-remainder (Hamilton) method:
interval total, then OD totals, then paths.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from calibration._errors import InputError

__all__ = ["RoundingError", "RoundingResult", "round_path_flows"]

# Negative flows down to this (veh) are solver noise and count as 0.
_NEGATIVE_TOLERANCE_VEH = 1e-6


@dataclass(frozen=True)
class RoundingError:
    """How far the whole vehicles are from the continuous flows, in vehicles.

    Attributes
    ----------
    max_abs_path_veh : float
        Largest ``|vehicles − path_flow|`` over paths; below 1 unless the
        caller's targets force more.
    l1_veh : float
        ``Σ |vehicles − path_flow|``.
    total_change_veh : float
        ``Σ vehicles − Σ path_flow``, in (−0.5, 0.5] unless the caller sets the
        interval total.
    """

    max_abs_path_veh: float
    l1_veh: float
    total_change_veh: float


@dataclass(frozen=True, eq=False)
class RoundingResult:
    """Whole vehicles per path and per OD pair.

    Attributes
    ----------
    vehicles : numpy.ndarray of int
        Vehicles per path, aligned with the input ``path_flow``.
    od_vehicles : pandas.Series
        Vehicles per OD pair, indexed by the OD labels of ``path_od``.
    rounding_error : RoundingError
        Deviations from the continuous flows.
    """

    vehicles: np.ndarray
    od_vehicles: pd.Series
    rounding_error: RoundingError


def round_path_flows(
    path_flow: np.ndarray,
    path_od: np.ndarray,
    *,
    od_totals: pd.Series | Mapping[object, int] | None = None,
    interval_total: int | None = None,
) -> RoundingResult:
    """Return whole vehicles per path that keep the interval and OD totals.

    Parameters
    ----------
    path_flow : numpy.ndarray
        Continuous vehicles per path, ``>= 0`` (negatives down to 1e-6 are
        taken as 0).
    path_od : numpy.ndarray
        OD label of each path (e.g. ``system.od_ids[system.path_od_index]``).
    od_totals : pandas.Series or mapping, optional
        Whole vehicles wanted per OD label; every OD label of ``path_od`` must
        be present. Default: apportioned from the interval total (see Notes).
    interval_total : int, optional
        Whole vehicles wanted in the interval. Default: ``Σ od_totals`` if
        given, else ``round(Σ path_flow)`` (halves round up).

    Returns
    -------
    RoundingResult
        ``vehicles`` (int per path), ``od_vehicles`` and ``rounding_error``.

    Raises
    ------
    InputError
        If shapes differ, a flow is negative or not finite, a target is
        negative or not whole, an OD label lacks a target, ``od_totals`` does
        not add up to ``interval_total``, or a positive target falls on an OD
        pair without paths.

    Notes
    -----
    Largest remainder, applied twice. (1) The interval total T is apportioned
    to OD pairs: each gets the floor of its continuous total ``x_i = Σ_j y_j``
    and the ``T − Σ floor(x_i)`` vehicles left go one each to the OD pairs
    with the largest fractional parts. (2) Each OD pair's total is
    apportioned to its paths the same way. With the default targets every OD
    total is ``floor(x_i)`` or ``ceil(x_i)`` and every path gets
    ``floor(y_j)`` or ``ceil(y_j)``, so no path moves by a whole vehicle and
    ``Σ vehicles = round(Σ y)``. An OD total equals ``round(x_i)`` whenever
    the rounded OD totals happen to add up to T; they cannot all be kept in
    general (three OD pairs at 0.5 vehicle: round(1.5) = 2 ≠ 0 + 0 + 0).

    A target that is not within a vehicle of the continuous total (a
    caller's ``od_totals`` or ``interval_total``) is apportioned in
    proportion to the flows instead (Hamilton's method proper), and an OD
    pair with zero flow but a positive target splits it evenly over its
    paths. Ties go to the larger flow, then to the earlier path.
    """
    flow = np.asarray(path_flow, dtype=float)
    labels = np.asarray(path_od)
    if flow.ndim != 1 or labels.shape != flow.shape:
        msg = f"`path_flow` {flow.shape} and `path_od` {labels.shape} must be 1-D and of equal length."
        raise InputError(msg)
    if not np.isfinite(flow).all():
        first = int(np.flatnonzero(~np.isfinite(flow))[0])
        msg = f"`path_flow` holds NaN or infinite values, e.g. at path position {first}."
        raise InputError(msg)
    if (flow < -_NEGATIVE_TOLERANCE_VEH).any():
        i = int(np.argmin(flow))
        msg = f"`path_flow` at path position {i} is {flow[i]:.6g} veh; flows must be >= 0."
        raise InputError(msg)
    flow = np.clip(flow, 0.0, None)

    # Step (1) needs each OD pair's continuous total x_i = Σ_j y_j.
    od_labels, od_of_path = np.unique(labels, return_inverse=True)
    od_flow = np.bincount(od_of_path, weights=flow, minlength=len(od_labels))

    if od_totals is not None:
        od_target = _od_targets(od_totals, od_labels)
        if interval_total is not None and int(interval_total) != int(od_target.sum()):
            msg = (
                f"`od_totals` add up to {int(od_target.sum())} vehicles but `interval_total` "
                f"is {int(interval_total)}; give one of them or make them agree."
            )
            raise InputError(msg)
    else:
        if interval_total is None:
            total = _round_half_up(flow.sum())
        else:
            total = _whole(interval_total, "interval_total")
        od_target = _largest_remainder(od_flow, total)

    # Step (2): each OD pair's vehicles over its paths; ``order`` groups the paths by OD pair.
    vehicles = np.zeros(len(flow), dtype=np.int64)
    order = np.argsort(od_of_path, kind="stable")
    starts = np.searchsorted(od_of_path[order], np.arange(len(od_labels) + 1))
    for i in range(len(od_labels)):
        members = order[starts[i] : starts[i + 1]]
        vehicles[members] = _largest_remainder(flow[members], int(od_target[i]))

    deviation = vehicles - flow
    return RoundingResult(
        vehicles=vehicles,
        od_vehicles=pd.Series(
            od_target.astype(np.int64), index=pd.Index(od_labels, name="od_id"), name="vehicles"
        ),
        rounding_error=RoundingError(
            max_abs_path_veh=float(np.abs(deviation).max(initial=0.0)),
            l1_veh=float(np.abs(deviation).sum()),
            total_change_veh=float(vehicles.sum() - flow.sum()),
        ),
    )


def _round_half_up(value: float) -> int:
    return int(np.floor(value + 0.5))


def _whole(value: object, name: str) -> int:
    """Return ``value`` as a non-negative int, or raise InputError."""
    number = float(value)  # type: ignore[arg-type]
    if not (np.isfinite(number) and number >= 0 and number == int(number)):
        msg = f"`{name}` must be a whole number of vehicles >= 0, got {value!r}."
        raise InputError(msg)
    return int(number)


def _od_targets(od_totals: pd.Series | Mapping[object, int], od_labels: np.ndarray) -> np.ndarray:
    """Return the caller's OD targets aligned with ``od_labels``."""
    series = od_totals if isinstance(od_totals, pd.Series) else pd.Series(dict(od_totals))
    aligned = series.reindex(od_labels)
    if aligned.isna().any():
        missing = od_labels[aligned.isna().to_numpy()][:5].tolist()
        msg = f"`od_totals` has no value for OD pairs {missing}; give one per OD label in `path_od`."
        raise InputError(msg)
    return np.array([_whole(v, f"od_totals[{k!r}]") for k, v in aligned.items()], dtype=np.int64)


def _largest_remainder(quota: np.ndarray, total: int) -> np.ndarray:
    """Return whole numbers adding up to ``total``, each the floor or ceil of its quota if possible."""
    n = len(quota)
    if total == 0:
        return np.zeros(n, dtype=np.int64)
    if n == 0:
        msg = f"a target of {total} vehicles falls on an OD pair with no path."
        raise InputError(msg)
    mass = quota.sum()
    if mass <= 0:
        quota = np.full(n, total / n)
    base = np.floor(quota)
    left = total - int(base.sum())
    remainder = quota - base
    if not (0 <= left <= int((remainder > 0).sum())):
        # The target is not within reach of floor/ceil: apportion it in proportion.
        quota = quota * (total / quota.sum())
        base = np.floor(quota)
        left = total - int(base.sum())
        remainder = quota - base
    # Largest remainder first; ties to the larger quota, then the earlier position.
    ranking = np.lexsort((np.arange(n), -quota, -remainder))
    result = base.astype(np.int64)
    result[ranking[:left]] += 1
    return result
