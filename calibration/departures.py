"""Departure profile within an interval, read from the counts' time windows (stage 8).

The QP fixes each path's vehicles per time-of-day interval; their departure times then
follow the path's probes. Within a 3- or 4-hour interval the probes' profile carries the
sampling noise of a few hundred trips per link and hour: on the demo twin the probes put
3-7 % of a peak hour's traffic into its shoulders, and a bottleneck that runs at capacity
for one hour then hardly queues (the AM peak's mean travel time 7 % short at the true
parameters, though the interval's trips were right).

Counts usually come in windows shorter than the interval (hourly on the twin). On a
counted link the count of each window against the probes that entered the link in it
says how far the probes under- or over-represent that window; a probe's departure is
weighted by that factor (the geometric mean over the counted links it used), so the
vehicles drawn from it follow the counts' profile on the counted links and, along their
paths, on the links beyond. Interval totals and path flows stay the QP's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from calibration._arrays import flat_values, interval_of, route_codes
from calibration._errors import InputError
from calibration._validate import require_columns

__all__ = ["count_profile_factors", "counts_by_departure", "window_factors"]


def window_factors(
    trips: pd.DataFrame,
    counts: pd.DataFrame,
    intervals_s: Sequence[tuple[float, float]],
    *,
    min_probe_entries: int = 20,
    max_factor: float = 2.0,
) -> pd.DataFrame:
    """Return, per counted link and count window, how under-represented the probes are in it.

    Parameters
    ----------
    trips : probe trips with ``depart_s``, ``edges`` and ``exit_times_s``.
    counts : ``edge_id``, ``begin_s``, ``end_s``, ``count``; windows that lie inside one
        interval are used, the others (a window across an interval boundary or one
        covering its whole interval) carry no profile within an interval.
    min_probe_entries : a link's probe entries an interval needs before its profile is read.
    max_factor : factors are clipped to ``[1 / max_factor, max_factor]``.

    Returns
    -------
    DataFrame
        ``edge_id``, ``interval``, ``begin_s``, ``end_s``, ``count_share`` (the window's
        share of the link's counts in the interval), ``probe_share`` (its share of the
        probes' entries) and ``factor`` = count_share ÷ probe_share (clipped).
    """
    if not max_factor >= 1:
        msg = f"`max_factor` must be at least 1, got {max_factor!r}."
        raise InputError(msg)
    columns = ["edge_id", "interval", "begin_s", "end_s", "count_share", "probe_share", "factor"]
    windows = _windows_inside_intervals(counts, intervals_s)
    if windows.empty:
        return pd.DataFrame(columns=columns)
    entries = _entries(trips, set(windows["edge_id"]))
    window = _window_of(entries, windows)
    windows["probes"] = np.bincount(window[window >= 0], minlength=len(windows))

    by_link = windows.groupby(["edge_id", "interval"])
    windows["n_windows"] = by_link["count"].transform("size")
    windows["link_probes"] = by_link["probes"].transform("sum")
    windows["link_count"] = by_link["count"].transform("sum")
    windows = windows[(windows["n_windows"] > 1) & (windows["link_probes"] >= min_probe_entries)
                      & (windows["link_count"] > 0)].copy()
    windows["count_share"] = windows["count"] / windows["link_count"]
    windows["probe_share"] = windows["probes"] / windows["link_probes"]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = windows["count_share"] / windows["probe_share"]
    # A window no probe entered has nothing to weight; it keeps factor 1.
    windows["factor"] = np.where(windows["probes"] > 0, np.clip(ratio, 1 / max_factor, max_factor), 1.0)
    return windows[columns].reset_index(drop=True)


def count_profile_factors(trips: pd.DataFrame, factors: pd.DataFrame) -> np.ndarray:
    """Return, per trip, the geometric mean of the window factors of its counted-link entries (1 if none)."""
    out = np.ones(len(trips))
    if factors.empty or trips.empty:
        return out
    entries = _entries(trips, set(factors["edge_id"]))
    if entries.empty:
        return out
    window = _window_of(entries, factors)
    used = window >= 0
    trip = entries["trip"].to_numpy()[used]
    total = np.bincount(trip, weights=np.log(factors["factor"].to_numpy(float))[window[used]], minlength=len(trips))
    n = np.bincount(trip, minlength=len(trips))
    return np.where(n > 0, np.exp(total / np.maximum(n, 1)), 1.0)


def counts_by_departure(
    trips: pd.DataFrame,
    counts: pd.DataFrame,
    intervals_s: Sequence[tuple[float, float]],
    *,
    min_probe_entries: int = 20,
    max_factor: float = 2.0,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Return the counts re-timed from when vehicles entered a link to when they departed.

    The flow program places a path's vehicles in the interval of their departure, while a
    count places them in the interval they entered the link. Where vehicles queue, the two
    part: on the demo twin one counted access edge held insertion queues of up to half an
    hour, its AM count was 6 % below the AM departures that used it (the queue's discharge
    ran into the midday), and the program, which can move flow between OD pairs at no cost,
    took the 6 % off the very paths that formed the queue. Per counted link and interval the
    probes tell both sides: ``factor`` = (probes departing in the interval that use the link)
    ÷ (probes entering it in the interval), and each count window inside the interval is
    multiplied by it (clipped to ``[1 / max_factor, max_factor]``; 1 where either side has
    fewer than ``min_probe_entries`` probes or a window spans intervals).

    Returns
    -------
    The counts with ``count`` re-timed (the other columns as given), and a table
    ``edge_id``, ``interval``, ``departing``, ``entering``, ``factor``.
    """
    if not max_factor >= 1:
        msg = f"`max_factor` must be at least 1, got {max_factor!r}."
        raise InputError(msg)
    columns = ["edge_id", "interval", "departing", "entering", "factor"]
    out = counts.copy()
    if counts.empty or trips.empty:
        return out, pd.DataFrame(columns=columns)
    entries = _entries(trips, set(counts["edge_id"].astype(str)))
    depart_s = trips["depart_s"].to_numpy(float)[entries["trip"].to_numpy()]
    frame = pd.DataFrame({"edge_id": entries["edge_id"].to_numpy(),
                          "by_departure": interval_of(depart_s, intervals_s),
                          "by_entry": interval_of(entries["entry_s"].to_numpy(float), intervals_s)})
    departing = frame[frame["by_departure"] >= 0].groupby(["edge_id", "by_departure"]).size()
    entering = frame[frame["by_entry"] >= 0].groupby(["edge_id", "by_entry"]).size()
    table = pd.concat([departing.rename_axis(["edge_id", "interval"]).rename("departing"),
                       entering.rename_axis(["edge_id", "interval"]).rename("entering")], axis=1).fillna(0)
    table = table.reset_index()
    enough = (table["departing"] >= min_probe_entries) & (table["entering"] >= min_probe_entries)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = table["departing"] / table["entering"]
    table["factor"] = np.where(enough, np.clip(ratio, 1 / max_factor, max_factor), 1.0)
    windows = out[["edge_id", "begin_s", "end_s"]].astype({"edge_id": str})
    # A window is re-timed by its interval's factor when it begins and ends in one interval.
    k_begin = interval_of(windows["begin_s"].to_numpy(float), intervals_s)
    k_end = interval_of(np.nextafter(windows["end_s"].to_numpy(float), -np.inf), intervals_s)
    key = pd.MultiIndex.from_arrays([windows["edge_id"], np.where(k_begin == k_end, k_begin, -1)])
    factor = table.set_index(["edge_id", "interval"])["factor"].reindex(key).fillna(1.0).to_numpy()
    out["count"] = out["count"].to_numpy(float) * factor
    return out, table[columns]


def _windows_inside_intervals(counts: pd.DataFrame, intervals_s: Sequence[tuple[float, float]]) -> pd.DataFrame:
    """Return the count windows that lie inside one interval, with that interval's index."""
    require_columns(counts, ("edge_id", "begin_s", "end_s", "count"), "counts")
    if "weight" in counts.columns:  # a count its user gave no confidence says nothing about the profile
        counts = counts[counts["weight"] > 0]
    windows = counts[["edge_id", "begin_s", "end_s", "count"]].copy()
    windows["interval"] = -1
    for k, (begin_s, end_s) in enumerate(intervals_s):
        inside = (windows["begin_s"] >= begin_s) & (windows["end_s"] <= end_s)
        windows.loc[inside & (windows["interval"] < 0), "interval"] = k
    # Several days' counts of one window (or duplicates) add up.
    windows = windows[windows["interval"] >= 0]
    return (windows.groupby(["edge_id", "interval", "begin_s", "end_s"], as_index=False)["count"].sum()
            .sort_values(["edge_id", "begin_s"], kind="stable").reset_index(drop=True))


def _entries(trips: pd.DataFrame, edges: set) -> pd.DataFrame:
    """Return ``trip`` (row position), ``edge_id``, ``entry_s`` for each entry of a trip onto one of ``edges``."""
    counted = pd.Index(sorted(edges))
    # Codes into the counted links (−1 elsewhere): no Python string per route item.
    codes, offsets = route_codes(trips["edges"], counted)
    at = np.flatnonzero(codes >= 0)  # route positions on a counted link
    trip = np.searchsorted(offsets, at, side="right") - 1
    depart_s = trips["depart_s"].to_numpy(float)[trip]
    if "exit_times_s" in trips.columns:
        exits = np.asarray(flat_values(trips["exit_times_s"]), dtype=float)
        if len(exits) != len(codes):
            msg = "trips need one exit time per edge (`exit_times_s` as long as `edges`)."
            raise InputError(msg)
        # An edge is entered when the one before it is left. The first edge is entered at
        # the insertion, which a trace that starts when the car is ready to leave does not
        # give: a car that waited for room entered it minutes after its departure. Leaving
        # it is the nearest time known (seconds later on an edge with room).
        entry_s = np.where(at == offsets[trip], exits[at], exits[np.maximum(at - 1, 0)])
    else:  # without exit times a trip is placed in a count window by its departure
        entry_s = depart_s
    return pd.DataFrame({"trip": trip.astype(np.int64), "edge_id": counted.to_numpy()[codes[at]],
                         "entry_s": entry_s})


def _window_of(entries: pd.DataFrame, windows: pd.DataFrame) -> np.ndarray:
    """Return, per entry, the position in ``windows`` of the window on its link that holds it (−1 if none).

    A window holds the entries in ``[begin_s, end_s)``; a link's windows do not overlap.
    """
    out = np.full(len(entries), -1, dtype=np.int64)
    at_all = entries["entry_s"].to_numpy(float)
    position = np.arange(len(windows))
    for edge_id, rows in windows.assign(_position=position).groupby("edge_id", sort=False):
        rows = rows.sort_values("begin_s", kind="stable")
        mask = (entries["edge_id"] == edge_id).to_numpy()
        at = at_all[mask]
        begin, end = rows["begin_s"].to_numpy(float), rows["end_s"].to_numpy(float)
        pos = np.searchsorted(begin, at, side="right") - 1
        inside = (pos >= 0) & (at < end[np.maximum(pos, 0)])
        out[np.flatnonzero(mask)[inside]] = rows["_position"].to_numpy()[pos[inside]]
    return out
