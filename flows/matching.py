"""Raw GPS in: the matching steps a calibration runs first when ``trips`` holds GPS points."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from calibration.config import RunConfig
from calibration.gps import is_gps_points
from tasks import inputs, matching
from tasks.caching import results_in, storage_from_setting


def matched_trips_file(config: RunConfig, net_file: Path) -> Path:
    """Compose the matching tasks inside the calling flow when ``config.trips`` is GPS; return the trip file."""
    if not is_gps_points(config.trips):
        return Path(config.trips)
    matched = matching.match_gps(config.trips, net_file, config.matching, config.simulation.workers,
                                 str(Path(config.cache_dir) / "match-tables"))
    files = matching.write_matched(matched, Path(config.output_dir) / "matching")
    matching.publish_match_artifacts(matched)
    return files["trips"]


@flow(name="trajcal-match", log_prints=True)
def match(config: RunConfig) -> dict:
    """Match a city's raw GPS points onto its network; write the matched trip table alone."""
    # Results where the configuration says, without a subflow: the run page shows the steps.
    with results_in(storage_from_setting(config.cache_dir, config.result_storage_block)):
        return match_stages(config)


def match_stages(config: RunConfig) -> dict:
    """Build the network, match the GPS points inside the calling flow; return the written files."""
    out = Path(config.output_dir)
    net_file = inputs.write_network(inputs.build_network(config.network), out / "network" / "network.net.xml")
    trips_file = matched_trips_file(config, net_file)
    return {"network": net_file, "trips": trips_file, "matching": out / "matching"}
