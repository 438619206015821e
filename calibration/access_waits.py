"""Where the probes waited to get onto the network, read from every probe day's trips.

A probe trip starts when its car is ready to leave, as a GPS trace records it, so the time
from ``depart_s`` to leaving the first edge is the wait to get on plus the drive along that
edge. Near capacity an access edge queues on some days and not on others: on the jam
twin, one access edge's cars waited 74-88 s on two days and 290-590 s on eight, and its
50-80 probes a day showed 76-78 s and 300-660 s on the same days (docs/benchmarks.md, "One
access queue and the probes' sample"). This table says where and how often, for the
modeller and for a model that has to form those queues: `model_access_waits` reads the same
from one simulated day and `compare_access_waits` puts the two side by side. SPSA's loss
fits them through `access_targets` and `access_wait_error_s2` (``supply.access_wait_weight``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from calibration._arrays import interval_of
from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.network_update import time_at_limit_s

__all__ = ["AccessTarget", "access_targets", "access_wait_error_s2", "access_waits", "compare_access_waits",
           "model_access_waits"]

COLUMNS = ["edge_id", "interval", "begin_s", "end_s", "probes", "days", "mean_wait_s", "p90_wait_s",
           "days_over", "daily_sd_wait_s", "probe_wait_h"]
MODEL_COLUMNS = ["edge_id", "interval", "vehicles", "mean_wait_s", "p90_wait_s", "wait_h"]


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
        first-edge time less the edge's free-flow time, at least 0), ``days_over``,
        ``daily_sd_wait_s`` (the spread of the days' mean waits: near capacity the queue comes
        and goes from day to day) and ``probe_wait_h`` (the probes' waiting hours over all
        days), the longest total first.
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
    table["daily_sd_wait_s"] = daily.groupby(level=["edge_id", "interval"]).std(ddof=1).fillna(0.0)
    table["probe_wait_h"] /= 3600.0
    table = table[table["probes"] >= min_probes].reset_index()
    table["begin_s"] = bounds[table["interval"].to_numpy(int), 0] if len(table) else []
    table["end_s"] = bounds[table["interval"].to_numpy(int), 1] if len(table) else []
    table = table.sort_values(["probe_wait_h", "edge_id"], ascending=[False, True], kind="stable")
    return table[COLUMNS].reset_index(drop=True)


def model_access_waits(sim_trips: pd.DataFrame, edges: pd.DataFrame,
                       intervals_s: Sequence[tuple[float, float]]) -> pd.DataFrame:
    """Return, per access edge and interval, how long one simulated day's vehicles waited to get on.

    The wait is read as `access_waits` reads the probes': from the scheduled departure
    (SUMO's ``depart`` less its ``departDelay``) to leaving the first edge, less that
    edge's time at the limit. Only vehicles that arrived have their exit times recorded;
    one still waiting at the end of the day is not in the table (its trip is a
    throughput loss, reported as such), nor one whose first exit reads −1 (not yet left).

    Parameters
    ----------
    sim_trips
        A SUMO run's trips with routes recorded (``SimulationResult.trips`` of
        ``run_simulation(record_routes=True)``): ``depart_s``, ``depart_delay_s``,
        ``edges``, ``exit_times_s``.
    edges, intervals_s
        As for `access_waits`.

    Returns
    -------
    DataFrame
        ``edge_id``, ``interval``, ``vehicles``, ``mean_wait_s``, ``p90_wait_s``, ``wait_h``,
        the longest total first.
    """
    driven, scheduled_s = _driven_from_schedule(sim_trips)
    frame = pd.DataFrame({"date": 0, "depart_s": scheduled_s,
                          "edges": driven["edges"].to_numpy(), "exit_times_s": driven["exit_times_s"].to_numpy()})
    table = access_waits(frame, edges, intervals_s, min_probes=1)
    return table.rename(columns={"probes": "vehicles", "probe_wait_h": "wait_h"})[MODEL_COLUMNS]


def _driven_from_schedule(sim_trips: pd.DataFrame) -> tuple[pd.DataFrame, np.ndarray]:
    """Return a SUMO run's vehicles that left their first edge and their scheduled departures (depart − delay)."""
    require_columns(sim_trips, ("depart_s", "edges", "exit_times_s"), "simulated trips",
                    fix="run SUMO with record_routes=True so that every vehicle's edges and exit times are recorded")
    # SUMO writes −1 for an edge not yet left: that vehicle's wait is not known
    driven = sim_trips[sim_trips["exit_times_s"].map(
        lambda x: isinstance(x, (list, tuple, np.ndarray)) and len(x) > 0 and float(x[0]) >= 0)]
    delay_s = (driven["depart_delay_s"].fillna(0.0).to_numpy(float) if "depart_delay_s" in driven.columns
               else np.zeros(len(driven)))
    return driven, driven["depart_s"].to_numpy(float) - delay_s


def compare_access_waits(probes: pd.DataFrame, models: Mapping[str, pd.DataFrame], *,
                         over_s: float = 60.0) -> pd.DataFrame:
    """Return the probes' waits to get on beside each simulated day's, one row per scenario, edge and interval.

    Parameters
    ----------
    probes
        `access_waits`' table (every probe day).
    models
        Scenario name → its `model_access_waits` table.
    over_s
        A wait above it is a queue: the probes queued there on ``days_over`` of ``days``
        days; the model ``queues`` when its mean wait passes it.

    Returns
    -------
    DataFrame
        ``scenario``, the probes' ``edge_id``, ``interval``, ``begin_s``, ``end_s``, ``probes``,
        ``days``, ``days_over``, ``probe_mean_wait_s``, ``probe_p90_wait_s``,
        ``daily_sd_wait_s``, then the scenario's ``vehicles``, ``mean_wait_s``, ``p90_wait_s``
        (NaN where none of its vehicles departed there; ``se_wait_s`` too where its table has
        it), and ``probes_queued`` (over ``over_s`` on most probe days)
        and ``model_queued``; scenarios in ``models``' order, each in the probes' order.
    """
    left = probes.rename(columns={"mean_wait_s": "probe_mean_wait_s", "p90_wait_s": "probe_p90_wait_s"})
    if "daily_sd_wait_s" not in left.columns:
        left = left.assign(daily_sd_wait_s=np.nan)
    left = left[["edge_id", "interval", "begin_s", "end_s", "probes", "days", "days_over",
                 "probe_mean_wait_s", "probe_p90_wait_s", "daily_sd_wait_s"]]
    frames = []
    for name, model in models.items():
        # several runs' mean (calibration.access_demand.mean_waits) carries its standard error
        extra = ["se_wait_s"] if "se_wait_s" in model.columns else []
        merged = left.merge(model[["edge_id", "interval", "vehicles", "mean_wait_s", "p90_wait_s", *extra]],
                            on=["edge_id", "interval"], how="left")
        merged["vehicles"] = merged["vehicles"].fillna(0).astype(int)
        frames.append(merged.assign(scenario=name))
    if not frames:
        return pd.DataFrame(columns=["scenario", *left.columns, "vehicles", "mean_wait_s", "p90_wait_s",
                                     "probes_queued", "model_queued"])
    table = pd.concat(frames, ignore_index=True)
    table["probes_queued"] = table["days_over"] > table["days"] / 2
    table["model_queued"] = table["mean_wait_s"].fillna(0.0) > over_s
    return table[["scenario", *[c for c in table.columns if c != "scenario"]]]


@dataclass(frozen=True)
class AccessTarget:
    """Every probe day's mean wait to get on at one access edge in one interval: what SPSA's access term fits.

    Attributes
    ----------
    edge_id
        The access edge (the trips' first edge).
    begin_s, end_s
        The interval of the scheduled departures, in seconds since midnight.
    probes
        How many probe departures over every probe day stand behind ``mean_wait_s``: the
        target's weight.
    mean_wait_s
        Their mean wait (`access_waits`' ``mean_wait_s``).
    free_flow_s
        The edge's time at its limit, which a wait leaves out.
    daily_sd_wait_s, days
        The spread of the probe days' mean waits there and how many days had a departure
        (`access_waits`' columns): how far one simulated day's wait may fall from
        ``mean_wait_s`` with the model right.
    """

    edge_id: str
    begin_s: float
    end_s: float
    probes: int
    mean_wait_s: float
    free_flow_s: float
    daily_sd_wait_s: float = 0.0
    days: int = 1

    def weight(self, spread_s: float | None = None) -> float:
        """Return the target's weight in `access_wait_error_s2`: its probes, discounted for a queue that comes and goes.

        One simulated day's mean wait differs from the probe days' mean by the day-to-day
        spread s (and the days' mean by s/√days): sd² = s² (1 + 1/days). With ``spread_s``
        σ₀, a target whose sd exceeds it counts as (σ₀/sd)² of its probes; None: its probes.
        """
        if spread_s is None:
            return float(self.probes)
        sd2 = self.daily_sd_wait_s**2 * (1.0 + 1.0 / max(self.days, 1))
        return float(self.probes) * min(1.0, spread_s**2 / sd2) if sd2 > 0 else float(self.probes)


def access_targets(table: pd.DataFrame, edges: pd.DataFrame,
                   window_s: tuple[float, float]) -> tuple[AccessTarget, ...]:
    """Return `access_waits`' rows of the intervals inside ``window_s`` as SPSA's access targets.

    ``edges`` is the network's edge table (``length_m``, ``speed_limit_mps`` by edge id).
    """
    require_columns(table, ("edge_id", "begin_s", "end_s", "probes", "days", "mean_wait_s", "daily_sd_wait_s"),
                    "probe access waits",
                    fix="give calibration.access_waits.access_waits' table (supply/access_waits.csv)")
    inside = table[(table["begin_s"] >= window_s[0]) & (table["end_s"] <= window_s[1])]
    free_flow_s = pd.Series(time_at_limit_s(edges), index=edges.index)
    return tuple(AccessTarget(edge_id=str(row.edge_id), begin_s=float(row.begin_s), end_s=float(row.end_s),
                              probes=int(row.probes), mean_wait_s=float(row.mean_wait_s),
                              free_flow_s=float(free_flow_s[row.edge_id]),
                              daily_sd_wait_s=float(row.daily_sd_wait_s), days=int(row.days))
                 for row in inside.itertuples(index=False))


def access_wait_error_s2(sim_trips: pd.DataFrame, targets: Sequence[AccessTarget], *,
                         spread_s: float | None = None) -> tuple[float, int]:
    """Return the weighted mean of (model's − probes' mean wait to get on)² over ``targets``; how many count.

    The model's wait is read as `model_access_waits` reads it, from one simulated day: a
    vehicle departing (scheduled) at the target's edge in its interval that arrived, its
    first-edge exit less its scheduled departure less the edge's free-flow time, at least
    0 (one that has not left its first edge is not counted). A target where no such vehicle
    departed is left out (a demand question, not one of supply); weighted by the probes
    behind it, one queue the probes saw on every day weighs what its trips do. 0 and 0
    when none counts.

    With ``spread_s`` σ₀ a target whose days' mean waits spread by more than σ₀ weighs less
    (`AccessTarget.weight`): on demo draw 4 one queue's days spread by 140 s, and the truth
    on another day missed its mean by 141 s (PM) and 124 s (AM), so one simulated day's
    wait there is mostly that day's luck.
    """
    driven, scheduled_s = _driven_from_schedule(sim_trips)
    if not targets:
        return 0.0, 0
    first_edge = driven["edges"].map(lambda e: e[0]).to_numpy()
    first_exit_s = driven["exit_times_s"].map(lambda x: float(x[0])).to_numpy(float)
    by_edge = {edge: np.flatnonzero(first_edge == edge) for edge in {t.edge_id for t in targets}}
    squared, weights = [], []
    for target in targets:
        rows = by_edge[target.edge_id]
        rows = rows[(scheduled_s[rows] >= target.begin_s) & (scheduled_s[rows] < target.end_s)]
        if not rows.size:
            continue
        wait_s = np.maximum(first_exit_s[rows] - scheduled_s[rows] - target.free_flow_s, 0.0)
        squared.append((float(wait_s.mean()) - target.mean_wait_s) ** 2)
        weights.append(target.weight(spread_s))
    if not weights:
        return 0.0, 0
    return float(np.average(squared, weights=weights)), len(weights)
