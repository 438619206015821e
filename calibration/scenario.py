"""The calibrated model as a SUMO scenario folder: ``sumo -c scenario.sumocfg`` reproduces it.

The folder holds what a SUMO user expects — the network, the route file, the vehicle
type (the calibrated vType parameters), the zones if given, and ``scenario.sumocfg``
with the calibrated meso, insertion and rerouting options — with every path in the
configuration relative to the folder, so it can be moved, zipped, or opened with
``sumo-gui -c scenario.sumocfg``. SUMO writes the configuration itself
(``--save-configuration``), so every option is one it knows, in its own sections.

The options are those of the adapter's run (``calibration.simulation.build_command``)
that bear on the simulation, with the same seed: the folder re-run gives the same
trips as ``run_simulation`` with the same parameters, additional files and seed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import pandas as pd

from calibration import io
from calibration import parameters as param_space
from calibration._errors import DiskFullError, InputError, SimulationError
from calibration.simulation import (
    SimulationResult,
    read_statistics,
    read_tripinfo,
    read_vehroutes,
    ending_with_parent,
    sumo_binary,
    write_vtype_file,
)

__all__ = ["CONFIG_NAME", "read_route_vehicles", "run_scenario", "write_scenario"]

CONFIG_NAME = "scenario.sumocfg"
NETWORK_NAME = "network.net.xml"
ROUTES_NAME = "demand.rou.xml"
VTYPE_NAME = "vtype.add.xml"
TAZ_NAME = "zones.taz.xml"
TRIPINFO_NAME = "tripinfo.xml"
STATISTICS_NAME = "statistics.xml"
VEHROUTES_NAME = "vehroutes.xml"
LOG_NAME = "sumo.log"


def write_scenario(
    out_dir: Path,
    net_file: Path,
    route_file: Path,
    parameters: Mapping[str, param_space.ParameterValue],
    *,
    additional_files: Sequence[Path] = (),
    taz_file: Path | None = None,
    begin_s: float = 0.0,
    end_s: float | None = None,
    seed: int = 0,
    time_to_teleport_s: float = 300.0,
    record_routes: bool = True,
) -> Path:
    """Write a SUMO scenario folder of ``route_file`` on ``net_file`` with ``parameters``; return its sumocfg.

    Parameters
    ----------
    out_dir : the folder; written beside it under a temporary name and renamed, so it is
        complete or absent (a folder there before is replaced whole).
    parameters : supply parameters by trajcal name; options go into the configuration,
        vehicle-type attributes into ``vtype.add.xml``.
    additional_files : further SUMO additional files, copied in under their own names.
    taz_file : the zones as a SUMO TAZ file, copied in as ``zones.taz.xml`` and loaded
        after the other additional files.
    begin_s, end_s, seed, time_to_teleport_s : as in ``run_simulation``; ``end_s`` None
        runs until every vehicle has left.
    record_routes : also write each vehicle's driven route with exit times (``vehroutes.xml``).

    Raises
    ------
    InputError
        An input file does not exist, or two additional files share a name.
    SimulationError
        SUMO refused the options (the message carries its log).
    """
    values = dict(parameters)
    param_space.check_values(values)
    sources = [Path(net_file), Path(route_file), *map(Path, additional_files)]
    if taz_file is not None:
        sources.append(Path(taz_file))
    for path in sources:
        if not path.exists():
            msg = f"scenario input {path} does not exist."
            raise InputError(msg)
    extra_names = [Path(p).name for p in additional_files]
    reserved = {NETWORK_NAME, ROUTES_NAME, VTYPE_NAME, TAZ_NAME, CONFIG_NAME}
    clashes = sorted({n for n in extra_names if extra_names.count(n) > 1 or n in reserved})
    if clashes:
        msg = f"additional files {clashes} clash with another file of the scenario folder; rename them."
        raise InputError(msg)

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # Built in a folder of its own beside the target and renamed whole: a failed or killed
    # write leaves the previous scenario (or none), never a network without its sumocfg.
    building = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".part", dir=out_dir.parent))
    os.chmod(building, 0o777 & ~io.UMASK)  # mkdtemp's folder is owner-only
    try:
        _write_scenario_files(building, Path(net_file), Path(route_file), values, additional_files, taz_file,
                              extra_names, begin_s=begin_s, end_s=end_s, seed=seed,
                              time_to_teleport_s=time_to_teleport_s, record_routes=record_routes)
        _replace_folder(building, out_dir)
    except DiskFullError:
        raise io.disk_full_error(out_dir.parent) from None
    except SimulationError as exc:
        if io.is_disk_full(exc, out_dir.parent):
            raise io.disk_full_error(out_dir.parent, exc) from exc
        raise
    finally:
        shutil.rmtree(building, ignore_errors=True)
    return out_dir / CONFIG_NAME


def _replace_folder(new: Path, target: Path) -> None:
    """Put the folder ``new`` in the place of ``target`` (which may exist)."""
    if not target.exists():
        new.rename(target)
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    target.rename(old)
    new.rename(target)
    shutil.rmtree(old, ignore_errors=True)


def _write_scenario_files(
    out_dir: Path, net_file: Path, route_file: Path, values: dict, additional_files: Sequence[Path],
    taz_file: Path | None, extra_names: list[str], *, begin_s: float, end_s: float | None, seed: int,
    time_to_teleport_s: float, record_routes: bool,
) -> None:
    """Write the scenario's files and its sumocfg into ``out_dir``."""
    net_name = NETWORK_NAME + (".gz" if Path(net_file).suffix == ".gz" else "")
    _copy(Path(net_file), out_dir / net_name)
    _copy(Path(route_file), out_dir / ROUTES_NAME)
    with io.atomic_path(out_dir / VTYPE_NAME) as tmp:
        write_vtype_file(tmp, values)
    for extra in additional_files:
        _copy(Path(extra), out_dir / Path(extra).name)
    if taz_file is not None:
        _copy(Path(taz_file), out_dir / TAZ_NAME)
    # The vType file first, as in the adapter's run (it redefines the default type).
    additionals = [VTYPE_NAME, *extra_names] + ([TAZ_NAME] if taz_file is not None else [])

    options = [
        "--net-file", net_name,
        "--route-files", ROUTES_NAME,
        "--additional-files", ",".join(additionals),
        "--mesosim", "true",
        "--begin", f"{begin_s:g}",
        "--seed", str(int(seed)),
        "--time-to-teleport", f"{time_to_teleport_s:g}",
        "--tripinfo-output", TRIPINFO_NAME,
        "--tripinfo-output.write-unfinished", "true",
        "--statistic-output", STATISTICS_NAME,
        "--duration-log.statistics", "true",
        "--error-log", LOG_NAME,
    ]
    if end_s is not None:
        options += ["--end", f"{end_s:g}"]
    if record_routes:
        options += ["--vehroute-output", VEHROUTES_NAME, "--vehroute-output.exit-times", "true",
                    "--vehroute-output.last-route", "true"]
    options += param_space.sumo_options(values)

    config = out_dir / CONFIG_NAME
    partial = out_dir / f".{CONFIG_NAME}.part"
    # Run inside the folder with relative names, so SUMO writes them relative.
    command = [sumo_binary(), *options, "--save-configuration", partial.name,
               "--save-configuration.relative", "true"]
    done = subprocess.run(command, cwd=out_dir, capture_output=True, text=True, check=False)
    if done.returncode != 0 or not partial.exists():
        partial.unlink(missing_ok=True)
        msg = (f"SUMO could not write the scenario configuration (exit code {done.returncode}):\n"
               f"{(done.stderr or done.stdout)[-3000:]}\n--- command ---\n{' '.join(command)}")
        raise SimulationError(msg)
    partial.replace(config)


def run_scenario(config: Path, *, timeout_s: float = 3600.0) -> SimulationResult:
    """Return the trip results of ``sumo -c config``: the scenario folder re-run as it stands.

    The outputs are written where the configuration says (inside the folder) and read
    back as ``run_simulation`` reads them.

    Raises
    ------
    InputError
        The configuration does not exist or writes no tripinfo and statistic output.
    SimulationError
        SUMO failed or ran past ``timeout_s``.
    """
    config = Path(config).resolve()
    if not config.exists():
        msg = f"scenario configuration {config} does not exist."
        raise InputError(msg)
    outputs = _output_files(config)
    if "tripinfo-output" not in outputs or "statistic-output" not in outputs:
        msg = f"{config} writes no tripinfo or statistic output; it is not a trajcal scenario."
        raise InputError(msg)
    command = [sumo_binary(), "-c", str(config)]
    start = time.perf_counter()
    try:
        # A session of its own, so that a timeout kills SUMO and nothing else; the step
        # log (stdout) of a whole day is long and says nothing the outputs do not.
        done = subprocess.run(ending_with_parent(command), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, timeout=timeout_s, check=False, start_new_session=True)
    except subprocess.TimeoutExpired:
        msg = f"SUMO ran past its timeout of {timeout_s:g} s and was killed. Command: {' '.join(command)}"
        raise SimulationError(msg) from None
    wall_time_s = time.perf_counter() - start
    if done.returncode != 0:
        log_file = outputs.get("error-log")
        log = log_file.read_text(errors="replace") if log_file and log_file.exists() else ""
        msg = (f"SUMO exited with code {done.returncode}.\n--- SUMO log (end) ---\n"
               f"{(log or done.stderr)[-3000:]}\n--- command ---\n{' '.join(command)}")
        raise SimulationError(msg)
    trips = read_tripinfo(outputs["tripinfo-output"])
    if "vehroute-output" in outputs:
        trips = trips.merge(read_vehroutes(outputs["vehroute-output"]), on="vehicle_id", how="left")
    summary = read_statistics(outputs["statistic-output"])
    summary["arrived"] = float(trips["arrived"].sum())
    summary["wall_time_s"] = wall_time_s
    summary["total_travel_time_s"] = float(trips["travel_time_s"].sum())
    return SimulationResult(trips=trips, summary=summary, command=command)


def read_route_vehicles(route_file: Path) -> pd.DataFrame:
    """Return ``vehicle_id``, ``depart_s``, ``edges`` of every vehicle in a SUMO route file.

    Reads both forms trajcal writes: routes defined once and referenced by id, and a
    ``<route>`` inside each ``<vehicle>``.
    """
    route_file = Path(route_file)
    if not route_file.exists():
        msg = f"route file {route_file} does not exist."
        raise InputError(msg)
    named: dict[str, list[str]] = {}
    rows = []
    for _, elem in ET.iterparse(route_file, events=("end",)):
        if elem.tag == "route" and elem.get("id") is not None:
            named[elem.get("id")] = elem.get("edges", "").split()
        elif elem.tag == "vehicle":
            inner = elem.find("route")
            if inner is not None:
                edges = inner.get("edges", "").split()
            else:
                ref = elem.get("route")
                if ref not in named:
                    msg = f"{route_file}: vehicle {elem.get('id')!r} uses undefined route {ref!r}."
                    raise InputError(msg)
                edges = named[ref]
            rows.append((elem.get("id"), float(elem.get("depart", "nan")), edges))
            elem.clear()
    return pd.DataFrame(rows, columns=["vehicle_id", "depart_s", "edges"])


def _copy(source: Path, target: Path) -> None:
    if source.resolve() == target.resolve():
        return
    with io.atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def _output_files(config: Path) -> dict[str, Path]:
    """Return the output files a sumocfg names, resolved against its folder."""
    root = ET.parse(config).getroot()
    wanted = {"tripinfo-output", "statistic-output", "vehroute-output", "error-log"}
    found = {}
    for elem in root.iter():
        if elem.tag in wanted and elem.get("value"):
            found[elem.tag] = (config.parent / elem.get("value")).resolve()
    return found

