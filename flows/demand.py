"""The demand flow (stages 1-8): probe trajectories to a full-scale weekday route file."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from calibration.config import RunConfig
from calibration.network import Network
from flows.matching import matched_trips_file
from tasks import demand, inputs


def demand_stages(config: RunConfig, net_file: Path, network: Network, trips, counts) -> dict:
    """Compose stages 1-8 inside the calling flow; return what they wrote."""
    out = Path(config.output_dir)
    cleaned = demand.clean_trips(trips, network, config.cleaning)
    # Travel times and speeds come from the plausible trips; demand counts the too-slow ones too.
    counted = cleaned.for_demand() if config.cleaning.slow_trips_in_demand else cleaned
    rates = demand.effective_penetration_rates(counted, config.intervals_s, config.penetration_rates())
    speeds = demand.update_speed_limits(cleaned.trips, network, config.network_update)
    sim_net = demand.write_network_outputs(net_file, speeds, out / "network", config.network_update.enabled)
    zones = demand.fit_zones(counted.trips, network, config.zoning, config.seed)
    zone_files = demand.write_zones(zones, out / "zones")
    path_set = demand.build_path_set(counted.trips, zones, network, config.paths)
    systems = demand.build_interval_systems(counted, path_set, counts, network, config.intervals_s,
                                            rates, config.flow)
    estimates = [demand.estimate_flows(system, config.flow) for system in systems]
    weekday = demand.build_demand(systems, estimates, path_set, counted, counts, config.intervals_s,
                                  config.departures, config.seed)
    demand_files = demand.write_demand(weekday, estimates, systems, out / "demand")
    return {"network": sim_net, "zones": zone_files, "demand": demand_files, "cleaned": cleaned,
            "counted": counted, "rates": rates, "path_set": path_set, "systems": systems,
            "estimates": estimates, "weekday": weekday, "speeds": speeds}


@flow(name="trajcal-demand", log_prints=True)
def estimate_demand(config: RunConfig) -> dict:
    """Estimate a city's full-scale weekday demand from its probe trips and link counts."""
    net_file = inputs.write_network(inputs.build_network(config.network),
                                    Path(config.output_dir) / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips = inputs.load_trips(matched_trips_file(config, net_file), network)  # raw GPS matched first
    counts = inputs.load_counts(config.counts, network)
    outputs = demand_stages(config, net_file, network, trips, counts)
    return {k: v for k, v in outputs.items() if k in ("network", "zones", "demand")}
