"""Stage 10: how well a simulated weekday fits what was observed — the paper's Table 1 and more.

A scenario is one SUMO run of a full-scale demand with a set of supply parameters.
:func:`evaluate_scenario` turns the run, the tagged probe trips' observed travel
times, the link counts and the demand's vehicle table into a :class:`ScenarioFit`:

* **throughput** — the share of the demand's full-scale trips that complete by the
  end of the simulated day (the last interval's end plus ``grace_s``), with the
  shares SUMO loaded and inserted beside it;
* **travel time** — over the tagged probe trips that depart in the main intervals
  (all but the first and last) and arrive, every one of them, the trips below cleaning's
  speed rule (the queues) too: MSE (the paper's), RMSE, MAPE and the share within 15% of
  the observed time; a simulated trip runs from its scheduled departure to its arrival, a
  wait to get onto the network included, as a probe's trace does; beside it the MSE under
  the paper's rule (the slow trips left out); ``loss_s2`` is SPSA's L(θ) of the same run
  (unfinished trips charged a flat penalty, see ``calibration.supply.travel_time_loss``);
* **link counts** — GEH of each counted link and window on hourly flows, and the
  share below 5 (practitioners ask for at least 85%);
* **where the error sits** — per edge, the share of the compared trips that drove it and
  their share of the squared travel-time error (:func:`edge_errors`): near capacity most
  of the MSE is a few queues, and an uncounted edge at one of them is where a count
  would tell the calibration most;

each also by time-of-day interval, plus a per-trip table of simulated against
observed route length, travel time and speed for the figures.

No SUMO, no files and no Prefect here: results and tables in, a result object out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from calibration import metrics
from calibration._arrays import interval_by_end
from calibration._errors import InputError
from calibration._validate import require_columns
from calibration.simulation import SimulationResult, trip_time_s
from calibration.supply import travel_time_loss
from calibration.units import HOUR_S

__all__ = [
    "DEFAULT_DESCRIPTIONS",
    "GEH_TARGET_SHARE",
    "PAPER_RULE_SUFFIX",
    "ScenarioFit",
    "comparison_table",
    "edge_errors",
    "metrics_document",
    "evaluate_scenario",
    "interval_label",
    "main_window",
]

GEH_THRESHOLD = metrics.GEH_THRESHOLD
GEH_TARGET_SHARE = 0.85  # the usual acceptance rule: GEH < 5 on at least 85% of counted link-hours

#: What each standard scenario is made of, for the "Network flow" and "Link and node
#: capacity" columns of the paper's Table 1 (names as in ``calibration.baselines``).
DEFAULT_DESCRIPTIONS: dict[str, tuple[str, str]] = {
    "Baseline 1": ("Up-sampling", "Adjusted parameters with higher capacity"),
    "Baseline 2": ("Up-sampling", "Calibrated parameters"),
    "Calibrated": ("Network flow estimation", "Calibrated parameters"),
    "Floor": ("True demand", "True parameters, another seed"),
    "Floor (typical day)": ("True demand of another day", "True parameters, another seed"),
}


PAPER_RULE_SUFFIX = "(paper's rule)"
"""Appended to a scenario's name in the comparison rows that leave the trips below the speed rule out."""


def interval_label(begin_s: float, end_s: float) -> str:
    """Return ``"07:00-10:00"`` for an interval given in seconds since midnight."""

    def hhmm(seconds: float) -> str:
        minutes = int(round(seconds / 60.0))
        return f"{minutes // 60:02d}:{minutes % 60:02d}"

    return f"{hhmm(begin_s)}-{hhmm(end_s)}"


def main_window(intervals_s: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Return the main intervals' span: from the end of the warm-up to the start of the cool-down."""
    if len(intervals_s) < 3:
        msg = (f"need at least three time-of-day intervals (warm-up, main, cool-down); "
               f"got {len(intervals_s)}.")
        raise InputError(msg)
    return float(intervals_s[1][0]), float(intervals_s[-2][1])


@dataclass(frozen=True, eq=False)
class ScenarioFit:
    """How one simulated weekday fits the observations.

    Shares are in [0, 1]; travel times in s, their squared errors in s².

    Attributes
    ----------
    n_trips
        Full-scale trips in the demand (the vehicles of its route file).
    loaded_share, inserted_share
        Shares of them SUMO read, and put on the network.
    throughput
        Share of them that arrived by ``horizon_s``.
    horizon_s
        End of the simulated day for ``throughput`` (last interval end + grace).
    teleports
        SUMO's count of vehicles teleported out of a jam.
    n_tagged
        Tagged probe trips departing in the main intervals.
    n_compared
        Those of them that arrived (the trips the travel-time figures are over).
    mse_s2, rmse_s, mape, within_15pct
        Travel-time fit over the ``n_compared`` trips.
    n_slow
        Those of them below cleaning's speed rule (``slow`` in ``observed``).
    mse_s2_paper_rule
        The MSE over the compared trips without the slow ones (the paper's rule).
    loss_s2
        SPSA's loss L(θ) of this run (unfinished tagged trips charged a lower bound).
    mean_simulated_s, mean_observed_s
        Mean travel times over the ``n_compared`` trips.
    geh_share_below_5
        Share of counted link windows with GEH < 5 (NaN without routes).
    n_count_windows
        Counted link windows compared.
    by_interval
        One row per time-of-day interval with the figures above.
    trips
        One row per tagged probe trip: observed and simulated route length (summed
        edge lengths, ``sumo_route_length_m`` beside it), travel time and speed.
    counts
        One row per counted link window: observed and simulated vehicles, GEH.
    edges
        One row per edge the compared trips drove, the edges whose trips carry most
        of the squared error first (:func:`edge_errors`).
    trip_length_m
        Route length (summed edge lengths) of every full-scale trip that
        arrived, for the length distribution.
    summary
        SUMO's run summary (``SimulationResult.summary``).
    access_waits
        Where its vehicles waited to get on, per access edge and interval
        (:func:`calibration.access_waits.model_access_waits`); empty unless the run was
        given the edge table to read the waits against.
    edge_times
        How long its vehicles took on each edge, per interval
        (:func:`calibration.edge_times.model_edge_times`); empty as ``access_waits``.
    """

    n_trips: int
    loaded_share: float
    inserted_share: float
    throughput: float
    horizon_s: float
    teleports: float
    n_tagged: int
    n_compared: int
    mse_s2: float
    rmse_s: float
    mape: float
    within_15pct: float
    loss_s2: float
    mean_simulated_s: float
    mean_observed_s: float
    geh_share_below_5: float
    n_count_windows: int
    by_interval: pd.DataFrame
    trips: pd.DataFrame
    counts: pd.DataFrame
    trip_length_m: np.ndarray
    edges: pd.DataFrame = field(default_factory=pd.DataFrame)
    summary: Mapping[str, float] = field(default_factory=dict)
    n_slow: int = 0
    mse_s2_paper_rule: float = float("nan")
    access_waits: pd.DataFrame = field(default_factory=pd.DataFrame)
    edge_times: pd.DataFrame = field(default_factory=pd.DataFrame)

    def as_row(self) -> dict[str, float]:
        """Return the scalar figures as one flat row (for tables, logs and artifacts)."""
        return {
            "n_trips": self.n_trips, "loaded_share": self.loaded_share,
            "inserted_share": self.inserted_share, "throughput": self.throughput,
            "teleports": self.teleports, "n_tagged": self.n_tagged, "n_compared": self.n_compared,
            "mse_s2": self.mse_s2, "rmse_s": self.rmse_s, "mape": self.mape,
            "within_15pct": self.within_15pct, "loss_s2": self.loss_s2,
            "mean_simulated_s": self.mean_simulated_s, "mean_observed_s": self.mean_observed_s,
            "geh_share_below_5": self.geh_share_below_5, "n_count_windows": self.n_count_windows,
            "n_slow": self.n_slow, "mse_s2_paper_rule": self.mse_s2_paper_rule,
        }


def evaluate_scenario(
    sim: SimulationResult,
    observed: pd.DataFrame,
    counts: pd.DataFrame,
    vehicles: pd.DataFrame,
    intervals_s: Sequence[tuple[float, float]],
    *,
    edge_length_m: Mapping[str, float] | pd.Series,
    grace_s: float = HOUR_S,
) -> ScenarioFit:
    """Return the fit of one simulated weekday to the observed trips and counts.

    Parameters
    ----------
    sim
        The SUMO run; GEH needs its routes (``run_simulation(record_routes=True)``).
    observed
        ``vehicle_id``, ``depart_s``, ``observed_s`` and optional ``slow`` of the
        tagged probe trips (``calibration.supply.observed_travel_times``).
    counts
        ``edge_id``, ``begin_s``, ``end_s``, ``count`` and optional ``weight``;
        windows of weight 0 are left out.
    vehicles
        The demand's full-scale vehicles: ``vehicle_id``, ``depart_s``, ``edges``
        and optional ``interval`` (else taken from ``depart_s``).
    intervals_s
        The time-of-day intervals ``(begin_s, end_s)``; the first is warm-up,
        the last cool-down.
    edge_length_m
        Edge id → length, for the observed route length of tagged trips.
    grace_s
        How long after the last interval's end a trip may still arrive to count
        as completed.

    Raises
    ------
    InputError
        A table lacks a column, no tagged trip departs in the main intervals, or
        none of them is in the simulation's output.
    """
    require_columns(observed, ("vehicle_id", "depart_s", "observed_s"), "observed")
    require_columns(counts, ("edge_id", "begin_s", "end_s", "count"), "counts")
    require_columns(vehicles, ("vehicle_id", "depart_s", "edges"), "vehicles")
    window_s = main_window(intervals_s)
    horizon_s = float(intervals_s[-1][1]) + grace_s
    n_intervals = len(intervals_s)

    sim_trips = sim.trips.drop_duplicates("vehicle_id").set_index("vehicle_id")
    demand = vehicles[["vehicle_id", "depart_s", "edges"]].copy()
    demand["interval"] = (vehicles["interval"].to_numpy(int) if "interval" in vehicles.columns
                          else interval_by_end(vehicles["depart_s"].to_numpy(float), intervals_s))
    inserted = sim_trips["depart_s"].reindex(demand["vehicle_id"]).notna().to_numpy()
    arrival = sim_trips["arrival_s"].reindex(demand["vehicle_id"]).to_numpy(float)
    demand["inserted"] = inserted
    demand["completed"] = arrival <= horizon_s  # NaN (not arrived) compares False

    routes = demand.set_index("vehicle_id")["edges"]  # each vehicle's observed route, for lengths and edges
    trips = _trip_table(sim_trips, observed, routes, intervals_s, edge_length_m, window_s)
    count_table = _count_table(sim.trips, counts, intervals_s)
    loss = travel_time_loss(sim, observed, window_s=window_s)

    rows = []
    for i, (begin_s, end_s) in enumerate(intervals_s):
        in_demand = demand[demand["interval"] == i]
        in_trips = trips[(trips["interval"] == i) & trips["arrived"]]
        in_counts = count_table[count_table["interval"] == i]
        rows.append({
            "interval": i, "label": interval_label(begin_s, end_s), "begin_s": float(begin_s),
            "end_s": float(end_s), "main": 0 < i < n_intervals - 1,
            "n_trips": len(in_demand), "throughput": _share(in_demand["completed"]),
            "inserted_share": _share(in_demand["inserted"]),
            "n_compared": len(in_trips), **_travel_time_figures(in_trips),
            "geh_share_below_5": _geh_share(in_counts["geh"]),
            "n_count_windows": len(in_counts),
        })
    by_interval = pd.DataFrame(rows)

    compared = trips[trips["in_main"] & trips["arrived"]]
    figures = _travel_time_figures(compared)
    paper_rule = _travel_time_figures(compared[~compared["slow"]])
    summary = dict(sim.summary)
    arrived_lengths = _driven_length_m(sim.trips[sim.trips["arrived"]], pd.Series(edge_length_m, dtype=float))
    return ScenarioFit(
        n_trips=len(demand),
        loaded_share=_ratio(summary.get("loaded", np.nan), len(demand)),
        inserted_share=_share(demand["inserted"]),
        throughput=_share(demand["completed"]),
        horizon_s=horizon_s,
        teleports=float(summary.get("teleports", 0.0)),
        n_tagged=int(trips["in_main"].sum()),
        n_compared=len(compared),
        mse_s2=figures["mse_s2"], rmse_s=float(np.sqrt(figures["mse_s2"])), mape=figures["mape"],
        within_15pct=figures["within_15pct"], loss_s2=loss.mse_s2,
        mean_simulated_s=figures["mean_simulated_s"], mean_observed_s=figures["mean_observed_s"],
        geh_share_below_5=_geh_share(count_table["geh"]),
        n_count_windows=len(count_table),
        by_interval=by_interval, trips=trips.drop(columns=["in_main"]), counts=count_table,
        trip_length_m=arrived_lengths, summary=summary,
        edges=edge_errors(compared, routes, count_table["edge_id"]),
        n_slow=int(compared["slow"].sum()), mse_s2_paper_rule=paper_rule["mse_s2"],
    )


def edge_errors(trips: pd.DataFrame, routes: pd.Series, counted_edges: Sequence[str] = ()) -> pd.DataFrame:
    """Return, per edge, how much of the travel-time error the trips that drove it carry.

    Parameters
    ----------
    trips
        The compared trips: ``vehicle_id``, ``observed_s``, ``simulated_s``.
    routes
        Vehicle id → the edges of its observed route (an edge driven twice counts once).
    counted_edges
        The edges with link counts, flagged in the ``counted`` column.

    Returns
    -------
    pandas.DataFrame
        One row per edge: ``edge_id``, ``n_trips`` (compared trips that drove it),
        ``trip_share`` (of all compared trips), ``error_share`` (their summed squared error
        over all trips'), ``excess_share`` (``error_share − trip_share``: how much more of the
        error than of the trips they carry), ``mse_s2`` and ``mean_error_s`` (simulated −
        observed, negative where the model is too fast) of those trips, and ``counted``.
        Sorted by ``excess_share``, largest first. The shares overlap (a trip drives many
        edges), so they do not sum to one.
    """
    columns = ["edge_id", "n_trips", "trip_share", "error_share", "excess_share", "mse_s2",
               "mean_error_s", "counted"]
    error = trips["simulated_s"].to_numpy(float) - trips["observed_s"].to_numpy(float)
    per_trip = pd.DataFrame({"edge_id": routes.reindex(trips["vehicle_id"].astype(str)).to_numpy(),
                             "error_s": error, "trip": np.arange(len(trips))})
    per_trip = per_trip[np.isfinite(per_trip["error_s"]) & per_trip["edge_id"].map(_is_route)]
    total_sse = float(np.sum(per_trip["error_s"] ** 2))
    if per_trip.empty or total_sse == 0.0:
        return pd.DataFrame({c: pd.Series(dtype=object if c == "edge_id" else float) for c in columns})
    n_total = len(per_trip)
    driven = per_trip.explode("edge_id").drop_duplicates(["trip", "edge_id"])
    driven = driven.assign(squared_s2=driven["error_s"] ** 2)
    table = driven.groupby("edge_id", sort=False).agg(
        n_trips=("trip", "size"), sse=("squared_s2", "sum"), mean_error_s=("error_s", "mean")).reset_index()
    table["edge_id"] = table["edge_id"].astype(str)
    table["trip_share"] = table["n_trips"] / n_total
    table["error_share"] = table["sse"] / total_sse
    table["excess_share"] = table["error_share"] - table["trip_share"]
    table["mse_s2"] = table["sse"] / table["n_trips"]
    table["counted"] = table["edge_id"].isin({str(e) for e in counted_edges})
    table = table.sort_values(["excess_share", "edge_id"], ascending=[False, True], kind="stable")
    return table[columns].reset_index(drop=True)


def _is_route(edges: object) -> bool:
    return isinstance(edges, (list, tuple, np.ndarray)) and len(edges) > 0


def comparison_table(
    fits: Mapping[str, ScenarioFit],
    descriptions: Mapping[str, tuple[str, str]] | None = None,
) -> pd.DataFrame:
    """Return the paper's Table 1 for ``fits`` (one row per scenario), with the extra figures.

    The first five columns are the paper's: scenario, network flow, link and node
    capacity, system throughput (share of full-scale trips completed) and the travel
    time MSE (s²). ``descriptions`` maps a scenario name to its (network flow,
    capacity) text; the standard names take theirs from ``DEFAULT_DESCRIPTIONS``.

    The rows score every tagged trip. Where some were below cleaning's speed rule, rows
    of the paper's rule follow (``<scenario> (paper's rule)``: the slow trips left out;
    only the MSE and the trips compared differ).
    """
    described = {**DEFAULT_DESCRIPTIONS, **(descriptions or {})}
    rows = []
    for name, fit in fits.items():
        flow, capacity = described.get(name, ("", ""))
        rows.append({
            "Scenario": name, "Network flow": flow, "Link and node capacity": capacity,
            "System throughput (trips)": fit.throughput, "MSE (travel time, s²)": fit.mse_s2,
            "Inserted share": fit.inserted_share, "RMSE (s)": fit.rmse_s, "MAPE": fit.mape,
            "Within 15%": fit.within_15pct, "GEH < 5 share": fit.geh_share_below_5,
            "Loss L(θ) (s²)": fit.loss_s2, "Trips compared": fit.n_compared,
            "Full-scale trips": fit.n_trips, "Teleports": fit.teleports,
        })
    if any(fit.n_slow for fit in fits.values()):
        for name, fit in fits.items():
            flow, capacity = described.get(name, ("", ""))
            rows.append({
                "Scenario": f"{name} {PAPER_RULE_SUFFIX}", "Network flow": flow,
                "Link and node capacity": capacity, "System throughput (trips)": fit.throughput,
                "MSE (travel time, s²)": fit.mse_s2_paper_rule, "Trips compared": fit.n_compared - fit.n_slow,
                "Full-scale trips": fit.n_trips,
            })
    return pd.DataFrame(rows)


def metrics_document(fits: Mapping[str, ScenarioFit], **extra: object) -> dict:
    """Return the comparison's figures as plain JSON-able data: per scenario, totals and by interval.

    Shares are in [0, 1]; NaN (e.g. GEH without counts) becomes None. Targets that
    compare two scenarios (``mse_over_floor`` ...) are left to the reader of the file.
    """
    def clean(value: object) -> object:
        if isinstance(value, (float, np.floating)):
            return None if not np.isfinite(value) else float(value)
        if isinstance(value, (np.integer, np.bool_)):
            return value.item()
        return value

    scenarios = {}
    for name, fit in fits.items():
        by_interval = [{key: clean(value) for key, value in row.items()}
                       for row in fit.by_interval.to_dict(orient="records")]
        scenarios[name] = {**{key: clean(value) for key, value in fit.as_row().items()},
                           "by_interval": by_interval}
    return {"scenarios": scenarios, **extra}


# --- the pieces -----------------------------------------------------------------------------
# GEH and the travel-time errors are `calibration.metrics`'; flows are counted here per
# count window (any length), where `metrics.link_hour_flows` counts whole periods.

def _trip_table(
    sim_trips: pd.DataFrame, observed: pd.DataFrame, routes: pd.Series,
    intervals_s: Sequence[tuple[float, float]], edge_length_m: Mapping[str, float] | pd.Series,
    window_s: tuple[float, float],
) -> pd.DataFrame:
    """Return one row per tagged trip: observed against simulated length, time and speed."""
    obs = observed[["vehicle_id", "depart_s", "observed_s"]].assign(
        slow=observed["slow"].astype(bool) if "slow" in observed.columns else False).drop_duplicates("vehicle_id")
    ids = obs["vehicle_id"].astype(str)
    if len(obs) and not (sim_trips.index.get_indexer(ids.to_numpy(object)) >= 0).any():
        msg = ("none of the tagged probe vehicles is in the simulation's output: does the "
               "route file carry them under the ids of the observed table?")
        raise InputError(msg)
    lengths = pd.Series(edge_length_m, dtype=float)
    observed_length = _summed_length_m(routes.reindex(ids), lengths)
    sim = sim_trips.reindex(ids)
    depart = obs["depart_s"].to_numpy(float)
    observed_s = obs["observed_s"].to_numpy(float)
    simulated_s = trip_time_s(sim).to_numpy(float)
    simulated_length = _driven_length_m(sim, lengths)
    arrived = sim["arrived"].eq(True).to_numpy()  # NaN (not in the run) is not arrived
    with np.errstate(divide="ignore", invalid="ignore"):
        table = pd.DataFrame({
            "vehicle_id": ids.to_numpy(),
            "interval": interval_by_end(depart, intervals_s),
            "depart_s": depart,
            "observed_s": observed_s,
            "simulated_s": simulated_s,
            "observed_length_m": observed_length,
            "simulated_length_m": simulated_length,
            "sumo_route_length_m": sim["route_length_m"].to_numpy(float),
            "observed_speed_mps": observed_length / observed_s,
            "simulated_speed_mps": simulated_length / simulated_s,
            "arrived": arrived,
            "slow": obs["slow"].to_numpy(bool),
            "in_main": (depart >= window_s[0]) & (depart < window_s[1]),
        })
    return table


def _driven_length_m(sim_trips: pd.DataFrame, lengths: pd.Series) -> np.ndarray:
    """Return the summed length of the edges each vehicle drove (SUMO's ``routeLength`` without routes).

    Observed trips are measured the same way (their map-matched edges), so the two
    agree for a vehicle that drove its observed route. SUMO's own ``routeLength`` adds
    the lanes inside junctions, which map-matched edge sequences do not have.
    """
    fallback = sim_trips["route_length_m"].to_numpy(float)
    if "edges" not in sim_trips.columns:
        return fallback
    driven = _summed_length_m(sim_trips["edges"], lengths)
    return np.where(np.isnan(driven), fallback, driven)


def _summed_length_m(routes: pd.Series, lengths: pd.Series) -> np.ndarray:
    """Return the summed edge length of each route (NaN for no route or an unknown edge)."""
    values = routes.to_numpy()
    usable = np.array([isinstance(r, (list, tuple, np.ndarray)) and len(r) > 0 for r in values], dtype=bool)
    out = np.full(len(values), np.nan)
    if not usable.any():
        return out
    sizes = np.fromiter((len(r) for r in values[usable]), dtype=np.int64)
    flat = np.concatenate([np.asarray(r, dtype=object) for r in values[usable]])
    by_edge = lengths.to_dict()  # dict lookups beat Index.get_indexer on object arrays here
    edge_length = np.fromiter((by_edge.get(e, np.nan) for e in flat), dtype=float, count=len(flat))
    out[usable] = np.add.reduceat(edge_length, np.cumsum(sizes) - sizes)
    return out


def _travel_time_figures(trips: pd.DataFrame) -> dict[str, float]:
    """Return MSE (s²), MAPE, share within 15% and mean times of arrived tagged trips."""
    errors = metrics.travel_time_errors(trips["simulated_s"].to_numpy(float), trips["observed_s"].to_numpy(float))
    return {
        "mse_s2": errors["mse_s2"], "mape": errors["mape"], "within_15pct": errors["within15_share"],
        "mean_simulated_s": float(trips["simulated_s"].mean()) if len(trips) else float("nan"),
        "mean_observed_s": float(trips["observed_s"].mean()) if len(trips) else float("nan"),
    }


def _edge_entries(sim_trips: pd.DataFrame, edge_ids: set[str]) -> pd.DataFrame:
    """Return ``edge_id``, ``entry_s`` for every entry of a simulated vehicle into ``edge_ids``.

    A vehicle enters its first edge when it departs and each later edge when it leaves
    the one before (SUMO's exit times; −1 for an edge not yet left, whose successors
    the vehicle has not entered).
    """
    routed = sim_trips[sim_trips["depart_s"].notna()]
    edges, exits = routed["edges"].to_numpy(), routed["exit_times_s"].to_numpy()
    usable = np.array([isinstance(e, (list, tuple, np.ndarray)) and isinstance(x, (list, tuple, np.ndarray))
                       and len(e) > 0 and len(x) == len(e) for e, x in zip(edges, exits, strict=True)], dtype=bool)
    if not usable.any():
        return pd.DataFrame({"edge_id": pd.Series(dtype=object), "entry_s": pd.Series(dtype=float)})
    sizes = np.fromiter((len(e) for e in edges[usable]), dtype=np.int64)
    flat_edges = np.concatenate([np.asarray(e, dtype=object) for e in edges[usable]])
    flat_exits = np.concatenate([np.asarray(x, dtype=float) for x in exits[usable]])
    # An edge is entered when the one before it is left, a vehicle's first edge when it departs.
    starts = np.cumsum(sizes) - sizes
    entry = np.empty_like(flat_exits)
    entry[1:] = flat_exits[:-1]
    entry[starts] = routed["depart_s"].to_numpy(float)[usable]
    # an edge is reached only if every edge before it on the route was left
    not_left = np.where(flat_exits < 0, 1, 0)
    left_before = np.cumsum(not_left) - not_left
    blocked = left_before - np.repeat(left_before[starts], sizes) > 0
    counted = np.fromiter((e in edge_ids for e in flat_edges), dtype=bool, count=len(flat_edges))
    keep = ~blocked & (entry >= 0) & counted
    return pd.DataFrame({"edge_id": flat_edges[keep], "entry_s": entry[keep]})


def _count_table(sim_trips: pd.DataFrame, counts: pd.DataFrame,
                 intervals_s: Sequence[tuple[float, float]]) -> pd.DataFrame:
    """Return one row per counted link window: observed and simulated vehicles, hourly flows, GEH."""
    counts = counts.copy()
    if "weight" in counts.columns:
        counts = counts[counts["weight"] > 0]
    counts = counts.reset_index(drop=True)
    duration_h = (counts["end_s"] - counts["begin_s"]).to_numpy(float) / HOUR_S
    table = pd.DataFrame({
        "edge_id": counts["edge_id"].astype(str).to_numpy(),
        "begin_s": counts["begin_s"].to_numpy(float),
        "end_s": counts["end_s"].to_numpy(float),
        "interval": interval_by_end(counts["begin_s"].to_numpy(float), intervals_s),
        "observed": counts["count"].to_numpy(float),
    })
    if "edges" not in sim_trips.columns or "exit_times_s" not in sim_trips.columns:
        table["simulated"] = np.nan  # the run kept no routes: GEH cannot be computed
    else:
        entries = _edge_entries(sim_trips, set(table["edge_id"]))
        simulated = np.zeros(len(table))
        for edge, group in table.groupby("edge_id"):
            times = np.sort(entries.loc[entries["edge_id"] == edge, "entry_s"].to_numpy())
            lo = np.searchsorted(times, group["begin_s"].to_numpy(), side="left")
            hi = np.searchsorted(times, group["end_s"].to_numpy(), side="left")
            simulated[group.index.to_numpy()] = hi - lo
        table["simulated"] = simulated
    # GEH is defined on hourly flows: windows of other lengths are scaled to veh/h first.
    table["observed_vph"] = table["observed"] / duration_h
    table["simulated_vph"] = table["simulated"] / duration_h
    known = table["simulated"].notna().to_numpy()
    geh = np.full(len(table), np.nan)
    geh[known] = metrics.geh(table.loc[known, "simulated_vph"].to_numpy(), table.loc[known, "observed_vph"].to_numpy())
    table["geh"] = geh
    return table


def _share(flags: pd.Series | np.ndarray) -> float:
    values = np.asarray(flags, dtype=bool)
    return float(values.mean()) if values.size else float("nan")


def _geh_share(geh: pd.Series) -> float:
    """Return the share of GEH values below 5 (NaN when there are none, e.g. no routes kept)."""
    values = geh.dropna().to_numpy(float)
    return float(np.mean(values < GEH_THRESHOLD)) if values.size else float("nan")


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator) / denominator if denominator else float("nan")

