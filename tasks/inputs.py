"""Tasks that read and validate a city's inputs: network, trips, counts."""

from __future__ import annotations

import gzip
from pathlib import Path

import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from calibration import io, network, plausibility, preflight
from calibration.config import RunConfig
from tasks.caching import COMPACT_PICKLE, CONTENT_INPUTS
from tasks.writing import writer

OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.xml", ".osm.xml.gz")


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def build_network(network_file: Path) -> bytes:
    """Return the SUMO network as gzipped XML; an OSM extract is converted with netconvert first."""
    network_file = Path(network_file)
    if network_file.name.endswith(OSM_SUFFIXES):
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            net = network.osm_to_network(network_file, Path(tmp) / "network.net.xml")
            return gzip.compress(net.read_bytes())
    data = network_file.read_bytes()
    return data if data[:2] == b"\x1f\x8b" else gzip.compress(data)


@writer(outputs=("out_file",))
def write_network(net_gz: bytes, out_file: Path) -> Path:
    """Write the network into the run folder (plain XML, so netedit and sumo-gui open it)."""
    with io.atomic_path(out_file) as tmp:
        tmp.write_bytes(gzip.decompress(net_gz))
    return Path(out_file)


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def load_network(net_file: Path) -> network.Network:
    """Return the drivable network as tables."""
    return network.read_network(net_file)


# Compact results: a city's trip table is the biggest thing persisted (see COMPACT_PICKLE).
@task(cache_policy=CONTENT_INPUTS, persist_result=True, result_serializer=COMPACT_PICKLE)
def load_trips(trips_file: Path, net: network.Network) -> pd.DataFrame:
    """Return the validated map-matched trips (edge ids checked against the loaded network)."""
    return io.read_trips(trips_file, known_edges=set(net.edges.index))


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def load_counts(counts_file: Path, net: network.Network) -> pd.DataFrame:
    """Return the validated link counts (edge ids checked against the loaded network)."""
    return io.read_counts(counts_file, known_edges=set(net.edges.index))


@task(cache_policy=NO_CACHE)
def check_inputs(config: RunConfig) -> plausibility.PenetrationCheck | None:
    """Check every input, folder and the free disk before the first write; warn of probes far off the counts.

    Returns the probes' implied penetration rate per counted link and interval (for the report).
    """
    checked = preflight.check_run_once(config)
    for warning in checked.warnings:
        get_run_logger().warning(warning)
    return checked.penetration
