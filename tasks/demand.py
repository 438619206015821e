"""Tasks of the demand side (stages 1-8): cached computations, and uncached writers of their outputs.

Writers are not cached on purpose: they are cheap, and a re-run (or a run into a new
output folder) must find its files even when every computation came from the cache.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task

from calibration import (
    assignment,
    cleaning,
    demand,
    departures,
    flow_estimation,
    io,
    junction_delay,
    network_update,
    paths,
    rounding,
    zoning,
)
from calibration.config import (
    CleaningConfig,
    DeparturesConfig,
    FlowConfig,
    NetworkUpdateConfig,
    PathsConfig,
    ZoningConfig,
)
from calibration.network import Network, fill_trip_end_points, write_speed_patched_network
from tasks.caching import COMPACT_PICKLE, CONTENT_INPUTS
from tasks.writing import writer


# Compact results: the kept trips are the whole trip table again (see COMPACT_PICKLE).
@task(cache_policy=CONTENT_INPUTS, persist_result=True, result_serializer=COMPACT_PICKLE)
def clean_trips(trips: pd.DataFrame, network: Network, config: CleaningConfig) -> cleaning.CleaningResult:
    """Return the trips kept and those dropped (too slow, too fast, disconnected)."""
    result = cleaning.clean_trips(trips, network.edges, network.successors,
                                  min_speed_mph=config.min_speed_mph, max_speed_mph=config.max_speed_mph)
    implausible = ", ".join(f"{n} {reason}" for reason, n in result.summary().items()
                            if n and reason in cleaning.IMPLAUSIBLE_REASONS) or "none"
    n_slow = len(result.slow) if result.slow is not None else 0
    if not config.slow_trips_in_demand:
        use = "dropped everywhere (the paper's rule)"
    elif config.score_slow_trips:
        use = "kept as congestion: demand and scored"
    else:
        use = "kept as demand, out of SPSA's loss (the paper's rule)"
    get_run_logger().info("cleaning: %d of %d trips dropped as physically implausible (%s); %d below %g mph %s",
                          result.n_implausible, len(trips), implausible, n_slow, config.min_speed_mph, use)
    return result


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def effective_penetration_rates(cleaned: cleaning.CleaningResult, intervals_s: list[tuple[float, float]],
                                rates: list[float]) -> list[float]:
    """Return the penetration rate of the kept trips per interval (the dropped ones were trips too)."""
    effective = cleaned.effective_penetration_rates(intervals_s, rates)
    get_run_logger().info("penetration rate of the kept trips by interval: %s",
                          ", ".join(f"{r:.4f}" for r in effective))
    return effective.tolist()


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def update_speed_limits(trips: pd.DataFrame, network: Network,
                        config: NetworkUpdateConfig) -> network_update.SpeedUpdate:
    """Return each covered edge's new limit: the percentile of its off-peak probe speeds."""
    update = network_update.free_flow_speed_limits(
        trips, network.edges, percentile=config.percentile, min_observations=config.min_observations,
        relative=config.relative, tolerance=config.tolerance)
    typical = ", ".join(f"{kind} {r:.2f}" if np.isfinite(r) else f"{kind} too few covered to read (kept)"
                        for kind, r in update.typical_ratios.items())
    logger = get_run_logger()
    logger.info("speed limits: %d of %d edges updated (typical free-flow speed ÷ limit: %s)",
                int(update.speeds["updated"].sum()), len(update.speeds), typical)
    delay = junction_delay.minor_link_delay(trips, network.edges, network.minor_turns,
                                            min_observations=config.min_observations)
    if np.isfinite(delay.penalty_s):
        logger.info("minor links: the probes' off-peak traversals show %.2f s per turn without priority "
                    "(%d edges read that are left by such a turn, %d by a major one)",
                    delay.penalty_s, delay.n_minor, delay.n_major)
    else:
        logger.info("minor links: too few edges with %d off-peak probe traversals to read their delay "
                    "(%d left by a turn without priority, %d by a major one)", config.min_observations,
                    delay.n_minor, delay.n_major)
    signals = junction_delay.signal_delay(trips, network.edges, network.signal_red_wait_s, delay,
                                          min_observations=config.min_observations)
    if np.isfinite(signals.penalty):
        logger.info("signals: the probes' off-peak crossings take %.2f × the mean wait for the red (meso's signal "
                    "penalty; %d signalised turns read)", signals.penalty, len(signals.groups))
    else:
        logger.info("signals: too few signalised turns with %d off-peak probe traversals to read the signal "
                    "penalty (%d read)", config.min_observations, len(signals.groups))
    return dataclasses.replace(update, minor_delay=delay, signal_delay=signals)


@writer()
def write_network_outputs(net_file: Path, update: network_update.SpeedUpdate, out_dir: Path,
                          enabled: bool = True) -> Path:
    """Write the speed-patched network and the table of speed changes; return the network to simulate."""
    io.write_table(out_dir / "speed_limits.parquet", update.speeds)
    if update.minor_delay is not None:
        io.write_table(out_dir / "minor_link_delay.parquet", update.minor_delay.groups)
    if update.signal_delay is not None:
        io.write_table(out_dir / "signal_delay.parquet", update.signal_delay.groups)
    if not enabled:
        return Path(net_file)
    return write_speed_patched_network(net_file, update.new_speed_mps, out_dir / "network.patched.net.xml")


@dataclass(frozen=True)
class Zones:
    """The fitted zoning: edge → zone, trip → OD zones, the BIC curve, polygons."""

    edge_zone: pd.Series
    trip_zones: pd.DataFrame
    n_zones: int
    bic: dict
    polygons: object  # geopandas.GeoDataFrame


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def fit_zones(trips: pd.DataFrame, network: Network, config: ZoningConfig, seed: int) -> Zones:
    """Return Gaussian-mixture zones over the trips' origins and destinations."""
    trips = fill_trip_end_points(trips, network)
    points = np.concatenate([trips[["origin_lon", "origin_lat"]].to_numpy(float),
                             trips[["destination_lon", "destination_lat"]].to_numpy(float)])
    model = zoning.ZoneModel(config.n_zones, n_zones_range=(config.n_zones_min, config.n_zones_max),
                             random_state=seed).fit(points)
    edge_zone = zoning.assign_edge_zones(network.edges, trips, model)
    polygons = zoning.zone_polygons(network.edges, edge_zone)
    get_run_logger().info("zones: %d (chosen %s)", model.n_zones_,
                          "by BIC" if config.n_zones is None else "by configuration")
    return Zones(edge_zone, zoning.trip_zones(trips, edge_zone), int(model.n_zones_),
                 {int(k): float(v) for k, v in model.bic_.items()}, polygons)


@writer()
def write_zones(zones: Zones, out_dir: Path) -> dict[str, Path]:
    """Write the zones for SUMO (TAZ file) and for QGIS (GeoParquet and GeoJSON polygons)."""
    return {
        "taz": io.write_taz_file(zones.edge_zone, out_dir / "zones.taz.xml"),
        "geoparquet": io.write_zone_polygons(zones.polygons, out_dir / "zones.parquet"),
        "geojson": io.write_zone_polygons(zones.polygons, out_dir / "zones.geojson"),
        "edges": io.write_table(out_dir / "edge_zones.parquet", zones.edge_zone.reset_index()),
    }


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def build_path_set(trips: pd.DataFrame, zones: Zones, network: Network, config: PathsConfig) -> paths.PathSet:
    """Return the representative paths per OD pair and each trip's path."""
    with_zones = trips.merge(zones.trip_zones, on="trip_id")
    path_set = paths.build_path_set(with_zones, network.edges["length_m"], linkage=config.linkage,
                                    distance_threshold=config.distance_threshold,
                                    keep_first_edge=config.keep_first_edge)
    get_run_logger().info("path sets: %d OD pairs, %d representative paths from %d trips",
                          len(path_set.od_pairs), len(path_set.paths), len(trips))
    return path_set


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def build_interval_systems(cleaned: cleaning.CleaningResult, path_set: paths.PathSet, counts: pd.DataFrame,
                           network: Network, intervals_s: list[tuple[float, float]],
                           penetration_rates: list[float], config: FlowConfig) -> list[assignment.IntervalSystem]:
    """Return G, Φ, Ω, x̃, z̃, W, α, β, C for every time-of-day interval.

    Each trip counts for the trips cleaning dropped in its half hour, without taking them
    into the totals, which the rates already carry (see ``CleaningResult.departure_weights``).
    """
    trips = cleaned.trips
    with_paths = trips.assign(path_id=trips["trip_id"].map(path_set.trip_path),
                              weight=cleaned.departure_weights(intervals_s))
    logger = get_run_logger()
    if config.counts_by_departure and counts is not None and "exit_times_s" in trips.columns:
        counts, factors = departures.counts_by_departure(trips, counts, intervals_s)
        moved = factors[(factors["factor"] - 1.0).abs() > 0.02]
        logger.info("counts re-timed to the departure interval on %d link-intervals (factors %s)", len(moved),
                    ", ".join(f"{r.edge_id} {int(r.interval) + 1}: {r.factor:.3f}" for r in moved.head(6).itertuples())
                    or "none beyond 2 %")
    systems = assignment.build_interval_systems(
        with_paths, path_set.paths, path_set.od_pairs, counts, network.edges,
        penetration_rate=penetration_rates, intervals=intervals_s,
        saturation_flow_vph_per_lane=config.saturation_flow_vph_per_lane)
    for system in systems:
        for note in system.notes:
            logger.warning("%s", note)
    return systems


@task(cache_policy=CONTENT_INPUTS, persist_result=True, task_run_name="estimate-flows-interval-{system.interval}")
def estimate_flows(system: assignment.IntervalSystem, config: FlowConfig) -> flow_estimation.FlowEstimate:
    """Return the interval's OD, path and link flows from the QP (OSQP)."""
    estimate = flow_estimation.estimate_flows(system, gamma=config.gamma, rho=config.rho)
    get_run_logger().info(
        "interval %d: %s in %.2f s, %.0f trips (x̃ = %.0f), %d capacity rows added",
        system.interval + 1, estimate.status, estimate.solve_time_s, estimate.od_flow.sum(),
        system.total_trips, estimate.capacity_rows_added)
    return estimate


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def build_demand(systems: list[assignment.IntervalSystem], estimates: list[flow_estimation.FlowEstimate],
                 path_set: paths.PathSet, cleaned: cleaning.CleaningResult, counts: pd.DataFrame,
                 intervals_s: list[tuple[float, float]], config: DeparturesConfig, seed: int,
                 reference_date: object | None = None) -> demand.Demand:
    """Return the weekday's whole vehicles with departure times, plus the tagged probes of ``reference_date``.

    ``reference_date`` None: the day with the most probe trips.

    Departures follow the probes', each weighted for the trips cleaning dropped in its
    half hour (``CleaningResult.departure_weights``) and, with ``config.follow_counts``,
    for how far the probes under-represent its count window on the counted links it used
    (``calibration.departures``).
    """
    rows = []
    for system, estimate in zip(systems, estimates, strict=True):
        path_od = path_set.paths.set_index("path_id").loc[system.path_ids, "od_id"].to_numpy()
        rounded = rounding.round_path_flows(estimate.path_flow, path_od)
        rows.append(pd.DataFrame({"interval": system.interval, "path_id": system.path_ids,
                                  "vehicles": rounded.vehicles}))
    path_vehicles = pd.concat(rows, ignore_index=True)
    trips = cleaned.trips
    weight = cleaned.departure_weights(intervals_s)
    logger = get_run_logger()
    if config.follow_counts:
        factors = departures.window_factors(trips, counts, intervals_s, min_probe_entries=config.min_probe_entries,
                                            max_factor=config.max_factor)
        per_trip = departures.count_profile_factors(trips, factors)
        weight = weight * per_trip
        moved = per_trip != 1.0
        logger.info("departures: %d count windows on %d links weight %.0f %% of the probe trips "
                    "(5-95 %%: %.2f-%.2f)", len(factors), factors["edge_id"].nunique(),
                    100 * moved.mean() if len(moved) else 0.0,
                    *(np.quantile(per_trip[moved], [0.05, 0.95]) if moved.any() else (1.0, 1.0)))
    with_paths = trips.assign(path_id=trips["trip_id"].map(path_set.trip_path), weight=weight)
    result = demand.build_demand(path_vehicles, path_set.paths, with_paths, intervals_s=intervals_s,
                                 reference_date=reference_date, jitter_s=config.jitter_s, seed=seed)
    logger.info("demand: %d vehicles, %d of them tagged probe trips of %s",
                len(result.vehicles), int(result.vehicles["is_probe"].sum()), result.reference_date)
    return result


@writer()
def write_departure_draws(draws: list[demand.Demand], out_dir: Path) -> dict[str, Path]:
    """Write the weekday's further draws (each another day's probes tagged) as route files ``routes_draw<j>``, j ≥ 1."""
    return {f"routes_draw{j}": demand.write_route_file(d, out_dir / f"demand.draw{j}.rou.xml")
            for j, d in enumerate(draws, start=1)}


@writer()
def write_demand(result: demand.Demand, estimates: list[flow_estimation.FlowEstimate],
                 systems: list[assignment.IntervalSystem], out_dir: Path) -> dict[str, Path]:
    """Write the route file, the vehicle table and the flows per interval."""
    flows = []
    for system, estimate in zip(systems, estimates, strict=True):
        flows.append(pd.DataFrame({"interval": system.interval, "path_id": system.path_ids,
                                   "path_flow": estimate.path_flow}))
    return {
        "routes": demand.write_route_file(result, out_dir / "demand.rou.xml"),
        "vehicles": io.write_table(out_dir / "vehicles.parquet", result.vehicles),
        "path_flow": io.write_table(out_dir / "path_flow.parquet", pd.concat(flows, ignore_index=True)),
    }
