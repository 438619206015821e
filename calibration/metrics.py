"""Goodness of fit of a simulated weekday: GEH on link flows, throughput, travel-time errors.

Stage 10 of the method. Everything here is pure: arrays and DataFrames in, numbers and
DataFrames out, no SUMO, no files, no Prefect. The figures are the ones practitioners
check a calibrated model with:

* **GEH** on hourly link flows, ``sqrt(2 (m - c)² / (m + c))`` for a modelled flow m and
  a counted flow c in veh/h; a link-hour fits when GEH < 5.
* **Throughput**: the share of the loaded vehicles that arrive.
* **Travel-time errors** of matched trips: MSE (s²), mean absolute percentage error and
  the share within 15% of the observed time.

Link flows are entries per edge and period: a vehicle enters the first edge of its route
at its departure and every later edge when it leaves the one before
(``exit_times_s``), the same rule the twin city uses for its true link flows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from calibration._arrays import interval_of
from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.units import DAY_S, HOUR_S

__all__ = [
    "GEH_THRESHOLD",
    "flow_errors",
    "geh",
    "geh_share",
    "geh_share_by_interval",
    "interval_flows",
    "interval_of",
    "link_hour_flows",
    "throughput",
    "travel_time_errors",
    "travel_time_errors_by_interval",
    "trips_per_interval",
]

GEH_THRESHOLD = 5.0
"""A link-hour fits when its GEH is below this (the usual acceptance rule)."""

_WITHIN_SHARE = 0.15


# --- GEH ---------------------------------------------------------------------------------

def geh(simulated: ArrayLike, observed: ArrayLike) -> np.ndarray | float:
    """Return the GEH statistic of each pair of hourly flows (veh/h); 0 where both are 0.

    ``GEH = sqrt(2 (m - c)² / (m + c))`` with m the simulated and c the observed flow.
    A scalar pair gives a float, arrays give an array of their broadcast shape.

    Raises
    ------
    InputError
        If a flow is negative or not finite.
    """
    m, c = _flows(simulated, "simulated"), _flows(observed, "observed")
    total = m + c
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(total > 0, np.sqrt(2.0 * (m - c) ** 2 / np.where(total > 0, total, 1.0)), 0.0)
    return float(value) if value.ndim == 0 else value


def geh_share(simulated: ArrayLike, observed: ArrayLike, threshold: float = GEH_THRESHOLD) -> float:
    """Return the share of pairs of hourly flows whose GEH is below ``threshold`` (NaN if none)."""
    value = np.atleast_1d(geh(simulated, observed))
    return float((value < threshold).mean()) if value.size else float("nan")


def _flows(values: ArrayLike, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    bad = ~np.isfinite(array) | (array < 0)
    if bad.any():
        at = np.flatnonzero(bad.ravel())[0]
        msg = (f"`{name}` flows must be finite and >= 0 veh/h; value {array.ravel()[at]!r} at "
               f"position {at} is not. Fill link-hours without traffic with 0.")
        raise InputError(msg)
    return array


# --- link flows --------------------------------------------------------------------------

def link_hour_flows(
    trips: pd.DataFrame,
    *,
    edges: Sequence[str] | None = None,
    begin_s: float = 0.0,
    end_s: float = DAY_S,
    period_s: float = HOUR_S,
) -> pd.DataFrame:
    """Return the vehicles entering each edge in each period: ``edge_id``, ``hour``, ``flow``.

    A trip enters its first edge at ``depart_s`` and edge ``i`` at ``exit_times_s[i - 1]``.
    Periods are ``[k · period_s, (k + 1) · period_s)`` since midnight and ``hour`` is k
    (the hour of the day for the default ``period_s``); only entries in
    ``[begin_s, end_s)`` count. Trips without a route, a departure or exit times (never
    inserted, or not recorded) are skipped, and so are edges with a missing or negative
    exit time before them (not reached).

    Parameters
    ----------
    trips : ``depart_s``, ``edges`` (list of edge ids) and ``exit_times_s`` (one time per
        edge), e.g. ``SimulationResult.trips`` of a run with recorded routes.
    edges : report exactly these edges, with a row for every edge and period between
        ``begin_s`` and ``end_s`` (zeros included), so that GEH over all links sees the
        link-hours without traffic too; entries on other edges are left out. None
        reports the edge-periods with at least one entry.
    begin_s, end_s : the time window in seconds since midnight.
    period_s : length of a period in seconds.

    Returns
    -------
    pandas.DataFrame
        ``edge_id`` (str), ``hour`` (int), ``flow`` (float, vehicles in the period),
        sorted by edge and period.
    """
    require_columns(trips, ("depart_s", "edges", "exit_times_s"), "trips",
                    fix="Run the simulation with recorded routes (record_routes=True)")
    if not (period_s > 0 and end_s > begin_s):
        msg = f"need period_s > 0 and end_s > begin_s, got {period_s}, {begin_s}, {end_s}."
        raise InputError(msg)
    edge_id, entry_s = _entries(trips)
    inside = (entry_s >= begin_s) & (entry_s < end_s)
    edge_id, entry_s = edge_id[inside], entry_s[inside]
    hour = np.floor(entry_s / period_s).astype(np.int64)
    first, last = int(np.floor(begin_s / period_s)), int(np.ceil(end_s / period_s)) - 1
    if edges is not None:
        names = pd.Index(np.asarray(list(edges), dtype=object).astype(str))
        code = names.get_indexer(edge_id)
        keep = code >= 0
        n_hours = last - first + 1
        counts = np.bincount(code[keep] * n_hours + (hour[keep] - first),
                             minlength=len(names) * n_hours).astype(float)
        return pd.DataFrame({
            "edge_id": np.repeat(names.to_numpy(), n_hours),
            "hour": np.tile(np.arange(first, last + 1, dtype=np.int64), len(names)),
            "flow": counts,
        }).sort_values(["edge_id", "hour"], kind="stable").reset_index(drop=True)
    frame = pd.DataFrame({"edge_id": edge_id, "hour": hour})
    flows = frame.groupby(["edge_id", "hour"], sort=True).size().rename("flow").astype(float)
    return flows.reset_index()


def _entries(trips: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Return the edge id and entry time of every recorded edge entry of every trip."""
    edges = trips["edges"].to_numpy()
    exits = trips["exit_times_s"].to_numpy()
    depart = pd.to_numeric(trips["depart_s"], errors="coerce").to_numpy(dtype=float)
    usable = np.array([
        isinstance(e, (list, tuple, np.ndarray)) and isinstance(x, (list, tuple, np.ndarray))
        and len(e) > 0 and len(e) == len(x)
        for e, x in zip(edges, exits, strict=True)
    ], dtype=bool) & np.isfinite(depart)
    if not usable.any():
        return np.empty(0, dtype=object), np.empty(0)
    lengths = np.fromiter((len(e) for e in edges[usable]), dtype=np.int64)
    flat_edges = np.concatenate([np.asarray(e, dtype=object) for e in edges[usable]]).astype(str)
    flat_exits = np.concatenate([np.asarray(x, dtype=float) for x in exits[usable]])
    # An edge is entered when the one before it is left, a trip's first edge when it departs.
    entry = np.empty_like(flat_exits)
    entry[1:] = flat_exits[:-1]
    starts = np.cumsum(lengths) - lengths
    entry[starts] = depart[usable]
    reached = np.isfinite(entry) & (entry >= 0)
    return flat_edges[reached].astype(object), entry[reached]


def interval_flows(flows: pd.DataFrame, *, intervals_s: Sequence[tuple[float, float]],
                   period_s: float = HOUR_S) -> pd.DataFrame:
    """Return link flows summed into time-of-day intervals, with their mean hourly rate.

    Parameters
    ----------
    flows : ``edge_id``, ``hour``, ``flow`` as from :func:`link_hour_flows` (``hour`` is
        the period index for ``period_s``). A period belongs to the interval its start
        falls in; periods in no interval are left out.
    intervals_s : ``(begin_s, end_s)`` per interval.

    Returns
    -------
    pandas.DataFrame
        ``edge_id``, ``interval`` (0-based), ``begin_s``, ``end_s``, ``flow`` (vehicles
        in the interval) and ``flow_vph`` (flow over the interval's hours: the hourly
        flow GEH is defined on). Every edge of ``flows`` has a row for every interval.
    """
    k = interval_of(flows["hour"].to_numpy(dtype=float) * period_s, intervals_s)
    inside = flows[k >= 0].assign(interval=k[k >= 0])
    names = pd.Index(pd.unique(flows["edge_id"].astype(str)))
    grid = pd.MultiIndex.from_product([names, range(len(intervals_s))], names=["edge_id", "interval"])
    total = inside.groupby(["edge_id", "interval"])["flow"].sum().reindex(grid, fill_value=0.0)
    result = total.astype(float).reset_index()
    bounds = np.asarray(intervals_s, dtype=float)
    result["begin_s"] = bounds[result["interval"], 0]
    result["end_s"] = bounds[result["interval"], 1]
    result["flow_vph"] = result["flow"] / ((result["end_s"] - result["begin_s"]) / HOUR_S)
    return result[["edge_id", "interval", "begin_s", "end_s", "flow", "flow_vph"]]


def geh_share_by_interval(
    simulated: pd.DataFrame,
    observed: pd.DataFrame,
    *,
    intervals_s: Sequence[tuple[float, float]],
    threshold: float = GEH_THRESHOLD,
    period_s: float = HOUR_S,
) -> pd.DataFrame:
    """Return, per interval, the share of link-hours with GEH below ``threshold``.

    ``simulated`` and ``observed`` are ``edge_id``, ``hour``, ``flow`` tables (hourly
    flows, veh/h); link-hours are matched on (edge, hour) and one that only one side
    lists has flow 0 on the other. The last row, ``interval`` = −1, pools the given
    intervals.

    Returns
    -------
    pandas.DataFrame
        ``interval``, ``begin_s``, ``end_s``, ``geh_share``, ``n`` (link-hours) and
        ``geh_median``.
    """
    keys = ["edge_id", "hour"]
    both = (simulated[keys + ["flow"]].astype({"edge_id": str})
            .merge(observed[keys + ["flow"]].astype({"edge_id": str}), on=keys, how="outer",
                   suffixes=("_sim", "_obs")).fillna({"flow_sim": 0.0, "flow_obs": 0.0}))
    both["interval"] = interval_of(both["hour"].to_numpy(dtype=float) * period_s, intervals_s)
    both = both[both["interval"] >= 0]
    both["geh"] = geh(both["flow_sim"].to_numpy(), both["flow_obs"].to_numpy())
    rows = []
    for k, (begin_s, end_s) in enumerate(intervals_s):
        values = both.loc[both["interval"] == k, "geh"].to_numpy()
        rows.append(_geh_row(k, begin_s, end_s, values, threshold))
    rows.append(_geh_row(-1, intervals_s[0][0], intervals_s[-1][1], both["geh"].to_numpy(), threshold))
    return pd.DataFrame(rows)


def _geh_row(k: int, begin_s: float, end_s: float, values: np.ndarray, threshold: float) -> dict[str, Any]:
    return {
        "interval": k, "begin_s": float(begin_s), "end_s": float(end_s),
        "geh_share": float((values < threshold).mean()) if values.size else float("nan"),
        "n": int(values.size),
        "geh_median": float(np.median(values)) if values.size else float("nan"),
    }


def flow_errors(simulated: ArrayLike, observed: ArrayLike) -> dict[str, float]:
    """Return how far flows are from observed ones: ``rmse``, ``mae``, ``r2``, ``mean_observed``, ``n``.

    ``r2`` is the coefficient of determination of the simulated flows as predictions
    of the observed ones, ``1 − Σ(m − c)² / Σ(c − c̄)²`` (the fit to the identity line,
    not the squared correlation); it can be negative.
    """
    m, c = _flows(simulated, "simulated").ravel(), _flows(observed, "observed").ravel()
    if m.shape != c.shape:
        msg = f"simulated and observed flows differ in length ({m.size} and {c.size})."
        raise InputError(msg)
    if not m.size:
        return {"rmse": float("nan"), "mae": float("nan"), "r2": float("nan"),
                "mean_observed": float("nan"), "n": 0}
    residual = m - c
    spread = float(((c - c.mean()) ** 2).sum())
    return {
        "rmse": float(np.sqrt(np.mean(residual**2))),
        "mae": float(np.mean(np.abs(residual))),
        "r2": 1.0 - float((residual**2).sum()) / spread if spread > 0 else float("nan"),
        "mean_observed": float(c.mean()),
        "n": int(m.size),
    }


# --- trips -------------------------------------------------------------------------------

def throughput(result: Any) -> float:
    """Return the share of loaded vehicles that arrived.

    ``result`` is a :class:`calibration.simulation.SimulationResult` (its SUMO summary
    counts the loaded vehicles) or a trip table with a boolean ``arrived`` column, one
    row per loaded vehicle. NaN when nothing was loaded.
    """
    if hasattr(result, "summary") and hasattr(result, "trips"):
        loaded = float(result.summary.get("loaded", len(result.trips)))
        arrived = float(result.trips["arrived"].sum())
        return arrived / loaded if loaded else float("nan")
    if isinstance(result, pd.DataFrame):
        require_columns(result, ("arrived",), "trips")
        return float(result["arrived"].astype(bool).mean()) if len(result) else float("nan")
    msg = f"throughput takes a SimulationResult or a trip table, got {type(result).__name__}."
    raise InputError(msg)


def trips_per_interval(depart_s: ArrayLike, *, intervals_s: Sequence[tuple[float, float]],
                       n_days: float = 1.0) -> np.ndarray:
    """Return the trips departing in each interval, divided by ``n_days`` (trips per day)."""
    k = interval_of(depart_s, intervals_s)
    return np.bincount(k[k >= 0], minlength=len(intervals_s)).astype(float) / n_days


def travel_time_errors(simulated: ArrayLike | pd.Series, observed: ArrayLike | pd.Series) -> dict[str, float]:
    """Return the errors of simulated trip travel times: ``mse_s2``, ``mape``, ``within15_share``, ``n``.

    Two Series are matched on their index (trip or vehicle id); arrays position by
    position. Pairs where either time is missing (a trip that did not arrive) are left
    out; ``n`` is the number of pairs used. ``mape`` is the mean of ``|s − o| / o`` and
    ``within15_share`` the share with ``|s − o| ≤ 0.15 o``, both over pairs with
    ``o > 0``; ``mse_s2`` the mean of ``(s − o)²`` over all pairs.
    """
    s, o = _paired(simulated, observed)
    keep = np.isfinite(s) & np.isfinite(o)
    s, o = s[keep], o[keep]
    if not s.size:
        return {"mse_s2": float("nan"), "mape": float("nan"), "within15_share": float("nan"), "n": 0}
    positive = o > 0
    relative = np.abs(s[positive] - o[positive]) / o[positive]
    return {
        "mse_s2": float(np.mean((s - o) ** 2)),
        "mape": float(relative.mean()) if relative.size else float("nan"),
        "within15_share": float((relative <= _WITHIN_SHARE + 1e-12).mean()) if relative.size else float("nan"),
        "n": int(s.size),
    }


def travel_time_errors_by_interval(
    simulated: ArrayLike | pd.Series,
    observed: ArrayLike | pd.Series,
    depart_s: ArrayLike | pd.Series,
    *,
    intervals_s: Sequence[tuple[float, float]],
) -> pd.DataFrame:
    """Return :func:`travel_time_errors` per interval of the observed departure ``depart_s``.

    ``depart_s`` is aligned with ``observed`` (the same index for Series). The last
    row, ``interval`` = −1, pools the given intervals.

    Returns
    -------
    pandas.DataFrame
        ``interval``, ``begin_s``, ``end_s``, ``mse_s2``, ``mape``, ``within15_share``, ``n``.
    """
    if isinstance(observed, pd.Series) and isinstance(depart_s, pd.Series):
        depart = depart_s.reindex(observed.index)
    else:
        depart = pd.Series(np.asarray(depart_s, dtype=float))
        if len(depart) != len(np.asarray(observed)):
            msg = f"depart_s has {len(depart)} values for {len(np.asarray(observed))} observed trips."
            raise InputError(msg)
    s, o = _paired(simulated, observed)
    k = interval_of(depart.to_numpy(dtype=float), intervals_s)
    rows = []
    for i, (begin_s, end_s) in enumerate(intervals_s):
        rows.append({"interval": i, "begin_s": float(begin_s), "end_s": float(end_s)}
                    | travel_time_errors(s[k == i], o[k == i]))
    rows.append({"interval": -1, "begin_s": float(intervals_s[0][0]), "end_s": float(intervals_s[-1][1])}
                | travel_time_errors(s[k >= 0], o[k >= 0]))
    return pd.DataFrame(rows)


def _paired(simulated: ArrayLike | pd.Series, observed: ArrayLike | pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Return simulated and observed times aligned with ``observed`` (Series by index)."""
    if isinstance(simulated, pd.Series) and isinstance(observed, pd.Series):
        if simulated.index.duplicated().any():
            msg = "simulated travel times have duplicate ids in their index; give one per trip."
            raise InputError(msg)
        s = pd.to_numeric(simulated.reindex(observed.index), errors="coerce").to_numpy(dtype=float)
        return s, pd.to_numeric(observed, errors="coerce").to_numpy(dtype=float)
    s, o = np.asarray(simulated, dtype=float).ravel(), np.asarray(observed, dtype=float).ravel()
    if s.shape != o.shape:
        msg = f"simulated and observed travel times differ in length ({s.size} and {o.size})."
        raise InputError(msg)
    return s, o
