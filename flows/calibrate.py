"""The city calibration flow: the recipe, one task call per stage."""

from __future__ import annotations

from pathlib import Path

from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from calibration.config import RunConfig
from flows.demand import demand_stages
from flows.supply import calibrate_supply
from tasks import inputs, run_folder, supply
from tasks.caching import storage_from_setting


@flow(name="trajcal-calibrate", log_prints=True)
def calibrate(config: RunConfig) -> dict:
    """Calibrate a city's SUMO meso model from its probe trajectories and link counts."""
    # Results and cache records go where the configuration says, for this run and the next.
    stages = calibration_stages.with_options(result_storage=storage_from_setting(config.cache_dir))
    return stages(config)


@flow(name="trajcal-stages", log_prints=True)
def calibration_stages(config: RunConfig) -> dict:
    """Run the demand stages, then SPSA on the supply parameters; return what was written."""
    out = Path(config.output_dir)
    run_folder.start_run(config)
    net_gz = inputs.build_network(config.network)
    net_file = inputs.write_network(net_gz, out / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips = inputs.load_trips(config.trips, net_file)
    counts = inputs.load_counts(config.counts, net_file)
    demand = demand_stages(config, net_file, network, trips, counts)
    observed = supply.write_observed_task(demand["weekday"], demand["cleaned"].trips, out / "supply")
    spsa = calibrate_supply.with_options(
        result_storage=storage_from_setting(config.cache_dir),
        task_runner=ThreadPoolTaskRunner(max_workers=config.simulation.workers),
    )(demand["network"], [demand["demand"]["routes"]], observed, config.supply, config.simulation, config.seed)
    supply_files = supply.write_supply(spsa, out / "supply")
    return run_folder.finish_run(config, network, trips, counts, {
        "network": demand["network"], "zones": demand["zones"], "demand": demand["demand"],
        "supply": supply_files,
    })
