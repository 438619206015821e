"""Where the probes waited to get onto the network, read from every probe day's trips.

A probe trip starts when its car is ready to leave, as a GPS trace records it, so the time
from ``depart_s`` to leaving the first edge is the wait to get on plus the drive along that
edge. Near capacity an access edge queues on some days and not on others: on the jam
twin, one access edge's cars waited 74-88 s on two days and 290-590 s on eight, and its
50-80 probes a day showed 76-78 s and 300-660 s on the same days (docs/benchmarks.md, "One
access queue and the probes' sample"). This table says where and how often, for the
modeller and for a model that has to form those queues.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from calibration._arrays import interval_of
from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.network_update import time_at_limit_s

__all__ = ["access_waits"]

COLUMNS = ["edge_id", "interval", "begin_s", "end_s", "probes", "days", "mean_wait_s", "p90_wait_s",
           "days_over", "probe_wait_h"]


def access_waits(
    probe_trips: pd.DataFrame,
    edges: pd.DataFrame,
    intervals_s: Sequence[tuple[float, float]],
    *,
    min_probes: int = 20,
    over_s: float = 60.0,
) -> pd.DataFrame:
    """Return, per access edge and interval, how long the probes departing there waited to get on.

    Parameters
    ----------
    probe_trips
        Every probe day's trips: ``date``, ``depart_s`` (the car ready to leave),
        ``edges`` and ``exit_times_s`` (one per edge).
    edges
        The network's edge table (``calibration.network.read_network``): ``length_m``,
        ``speed_limit_mps`` by edge id, for each first edge's time at its limit.
    intervals_s
        The intervals to group the departures by.
    min_probes
        An (edge, interval) with fewer probe departures is left out.
    over_s
        A day counts in ``days_over`` when its probes' mean wait there exceeded this.

    Returns
    -------
    DataFrame
        ``edge_id``, ``interval`` (its index), ``begin_s``, ``end_s``, ``probes``, ``days``
        (probe days with a departure there), ``mean_wait_s`` and ``p90_wait_s`` (each trip's
        first-edge time less the edge's free-flow time, at least 0), ``days_over`` and
        ``probe_wait_h`` (the probes' waiting hours over all days), the longest total first.
    """
    require_columns(probe_trips, ("date", "depart_s", "edges", "exit_times_s"), "probe trips",
                    fix="give every probe day's map-matched trips, with their edges' exit times")
    if probe_trips.empty:
        return pd.DataFrame(columns=COLUMNS)
    first_edge = probe_trips["edges"].map(lambda e: e[0] if len(e) else None)
    first_exit = probe_trips["exit_times_s"].map(lambda x: float(x[0]) if len(x) else np.nan)
    free_flow_s = pd.Series(time_at_limit_s(edges), index=edges.index)
    unknown = sorted(set(first_edge.dropna()) - set(free_flow_s.index))
    if unknown:
        msg = (f"{len(unknown)} first edge(s) of the probe trips are not in the network "
               f"(e.g. {unknown[:3]}): the trips and the network do not belong together.")
        raise InputError(msg)
    depart_s = probe_trips["depart_s"].to_numpy(float)
    wait_s = np.maximum(first_exit.to_numpy(float) - depart_s - free_flow_s.reindex(first_edge).to_numpy(float), 0.0)
    frame = pd.DataFrame({"edge_id": first_edge.to_numpy(), "date": probe_trips["date"].to_numpy(),
                          "depart_s": depart_s, "wait_s": wait_s})
    frame = frame[frame["edge_id"].notna() & np.isfinite(frame["wait_s"])]
    bounds = np.asarray(intervals_s, dtype=float)
    frame = frame.assign(interval=interval_of(frame["depart_s"].to_numpy(float), intervals_s))
    frame = frame[frame["interval"] >= 0]
    daily = frame.groupby(["edge_id", "interval", "date"])["wait_s"].mean()
    table = frame.groupby(["edge_id", "interval"]).agg(
        probes=("wait_s", "size"), days=("date", "nunique"), mean_wait_s=("wait_s", "mean"),
        p90_wait_s=("wait_s", lambda w: float(np.quantile(w, 0.9))), probe_wait_h=("wait_s", "sum"))
    table["days_over"] = daily.gt(over_s).groupby(level=["edge_id", "interval"]).sum()
    table["probe_wait_h"] /= 3600.0
    table = table[table["probes"] >= min_probes].reset_index()
    table["begin_s"] = bounds[table["interval"].to_numpy(int), 0] if len(table) else []
    table["end_s"] = bounds[table["interval"].to_numpy(int), 1] if len(table) else []
    table = table.sort_values(["probe_wait_h", "edge_id"], ascending=[False, True], kind="stable")
    return table[COLUMNS].reset_index(drop=True)
