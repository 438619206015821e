"""The SUMO adapter: run a demand with a set of parameters in SUMO meso, give back trip results.

Every run is a SUMO process of its own (the ``sumo`` binary of the eclipse-sumo
wheel), so a crash or a hang costs that run only and two runs can go side by side.
The default vehicle type is redefined in a generated additional file, so route files
carry vehicles only and the vehicle-type parameters come from ``parameters``.

Two settings of a run are not parameters of the calibrated space and are explicit
arguments instead: ``microscopic`` (SUMO's car-following model in place of meso, for a
twin city's truth) and the vehicle types a route file defines itself (a twin's
trucks, ``<vType>`` elements beside the vehicles; every other vehicle is the default
type that ``parameters`` describe).
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from calibration import parameters as param_space
from calibration import profiling
from calibration._errors import SimulationError


def sumo_binary(name: str = "sumo") -> str:
    """Return the path of a SUMO binary, preferring the one of the installed eclipse-sumo wheel."""
    try:
        import sumo  # the eclipse-sumo wheel

        candidate = Path(sumo.SUMO_HOME) / "bin" / name
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which(name)
    if found is None:
        msg = f"SUMO binary {name!r} not found: install the project (`make install`) or eclipse-sumo."
        raise SimulationError(msg)
    return found


def sumo_home() -> Path:
    """Return SUMO_HOME of the installed eclipse-sumo wheel (tools, data, bundled networks)."""
    import sumo

    return Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    """Return the version line of the SUMO binary (part of every simulation cache key)."""
    out = subprocess.run([sumo_binary(), "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0].strip() if out.stdout else "unknown"


WORK_DIR_PREFIX = "trajcal-sumo-"


# Run in a fresh interpreter of its own, after exec: it asks Linux for SIGKILL when its
# parent dies, checks that the parent did not die first, and becomes the command. Nothing
# runs between fork and exec (no ``preexec_fn``): Python code there can hang the child for
# ever when another of the parent's threads (Prefect runs many) held a lock at fork time,
# as an import did once and a ctypes call did later.
_PARENT_DEATH_SHIM = (
    "import ctypes, os, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os._exit(1)  # the parent died before prctl took effect\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def ending_with_parent(command: Sequence[str]) -> list[str]:
    """Return ``command`` wrapped so that the process dies by SIGKILL when this process dies.

    Linux's parent-death signal, set by a small interpreter that then execs the command in
    its place (same process id, same pipes); elsewhere the command unchanged. The parent is
    the thread that starts the child, and a SUMO run's thread waits for it to the end.
    """
    if not sys.platform.startswith("linux"):
        return list(command)
    return [sys.executable, "-I", "-c", _PARENT_DEATH_SHIM, str(os.getpid()), *map(str, command)]


def sweep_stale_work_dirs(tmp_dir: Path | None = None) -> list[Path]:
    """Remove the temporary SUMO folders of trajcal processes that no longer run; return them.

    A run killed outright cannot remove its own; each folder carries its process id.
    """
    removed = []
    for folder in Path(tmp_dir or tempfile.gettempdir()).glob(f"{WORK_DIR_PREFIX}*"):
        pid, dash, _ = folder.name[len(WORK_DIR_PREFIX):].partition("-")
        if not (dash and pid.isdigit()) or _alive(int(pid)):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class SimulationResult:
    """What one SUMO run gives back.

    Attributes
    ----------
    trips : one row per loaded vehicle: ``vehicle_id``, ``depart_s`` (actual, NaN if
        never inserted), ``arrival_s`` (NaN if not arrived), ``travel_time_s``,
        ``route_length_m``, ``time_loss_s``, ``depart_delay_s``, ``arrived``,
        ``edges`` (list of edge ids driven) and ``exit_times_s`` when routes were recorded.
    summary : loaded, inserted, arrived, running, waiting, teleports, mean figures,
        ``wall_time_s``, and SUMO's own ``cpu_time_s`` (``os.wait4``) and ``peak_rss_mb`` (``VmHWM``).
    command : the SUMO command line, for a user who wants to re-run it.
    teleports : one row per teleport (``vehicle_id``, ``time_s``, ``reason``) when the run
        logged them (``run_simulation(log_teleports=True)``), else None.
    """

    trips: pd.DataFrame
    summary: dict[str, float]
    command: list[str] = field(default_factory=list)
    teleports: pd.DataFrame | None = None

    @property
    def throughput(self) -> float:
        """Share of loaded vehicles that arrived."""
        loaded = self.summary.get("loaded", 0)
        return self.summary.get("arrived", 0) / loaded if loaded else float("nan")


def trip_time_s(trips: pd.DataFrame) -> pd.Series:
    """Return each simulated trip's time as a probe records it: intended departure to arrival.

    SUMO's ``duration`` starts when a vehicle enters the network; one that waited for room
    on its first edge (``depart_delay_s``) was already on its way, and a GPS trace starts
    when the trip does, so the wait counts. NaN for a trip that did not arrive.
    """
    delay = trips["depart_delay_s"].fillna(0.0) if "depart_delay_s" in trips.columns else 0.0
    return trips["travel_time_s"] + delay


def write_vtype_file(path: Path, values: Mapping[str, param_space.ParameterValue]) -> Path:
    """Write an additional file that redefines SUMO's default passenger vehicle type."""
    attributes = {"id": "DEFAULT_VEHTYPE", "vClass": "passenger"}
    attributes.update(param_space.vtype_attributes(values))
    root = ET.Element("additional")
    ET.SubElement(root, "vType", attributes)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def build_command(
    net_file: Path,
    route_files: Sequence[Path],
    additional_files: Sequence[Path],
    out_dir: Path,
    *,
    values: Mapping[str, param_space.ParameterValue],
    begin_s: float,
    end_s: float | None,
    seed: int,
    record_routes: bool,
    time_to_teleport_s: float,
    extra_options: Sequence[str],
    max_teleports: int | None = None,
    microscopic: bool = False,
    warnings: bool = False,
) -> list[str]:
    """Return the SUMO command line of one run (meso, or micro) writing its outputs to ``out_dir``."""
    command = [
        sumo_binary(),
        "--net-file", str(net_file),
        "--route-files", ",".join(str(p) for p in route_files),
        "--additional-files", ",".join(str(p) for p in additional_files),
        "--mesosim", "false" if microscopic else "true",
        "--begin", f"{begin_s:g}",
        "--seed", str(int(seed)),
        "--time-to-teleport", f"{time_to_teleport_s:g}",
        "--tripinfo-output", str(out_dir / "tripinfo.xml"),
        "--tripinfo-output.write-unfinished", "true",
        "--statistic-output", str(out_dir / "statistics.xml"),
        "--duration-log.statistics", "true",
        "--step-log.period", "600",
        "--no-warnings", "false" if warnings else "true",
        "--error-log", str(out_dir / "sumo.log"),
    ]
    if end_s is not None:
        command += ["--end", f"{end_s:g}"]
    if max_teleports is not None:
        command += ["--max-num-teleports", str(int(max_teleports))]
    if record_routes:
        command += [
            "--vehroute-output", str(out_dir / "vehroutes.xml"),
            "--vehroute-output.exit-times", "true",
            "--vehroute-output.last-route", "true",
        ]
    command += param_space.sumo_options(values)
    command += list(extra_options)
    return command


def run_simulation(
    net_file: Path,
    route_files: Sequence[Path],
    *,
    parameters: Mapping[str, param_space.ParameterValue] | None = None,
    additional_files: Sequence[Path] = (),
    begin_s: float = 0.0,
    end_s: float | None = None,
    seed: int = 0,
    timeout_s: float = 3600.0,
    record_routes: bool = True,
    time_to_teleport_s: float = 300.0,
    max_teleports: int | None = None,
    extra_options: Sequence[str] = (),
    work_dir: Path | None = None,
    keep_outputs: bool = False,
    progress: Callable[[float], None] | None = None,
    microscopic: bool = False,
    log_teleports: bool = False,
) -> SimulationResult:
    """Return the trip results of one SUMO meso run of ``route_files`` on ``net_file``.

    Parameters
    ----------
    parameters : supply parameters by trajcal name (see ``calibration.parameters``);
        missing ones take SUMO's defaults.
    microscopic : simulate with SUMO's microscopic model (``--mesosim false``) instead
        of meso; the meso options of ``parameters`` then have no effect. Not part of the
        calibrated space: a twin city's truth may be simulated this way.
    log_teleports : keep SUMO's warnings in its log and read each teleport from it
        (``SimulationResult.teleports``: who, when, why).
    end_s : stop the simulation here; None runs until every vehicle has left.
    max_teleports : SUMO stops the run (``--max-num-teleports``) once more vehicles than
        this were teleported out of jams: a gridlocked run otherwise simulates for
        minutes of wall time (measured: 4-5 min against 5 s on the demo twin). Its
        outputs are kept and ``summary["gridlocked"]`` is 1; vehicles not yet loaded
        are missing from ``trips``.
    timeout_s : wall-clock limit; a SUMO still running then is killed and the run fails.
    keep_outputs : keep SUMO's XML outputs in ``work_dir`` (else a temporary folder is removed).
    progress : called with the simulated time in seconds as SUMO reports it.

    Raises
    ------
    SimulationError
        SUMO exited with an error, crashed, or ran past ``timeout_s``; the message
        carries the end of SUMO's log and the command line.
    """
    values = dict(parameters or {})
    param_space.check_values(values)
    for path in [net_file, *route_files, *additional_files]:
        if not Path(path).exists():
            msg = f"SUMO input {path} does not exist."
            raise SimulationError(msg)

    owned = work_dir is None
    out_dir = Path(tempfile.mkdtemp(prefix=f"{WORK_DIR_PREFIX}{os.getpid()}-")) if owned else Path(work_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        vtype_file = write_vtype_file(out_dir / "vtype.add.xml", values)
        command = build_command(
            Path(net_file), [Path(p) for p in route_files],
            [vtype_file, *[Path(p) for p in additional_files]], out_dir,
            values=values, begin_s=begin_s, end_s=end_s, seed=seed,
            record_routes=record_routes, time_to_teleport_s=time_to_teleport_s,
            extra_options=extra_options, max_teleports=max_teleports, microscopic=microscopic,
            warnings=log_teleports,
        )
        wall_time_s, output, usage = _run(command, out_dir, timeout_s=timeout_s, progress=progress)
        trips = read_tripinfo(out_dir / "tripinfo.xml")
        if record_routes:
            trips = trips.merge(read_vehroutes(out_dir / "vehroutes.xml"), on="vehicle_id", how="left")
        summary = read_statistics(out_dir / "statistics.xml")
        # SUMO's own count may include unfinished trips; the trip table is the authority.
        summary["arrived"] = float(trips["arrived"].sum())
        summary["wall_time_s"] = wall_time_s
        summary["cpu_time_s"] = usage.cpu_s
        summary["peak_rss_mb"] = usage.peak_rss_mb
        summary["gridlocked"] = float("Too many teleports" in output)
        summary["total_travel_time_s"] = float(trips["travel_time_s"].sum())
        teleports = read_teleports(out_dir / "sumo.log") if log_teleports else None
        return SimulationResult(trips=trips, summary=summary, command=command, teleports=teleports)
    finally:
        if owned and not keep_outputs:
            shutil.rmtree(out_dir, ignore_errors=True)


_STEP = re.compile(rb"Step #(\d+(?:\.\d+)?)")


def _run(
    command: list[str], out_dir: Path, *, timeout_s: float,
    progress: Callable[[float], None] | None,
) -> tuple[float, str, profiling.ChildUsage]:
    """Run SUMO, return its wall time, the end of its output and its usage; raise SimulationError on failure.

    The usage (CPU time, peak RSS) also goes to ``profiling.record_child``, failed runs' too.
    """
    start = time.perf_counter()
    # A session of its own, so that a timeout kills SUMO and nothing else; and it ends
    # with trajcal, whatever kills trajcal.
    proc = subprocess.Popen(
        ending_with_parent(command), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    tail: list[bytes] = []

    def pump() -> None:
        assert proc.stdout is not None
        buffer = b""
        for chunk in iter(lambda: proc.stdout.read1(4096), b""):
            buffer = (buffer + chunk)[-8192:]
            for line in re.split(rb"[\r\n]", chunk):
                if progress is not None and (match := _STEP.search(line)):
                    progress(float(match.group(1)))
        tail.append(buffer)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    program = Path(command[0]).name
    returncode, usage, peak_rss_mb, timed_out = _wait_with_usage(proc, timeout_s, program)
    wall_time_s = time.perf_counter() - start
    child = profiling.ChildUsage(program=program, wall_s=wall_time_s, cpu_s=usage.ru_utime + usage.ru_stime,
                                 peak_rss_mb=peak_rss_mb, returncode=returncode)
    profiling.record_child(child)
    if timed_out:
        reader.join(timeout=5)
        msg = (
            f"SUMO ran past its timeout of {timeout_s:g} s and was killed. Raise "
            f"`simulation.timeout_s` in the configuration if the demand is meant to be this "
            f"heavy, or check it for gridlock. Command: {' '.join(command)}"
        )
        raise SimulationError(msg) from None
    reader.join(timeout=5)
    if returncode != 0:
        log = (out_dir / "sumo.log").read_text(errors="replace") if (out_dir / "sumo.log").exists() else ""
        output = b"".join(tail).decode(errors="replace")
        how = f"was killed by signal {-returncode}" if returncode < 0 else f"exited with code {returncode}"
        msg = (
            f"SUMO {how}.\n--- SUMO log (end) ---\n{(log or output)[-3000:]}\n"
            f"--- command ---\n{' '.join(command)}"
        )
        raise SimulationError(msg)
    return wall_time_s, b"".join(tail).decode(errors="replace"), child


def _wait_with_usage(proc: subprocess.Popen, timeout_s: float,
                     program: str) -> tuple[int, resource.struct_rusage, float, bool]:
    """Wait for ``proc``; return its exit code, resource usage, peak RSS (MiB) and whether the timeout killed it.

    CPU time comes from ``os.wait4`` on the child's id: that child's alone, however many
    SUMO runs go side by side (``getrusage(RUSAGE_CHILDREN)`` mixes them all). Its
    ``ru_maxrss`` cannot serve for memory: a child forked from this process starts with a
    copy of this process's resident pages, and the kernel keeps that copy's high-water mark
    across exec, so it reads as trajcal's own size whenever SUMO is smaller. The peak is
    therefore ``VmHWM`` of ``/proc/<pid>/status``, polled while the process runs as
    ``program`` (after its exec; the high-water mark starts afresh there), every twentieth
    of the run's time so far (5 ms to 0.5 s); growth in a run's last half-second is missed. NaN where
    ``/proc`` is missing or the run ended before the first poll.
    """
    started = time.monotonic()
    deadline = started + timeout_s
    status_file = Path(f"/proc/{proc.pid}/status")
    peak_kib, period_s, killed = -1, 0.005, False
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid == proc.pid:
            break
        try:
            fields = dict(line.split(":", 1) for line in status_file.read_text().splitlines() if ":" in line)
            if fields.get("Name", "").strip() == program[:15] and "VmHWM" in fields:
                peak_kib = max(peak_kib, int(fields["VmHWM"].split()[0]))
        except (OSError, ValueError):
            pass
        if not killed and time.monotonic() > deadline:
            killed = True
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        # a poll's delay stays a twentieth of the time run so far (short runs end on time)
        time.sleep(period_s)
        period_s = min(0.5, max(0.005, 0.05 * (time.monotonic() - started)))
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
    return proc.returncode, usage, peak_kib / 1024 if peak_kib >= 0 else float("nan"), killed


def _float(value: str | None) -> float:
    return float(value) if value not in (None, "") else float("nan")


def read_tripinfo(path: Path) -> pd.DataFrame:
    """Return one row per vehicle from a SUMO tripinfo file (unfinished trips included).

    Beside the times: ``vehicle_type`` (the vType id) and ``reroute_count`` (how often the
    vehicle's rerouting device changed its route; 0 without one).
    """
    rows = []
    for _, elem in ET.iterparse(path, events=("end",)):
        if elem.tag != "tripinfo":
            continue
        a = elem.attrib
        depart = _float(a.get("depart"))
        arrival = _float(a.get("arrival"))
        arrived = arrival >= 0 and a.get("vaporized", "") == ""
        rows.append((
            a["id"],
            depart if depart >= 0 else np.nan,
            arrival if arrived else np.nan,
            _float(a.get("duration")) if arrived else np.nan,
            _float(a.get("routeLength")),
            _float(a.get("timeLoss")),
            _float(a.get("departDelay")),
            arrived,
            a.get("vType", ""),
            int(a.get("rerouteNo", 0) or 0),
        ))
        elem.clear()
    columns = ["vehicle_id", "depart_s", "arrival_s", "travel_time_s", "route_length_m",
               "time_loss_s", "depart_delay_s", "arrived", "vehicle_type", "reroute_count"]
    return pd.DataFrame(rows, columns=columns)


_TELEPORT = re.compile(r"Teleporting vehicle '(?P<id>[^']+)'; (?P<reason>[^,]+),.*?time=(?P<time>\d+(?:\.\d+)?)")


def read_teleports(path: Path) -> pd.DataFrame:
    """Return ``vehicle_id``, ``time_s`` and ``reason`` of each teleport SUMO's log warns of."""
    text = Path(path).read_text(errors="replace") if Path(path).exists() else ""
    rows = [(m["id"], float(m["time"]), m["reason"].strip()) for m in _TELEPORT.finditer(text)]
    return pd.DataFrame(rows, columns=["vehicle_id", "time_s", "reason"])


def read_vehroutes(path: Path) -> pd.DataFrame:
    """Return ``vehicle_id``, ``edges`` and ``exit_times_s`` from a SUMO vehroute file."""
    rows = []
    for _, elem in ET.iterparse(path, events=("end",)):
        if elem.tag != "vehicle":
            continue
        route = elem.find("route")
        if route is not None:
            edges = route.get("edges", "").split()
            exits = [float(t) for t in route.get("exitTimes", "").split()]
            rows.append((elem.get("id"), edges, exits))
        elem.clear()
    return pd.DataFrame(rows, columns=["vehicle_id", "edges", "exit_times_s"])


def read_statistics(path: Path) -> dict[str, float]:
    """Return SUMO's overall statistics (vehicles, teleports, trip means) as a flat dict."""
    root = ET.parse(path).getroot()
    summary: dict[str, float] = {}
    vehicles = root.find("vehicles")
    if vehicles is not None:
        for key in ("loaded", "inserted", "running", "waiting"):
            summary[key] = float(vehicles.get(key, 0))
    teleports = root.find("teleports")
    summary["teleports"] = float(teleports.get("total", 0)) if teleports is not None else 0.0
    trips = root.find("vehicleTripStatistics")
    if trips is not None:
        summary["arrived"] = float(trips.get("count", 0))
        for key, name in [("routeLength", "mean_route_length_m"), ("duration", "mean_travel_time_s"),
                          ("timeLoss", "mean_time_loss_s"), ("departDelay", "mean_depart_delay_s")]:
            summary[name] = float(trips.get(key, "nan"))
    return summary
