"""The city calibration flow: the recipe, one task call per stage."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from calibration.config import RunConfig
from tasks import inputs, run_folder
from tasks.caching import storage_from_setting


@flow(name="trajcal-calibrate", log_prints=True)
def calibrate(config: RunConfig) -> dict:
    """Calibrate a city's SUMO meso model from its probe trajectories and link counts."""
    # Results and cache records go where the configuration says, for this run and the next.
    stages = calibration_stages.with_options(result_storage=storage_from_setting(config.cache_dir))
    return stages(config)


@flow(name="trajcal-stages", log_prints=True)
def calibration_stages(config: RunConfig) -> dict:
    """Run every stage that exists so far and return the paths of what it wrote."""
    out = Path(config.output_dir)
    run_folder.start_run(config)
    net_gz = inputs.build_network(config.network)
    net_file = inputs.write_network(net_gz, out / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips = inputs.load_trips(config.trips, net_file)
    counts = inputs.load_counts(config.counts, net_file)
    return run_folder.finish_run(config, network, trips, counts)
