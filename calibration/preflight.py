"""The checks a run makes before its first write: inputs, folders, free disk.

``trajcal validate`` and ``trajcal calibrate`` both call ``check_run``, so a run that
would fail on its inputs fails here, naming the user's file, before any output folder,
copy or cache record exists. Everything is read from the files the configuration
names; nothing is written.
"""

from __future__ import annotations

import functools
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from calibration import gps, io, network
from calibration._errors import EnvironmentProblem, InputError
from calibration.config import RunConfig
from calibration.plausibility import PenetrationCheck, check_penetration

# Fixed part of a run's outputs besides the network copies: tables, figures, the report.
_OUTPUT_OVERHEAD_BYTES = 2_000_000


@dataclass(frozen=True)
class CheckedInputs:
    """What ``check_run`` read and found.

    Attributes
    ----------
    network
        The parsed network (None for an OpenStreetMap extract, converted later).
    trips, counts
        The validated tables (``trips`` is None when they come as raw GPS points,
        matched later).
    trips_summary
        One line saying what the trips input holds.
    needed_bytes
        Folder → the disk space its known outputs need at least.
    penetration
        The probes' implied penetration rate per counted link and interval.
    warnings
        Plausibility warnings, one sentence each.
    """

    network: network.Network | None
    trips: pd.DataFrame | None
    counts: pd.DataFrame
    trips_summary: str = ""
    needed_bytes: dict[Path, int] = field(default_factory=dict)
    penetration: PenetrationCheck | None = None
    warnings: list[str] = field(default_factory=list)


def check_run(config: RunConfig) -> CheckedInputs:
    """Return the run's inputs, read and checked; raise a TrajcalError naming the first problem.

    Raises
    ------
    InputError
        The network is missing, not a SUMO network (or OSM extract), or too big to read;
        a trip or count breaks its contract (see ``io.read_trips``, ``io.read_counts``).
        ``truth_dir`` names no twin's truth folder (:func:`check_truth_dir`).
    EnvironmentProblem
        An output or cache folder cannot be created or written, or its disk has less
        free space than the run's known outputs need.
    """
    if config.truth_dir is not None:
        check_truth_dir(config.truth_dir)
    net = None
    network.sniff_network(config.network)
    if not network.is_osm_file(config.network):
        net = _read_network(Path(config.network).resolve(), *_stamp(config.network))
    known = set(net.edges.index) if net is not None else None
    bounds = _lonlat_bounds(net) if net is not None and net.has_geo else None
    if gps.is_gps_points(config.trips):
        trips, summary = None, _gps_summary(config, net)
    else:
        trips = io.read_trips(config.trips, known_edges=known, lonlat_bounds=bounds)
        summary = f"{len(trips)} on {trips['date'].nunique()} days ({config.trips})"
    counts = io.read_counts(config.counts, known_edges=known)
    folders = {"output_dir": Path(config.output_dir)}
    if not (config.result_storage_block or os.environ.get("TRAJCAL_RESULT_STORAGE")):
        folders["result_storage"] = Path(config.cache_dir)
    for key, folder in folders.items():
        check_writable_folder(folder, key)
    needed = _needed_bytes(config, folders)
    check_free_space(needed)
    # Raw GPS has no edges yet: the probes' penetration per counted link is checked once matched.
    penetration = (check_penetration(trips, counts, config.penetration_rates(), config.intervals_s)
                   if trips is not None else None)
    return CheckedInputs(network=net, trips=trips, counts=counts, trips_summary=summary, needed_bytes=needed,
                         penetration=penetration, warnings=list(penetration.warnings) if penetration else [])


def check_truth_dir(truth_dir: Path) -> Path:
    """Return ``truth_dir`` when it is a twin city's truth folder (one with ``parameters.json``).

    Raises
    ------
    InputError
        The folder does not exist, or holds no ``parameters.json``; the message names the
        configuration entry ``truth_dir`` and the folder.
    """
    truth_dir = Path(truth_dir)
    if not truth_dir.is_dir():
        msg = (f"truth_dir: the folder {truth_dir} does not exist; give the truth/ folder `trajcal twin` "
               "wrote beside input/, or remove the entry (a real city has no truth, and no floors).")
        raise InputError(msg)
    if not (truth_dir / "parameters.json").is_file():
        msg = (f"truth_dir: {truth_dir} holds no parameters.json, so it is no twin city's truth/ folder "
               "(`trajcal twin` writes one beside input/).")
        raise InputError(msg)
    return truth_dir


def _gps_summary(config: RunConfig, net: network.Network | None) -> str:
    """Return one line on raw GPS points: fixes, days, and (with a network) trips valid and rejected."""
    settings = config.matching.gps_settings()
    raw = gps.read_gps_table(config.trips, settings)
    line = f"{len(raw):,} GPS fixes on {raw['date'].nunique()} days, to be map-matched ({config.trips})"
    if net is not None:
        valid = gps.validate_points(raw, gps.network_bounds_lonlat(net.edges["shape_lonlat"]), settings)
        line += (f"\n          {valid.n_trips:,} trips valid, {len(valid.rejected):,} rejected "
                 f"{valid.rejected_counts() or ''}")
    return line


def check_run_once(config: RunConfig) -> CheckedInputs:
    """Return ``check_run(config)``, computed once per process while the configuration and files are unchanged.

    The command line checks before it starts the flow, and the flow checks again as its
    first step (a deployment's run has no command line before it); in one process the
    second check is the first one's answer.
    """
    files = (config.trips, config.counts, config.network)
    key = (config.model_dump_json(), *(_stamp(p) if Path(p).exists() else None for p in files))
    if key not in _checked:
        _checked.clear()  # one run's inputs at a time
        _checked[key] = check_run(config)
    return _checked[key]


_checked: dict[tuple, CheckedInputs] = {}


def _stamp(path: Path) -> tuple[int, int]:
    stat = Path(path).stat()
    return stat.st_size, stat.st_mtime_ns


@functools.lru_cache(maxsize=2)
def _read_network(path: Path, size: int, mtime_ns: int) -> network.Network:
    """Read a network once per process while it is unchanged (size and mtime are the key)."""
    return network.read_network(path)


def _lonlat_bounds(net: network.Network) -> tuple[float, float, float, float]:
    lon, lat = net.edges["lon"], net.edges["lat"]
    return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())


def _existing_ancestor(folder: Path) -> Path:
    """Return ``folder`` or its nearest ancestor that exists."""
    folder = Path(folder).absolute()
    for candidate in [folder, *folder.parents]:
        if candidate.exists():
            return candidate
    return Path(folder.anchor)


def check_writable_folder(folder: Path, key: str) -> None:
    """Raise EnvironmentProblem unless ``folder`` exists as a writable folder or can be created."""
    folder = Path(folder).absolute()
    existing = _existing_ancestor(folder)
    if not existing.is_dir():
        where = "is" if existing == folder else f"lies under {existing}, which is"
        msg = (f"{key} {folder} {where} a file, not a folder: give a folder path "
               f"(`{key}` in the configuration{', or --output' if key == 'output_dir' else ''}).")
        raise EnvironmentProblem(msg)
    if not os.access(existing, os.W_OK | os.X_OK):
        what = "cannot be written" if existing == folder else f"cannot be created: {existing} is read-only"
        msg = f"{key} {folder} {what}; give a folder you may write to."
        raise EnvironmentProblem(msg)


def _needed_bytes(config: RunConfig, folders: dict[str, Path]) -> dict[Path, int]:
    """Return the least disk space each folder's known outputs take, by the folder."""
    xml_bytes = network.network_xml_bytes(config.network) if not network.is_osm_file(config.network) else 0
    trips_bytes = Path(config.trips).stat().st_size
    # network.net.xml, network.patched.net.xml and scenario/network.net.xml are full copies.
    needed = {folders["output_dir"]: 3 * xml_bytes + trips_bytes + _OUTPUT_OVERHEAD_BYTES}
    if "result_storage" in folders:
        # the gzipped network (XML compresses ~10 ×) and the trip table, as cached results
        needed[folders["result_storage"]] = xml_bytes // 10 + trips_bytes
    return needed


def check_free_space(needed: dict[Path, int]) -> None:
    """Raise EnvironmentProblem naming a folder whose disk has less free space than it needs."""
    by_device: dict[int, tuple[list[Path], int, Path]] = {}
    for folder, n_bytes in needed.items():
        existing = _existing_ancestor(folder)
        device = existing.stat().st_dev
        folders, total, _ = by_device.get(device, ([], 0, existing))
        by_device[device] = ([*folders, folder], total + n_bytes, existing)
    for folders, total, existing in by_device.values():
        free = shutil.disk_usage(existing).free
        if free < total:
            names = " and ".join(str(f) for f in folders)
            msg = (f"not enough free disk for {names}: the run's known outputs (three copies of the "
                   f"network, the trip table) need at least {total / 1e6:.1f} MB and "
                   f"{free / 1e6:.1f} MB are free there; free some space or point output_dir / "
                   f"result_storage elsewhere.")
            raise EnvironmentProblem(msg)
