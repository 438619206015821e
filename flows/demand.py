"""The demand flow (stages 1-8): probe trajectories to a full-scale weekday route file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from prefect import flow

from calibration.assignment import IntervalSystem
from calibration.cleaning import CleaningResult
from calibration.config import RunConfig
from calibration.demand import Demand, departure_draw_seed, probe_days
from calibration.flow_estimation import FlowEstimate
from calibration.network import Network
from calibration.network_update import SpeedUpdate
from calibration.paths import PathSet
from flows.matching import matched_trips_file
from tasks import demand, inputs


@dataclass(frozen=True)
class DemandFiles:
    """What the demand flow wrote: the network SUMO runs on, the zones and the weekday demand.

    Attributes
    ----------
    network
        The network file the simulations run on (speed-patched when the update is on).
    zones
        ``taz`` (SUMO), ``geoparquet``, ``geojson`` (QGIS), ``edges`` (edge → zone table).
    demand
        ``routes`` (the SUMO route file), ``vehicles`` and ``path_flow`` (tables), and
        ``routes_draw<j>`` for each further draw of the weekday (``departures.draws``).
    """

    network: Path
    zones: dict[str, Path]
    demand: dict[str, Path]

    def route_draws(self) -> list[Path]:
        """Return the route files of the weekday's further draws, draw 1 first (none with one draw)."""
        draws = {int(key.removeprefix("routes_draw")): path for key, path in self.demand.items()
                 if key.startswith("routes_draw")}
        return [draws[j] for j in sorted(draws)]


@dataclass(frozen=True)
class DemandStages:
    """The results of stages 1-8 that the calibration reads after them, and the files they wrote.

    Attributes
    ----------
    files
        The written network, zones and demand.
    cleaned
        The plausible trips (travel times, speeds) and the dropped ones.
    counted
        The trips that count as demand (``cleaned`` with the too-slow ones, unless the paper's rule).
    penetration_rates
        Each interval's penetration rate of the counted trips.
    path_set
        The representative paths per OD pair and each trip's path.
    systems
        One assignment system per time-of-day interval.
    estimates
        The flow estimate of each interval, in the order of ``systems``.
    weekday
        The drawn full-scale weekday demand.
    speeds
        The free-flow speed limits from the probes.
    draws
        The weekday's further draws (``departures.draws``), each with another day's probes tagged.
    """

    files: DemandFiles
    cleaned: CleaningResult
    counted: CleaningResult
    penetration_rates: list[float]
    path_set: PathSet
    systems: list[IntervalSystem]
    estimates: list[FlowEstimate]
    weekday: Demand
    speeds: SpeedUpdate
    draws: list[Demand] = field(default_factory=list)

    @property
    def first_main_system(self) -> IntervalSystem:
        """Return the system of the first interval after the warm-up (the AM peak of the paper's six)."""
        return self.systems[1]


def demand_stages(config: RunConfig, net_file: Path, network: Network, trips, counts) -> DemandStages:
    """Compose stages 1-8 inside the calling flow; return their results and what they wrote."""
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
    # The reference day first: its probes replay as the tagged vehicles SPSA and the evaluation score.
    days = probe_days(counted.trips, reference=config.departures.reference_day, intervals_s=config.intervals_s)
    weekday = demand.build_demand(systems, estimates, path_set, counted, counts, config.intervals_s,
                                  config.departures, config.seed, days[0] if days else None)
    demand_files = demand.write_demand(weekday, estimates, systems, out / "demand")
    # The weekday again with another day's probes tagged and the departures drawn anew, for SPSA to average over.
    draws = [demand.build_demand(systems, estimates, path_set, counted, counts, config.intervals_s,
                                 config.departures, departure_draw_seed(config.seed, j), days[j % len(days)])
             for j in range(1, config.departures.draws)]
    if draws:
        demand_files = {**demand_files, **demand.write_departure_draws(draws, out / "demand" / "draws")}
    return DemandStages(files=DemandFiles(network=sim_net, zones=zone_files, demand=demand_files),
                        cleaned=cleaned, counted=counted, penetration_rates=rates, path_set=path_set,
                        systems=systems, estimates=estimates, weekday=weekday, speeds=speeds, draws=draws)


@flow(name="trajcal-demand", log_prints=True)
def estimate_demand(config: RunConfig) -> DemandFiles:
    """Estimate a city's full-scale weekday demand from its probe trips and link counts."""
    net_file = inputs.write_network(inputs.build_network(config.network),
                                    Path(config.output_dir) / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips = inputs.load_trips(matched_trips_file(config, net_file), network)  # raw GPS matched first
    counts = inputs.load_counts(config.counts, network)
    return demand_stages(config, net_file, network, trips, counts).files
