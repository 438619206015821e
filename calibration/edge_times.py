"""Where the model drives slower or faster than the probes did: each edge's traversal time, probes against model.

The travel-time MSE says how far the calibrated model is from the tagged trips; it does not
say where. A queue the model misses, or one it forms where the probes drove freely, shows
on the edges it covers: every probe day's traversals of an edge in an interval against
one simulated day's. On the jam twin the PM that came out 22 % short was one chain of
edges into one signal, 15-77 s a vehicle slower in the probes on each of five edges and
within a few seconds everywhere else (docs/benchmarks.md, "Where the model's time goes").
`edge_times` reads the probes', `model_edge_times` one SUMO run's, `compare_edge_times`
puts them side by side with the noise of the probes' days.

A traversal runs from leaving the previous edge to leaving this one; a trip's first edge
(its time holds the wait to get on: `calibration.access_waits`) and last (driven only in
part) are left out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from calibration._arrays import interval_of, is_list
from calibration._validate import require_columns
from calibration.network_update import interior_traversals

__all__ = ["compare_edge_times", "edge_times", "model_edge_times"]

COLUMNS = ["edge_id", "interval", "begin_s", "end_s", "traversals", "days", "mean_time_s", "daily_sd_time_s"]
COMPARED = ["scenario", "edge_id", "interval", "begin_s", "end_s", "traversals", "days", "probe_mean_time_s",
            "daily_sd_time_s", "vehicles", "mean_time_s", "difference_s", "noise_s", "difference_h", "off"]


def edge_times(
    trips: pd.DataFrame,
    edge_ids: pd.Index,
    intervals_s: Sequence[tuple[float, float]],
    *,
    min_traversals: int = 20,
) -> pd.DataFrame:
    """Return, per edge and interval, how long the trips' traversals of it took.

    Parameters
    ----------
    trips
        Trips with ``date``, ``edges`` and ``exit_times_s`` (one per edge): every probe
        day's map-matched trips, or one simulated day's (``date`` one value).
    edge_ids
        The network's edge ids.
    intervals_s
        The intervals a traversal is grouped by, by the time it entered the edge.
    min_traversals
        An (edge, interval) with fewer traversals is left out.

    Returns
    -------
    DataFrame
        ``edge_id``, ``interval`` (its index), ``begin_s``, ``end_s``, ``traversals``,
        ``days`` (days with a traversal there), ``mean_time_s`` and ``daily_sd_time_s``
        (the spread of the days' means; 0 with one day), edges by id, intervals in order.
    """
    require_columns(trips, ("date", "edges", "exit_times_s"), "trips",
                    fix="give map-matched trips with their edges' exit times")
    if trips.empty:
        return pd.DataFrame(columns=COLUMNS)
    trip, edge, _, entry_s, duration_s = interior_traversals(trips.reset_index(drop=True), edge_ids)
    frame = pd.DataFrame({"edge_id": np.asarray(edge_ids, dtype=object)[edge],
                          "date": trips["date"].to_numpy()[trip],
                          "interval": interval_of(entry_s, intervals_s), "time_s": duration_s})
    frame = frame[frame["interval"] >= 0]
    daily = frame.groupby(["edge_id", "interval", "date"])["time_s"].mean()
    table = frame.groupby(["edge_id", "interval"]).agg(
        traversals=("time_s", "size"), days=("date", "nunique"), mean_time_s=("time_s", "mean"))
    table["daily_sd_time_s"] = daily.groupby(level=["edge_id", "interval"]).std(ddof=1).fillna(0.0)
    table = table[table["traversals"] >= min_traversals].reset_index()
    bounds = np.asarray(intervals_s, dtype=float).reshape(-1, 2)
    table["begin_s"] = bounds[table["interval"].to_numpy(int), 0]
    table["end_s"] = bounds[table["interval"].to_numpy(int), 1]
    return table[COLUMNS]


def model_edge_times(sim_trips: pd.DataFrame, edge_ids: pd.Index,
                     intervals_s: Sequence[tuple[float, float]]) -> pd.DataFrame:
    """Return `edge_times` of one SUMO run (routes recorded): every vehicle that arrived, one day.

    ``traversals`` are the run's full-scale vehicles; ``days`` and ``daily_sd_time_s`` are
    dropped.
    """
    require_columns(sim_trips, ("edges", "exit_times_s"), "simulated trips",
                    fix="run SUMO with record_routes=True so that every vehicle's edges and exit times are recorded")
    driven = sim_trips[sim_trips["exit_times_s"].map(lambda x: is_list(x) and len(x) > 0)]
    known = set(edge_ids)
    # internal edges (":…") and the like are not the city's: a route with one is read up to nowhere
    driven = driven[driven["edges"].map(lambda route: all(e in known for e in route))]
    ids = driven["vehicle_id"] if "vehicle_id" in driven.columns else pd.Series(range(len(driven)), index=driven.index)
    # a vehicle is named by its id where the trips' checks name a trip
    frame = pd.DataFrame({"trip_id": ids.to_numpy(), "date": 0, "edges": driven["edges"].to_numpy(),
                          "exit_times_s": driven["exit_times_s"].to_numpy()})
    table = edge_times(frame, edge_ids, intervals_s, min_traversals=1)
    return table.drop(columns=["days", "daily_sd_time_s"]).rename(columns={"traversals": "vehicles"})


def compare_edge_times(probes: pd.DataFrame, models: Mapping[str, pd.DataFrame], *,
                       over_s: float = 10.0) -> pd.DataFrame:
    """Return each edge's probe traversal time beside each simulated day's, the largest vehicle-hours off first.

    Parameters
    ----------
    probes
        `edge_times`' table of every probe day.
    models
        Scenario name → its `model_edge_times` table.
    over_s
        A difference is ``off`` when it passes this and twice the standard error of the
        probes' mean over their days (``noise_s``: the days' spread ÷ √days; near capacity
        a queue comes and goes from day to day).

    Returns
    -------
    DataFrame
        ``scenario``, the probes' ``edge_id``, ``interval``, ``begin_s``, ``end_s``,
        ``traversals``, ``days``, ``probe_mean_time_s``, ``daily_sd_time_s``, the model's
        ``vehicles`` and ``mean_time_s`` (NaN where none drove it then), ``difference_s``
        (model − probes: negative where the model is faster), ``noise_s``,
        ``difference_h`` (difference × the model's vehicles, in hours: the time the model
        gains or loses there in the interval) and ``off``. Scenarios in ``models``' order,
        each sorted by ``|difference_h|``.
    """
    left = probes.rename(columns={"mean_time_s": "probe_mean_time_s"})
    days = left["days"].to_numpy(float)
    left = left.assign(noise_s=2.0 * left["daily_sd_time_s"].to_numpy(float) / np.sqrt(np.maximum(days, 1.0)))
    frames = []
    for name, model in models.items():
        merged = left.merge(model[["edge_id", "interval", "vehicles", "mean_time_s"]],
                            on=["edge_id", "interval"], how="left")
        merged["vehicles"] = merged["vehicles"].fillna(0).astype(int)
        merged["difference_s"] = merged["mean_time_s"] - merged["probe_mean_time_s"]
        merged["difference_h"] = merged["difference_s"].fillna(0.0) * merged["vehicles"] / 3600.0
        merged["off"] = merged["difference_s"].abs().fillna(0.0) > np.maximum(over_s, merged["noise_s"])
        merged = merged.assign(scenario=name, size=merged["difference_h"].abs())
        frames.append(merged.sort_values(["size", "edge_id", "interval"], ascending=[False, True, True],
                                         kind="stable"))
    if not frames:
        return pd.DataFrame(columns=COMPARED)
    return pd.concat(frames, ignore_index=True)[COMPARED]
