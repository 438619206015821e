"""The road network: read a SUMO .net.xml into tables, build one from OSM, patch speed limits.

The maths of later stages sees the network only as an edge table and a successor
map; SUMO's XML stays here.
"""

from __future__ import annotations

import gzip
import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibration._arrays import first_and_last
from calibration._errors import InputError
from calibration.io import atomic_path
from calibration.simulation import sumo_binary, sumo_home

VCLASS = "passenger"


@dataclass(frozen=True)
class Network:
    """A drivable SUMO network as tables.

    Attributes
    ----------
    net_file
        The .net.xml it was read from.
    edges
        DataFrame indexed by ``edge_id``: ``from_node``, ``to_node``, ``length_m``,
        ``speed_limit_mps``, ``lanes`` (passenger lanes), ``priority``, ``type``, ``name``,
        ``signalised`` (the edge ends at a traffic light), ``lon``, ``lat`` (midpoint),
        ``shape_lonlat`` (list of (lon, lat)).
    successors
        Edge id → set of edge ids a passenger car can turn into.
    has_geo
        Whether the network is geo-referenced (lon/lat are real).
    minor_turns
        The turns (from edge, to edge) off traffic lights where no passenger connection
        has priority (a lowercase link state: yield, stop, right before left): those on
        which SUMO meso charges ``--meso-minor-penalty``.
    signal_red_wait_s
        Each signalised turn (from edge, to edge) → the mean wait for the red of a car
        arriving at a random moment of its signal's cycle, by SUMO meso's rule (the sum over
        the red runs of the cycle of their squared durations ÷ twice the cycle, from the
        programme's phase durations): ``--meso-tls-penalty`` × this is what meso charges.
    """

    net_file: Path
    edges: pd.DataFrame
    successors: dict[str, set[str]]
    has_geo: bool
    minor_turns: frozenset[tuple[str, str]] = frozenset()
    signal_red_wait_s: Mapping[tuple[str, str], float] = field(default_factory=dict)

    @property
    def edge_length_m(self) -> dict[str, float]:
        """Return edge id → length in metres."""
        return self.edges["length_m"].to_dict()


def bundled_network() -> Path:
    """Return the Berlin-Adlershof network that the eclipse-sumo wheel ships."""
    return sumo_home() / "tools" / "game" / "DRT" / "osm.net.xml"


OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.xml", ".osm.xml.gz")
# sumolib holds a network in about 15 × its XML size of memory (Adlershof: 5.4 MB of XML,
# ~80 MB); a file that would not fit is refused before it is read.
_MEMORY_PER_XML_BYTE = 15


def is_osm_file(path: Path) -> bool:
    """Whether ``path`` names an OpenStreetMap extract (by its suffix)."""
    return str(path).endswith(OSM_SUFFIXES)


def sniff_network(path: Path) -> str:
    """Return the root element of a network file, checked without reading it whole.

    Raises InputError unless ``path`` is a readable (optionally gzipped) XML file whose
    root element is ``<net>`` (a SUMO network) or ``<osm>`` (an OSM extract, by its
    suffix), and small enough to be read into the memory this machine has free.
    """
    path = Path(path)
    kind, root = ("OpenStreetMap", "osm") if is_osm_file(path) else ("SUMO network", "net")
    if not path.exists():
        msg = f"network file {path} does not exist."
        raise InputError(msg)
    if not path.is_file():
        msg = f"network file {path} is not a file (expected a SUMO .net.xml or an OSM extract)."
        raise InputError(msg)
    with open(path, "rb") as fh:
        gzipped = fh.read(2) == b"\x1f\x8b"
    xml_bytes = _xml_size(path, gzipped)
    found = _root_element(path, gzipped, kind)
    if found != root:
        hint = " (an OpenStreetMap extract needs the suffix .osm or .osm.gz)" if found == "osm" else ""
        msg = (f"{path} is not a {kind} file: its root element is <{found}>, expected <{root}>{hint}. "
               f"Give the network as a SUMO .net.xml (netconvert's output) or an OSM extract.")
        raise InputError(msg)
    available = _available_memory_bytes()
    if kind == "SUMO network" and available is not None and xml_bytes * _MEMORY_PER_XML_BYTE > available:
        msg = (f"{path} holds {xml_bytes / 1e9:.1f} GB of network XML; reading it needs about "
               f"{xml_bytes * _MEMORY_PER_XML_BYTE / 1e9:.0f} GB of memory and {available / 1e9:.1f} GB "
               f"are free. Cut the network to the study area (netconvert --keep-edges.in-boundary).")
        raise InputError(msg)
    return found


def network_xml_bytes(path: Path) -> int:
    """Return the size of a network file's XML, uncompressed (from the gzip trailer if gzipped)."""
    with open(path, "rb") as fh:
        gzipped = fh.read(2) == b"\x1f\x8b"
    return _xml_size(Path(path), gzipped)


def _xml_size(path: Path, gzipped: bool) -> int:
    size = path.stat().st_size
    if not gzipped or size < 4:
        return size
    # The last 4 bytes of a gzip member: the uncompressed size modulo 2**32.
    with open(path, "rb") as fh:
        fh.seek(-4, 2)
        isize = int.from_bytes(fh.read(4), "little")
    # A ratio below 1 means the size wrapped past 4 GiB; XML compresses ~10 ×.
    return isize if isize >= size else size * 10


def _root_element(path: Path, gzipped: bool, kind: str) -> str:
    """Return the name of the first element of an XML file, reading at most a few MB."""
    parser: ET.XMLPullParser[ET.Element] = ET.XMLPullParser(events=("start",))
    try:
        with (gzip.open if gzipped else open)(path, "rb") as fh:
            for _ in range(64):  # 64 × 64 KiB: far more than any prolog
                chunk = fh.read(65536)
                if not chunk:
                    break
                parser.feed(chunk)
                for event in parser.read_events():
                    elem = event[-1]
                    if isinstance(elem, ET.Element):  # a "start" event (typeshed types the other kinds too)
                        return elem.tag.rsplit("}", 1)[-1]
    except (ET.ParseError, OSError, EOFError, UnicodeDecodeError) as exc:
        msg = f"{path} is not a {kind} file: it is not readable XML ({exc})."
        raise InputError(msg) from exc
    msg = f"{path} is not a {kind} file: no XML element in its first 4 MB."
    raise InputError(msg)


def _available_memory_bytes() -> int | None:
    """Return MemAvailable of /proc/meminfo, or None where there is none."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def read_network(net_file: Path) -> Network:
    """Return the drivable part of a SUMO network (gzipped or not) as a Network.

    The file is sniffed first (``sniff_network``): a file that is not a SUMO network is
    refused before it is parsed.
    """
    net_file = Path(net_file)
    sniff_network(net_file)
    try:
        return _read_network(net_file)
    except InputError:
        raise
    except Exception as exc:  # sumolib raises bare SAX/Expat errors, KeyErrors on a missing element
        msg = f"{net_file} is not a readable SUMO network: {type(exc).__name__}: {exc}"
        raise InputError(msg) from exc


def _read_network(net_file: Path) -> Network:
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=False, withPrograms=True)
    has_geo = bool(net.hasGeoProj())
    rows = []
    successors: dict[str, set[str]] = {}
    minor_turns: set[tuple[str, str]] = set()
    for edge in net.getEdges():
        if edge.getFunction() == "internal" or not edge.allows(VCLASS):
            continue
        lanes = sum(1 for lane in edge.getLanes() if lane.allows(VCLASS))
        shape = edge.getShape()
        mid = _midpoint(shape)
        if has_geo:
            lonlat = [net.convertXY2LonLat(x, y) for x, y in shape]
            lon, lat = net.convertXY2LonLat(*mid)
        else:
            lonlat = [(float(x), float(y)) for x, y in shape]
            lon, lat = mid
        rows.append({
            "edge_id": edge.getID(),
            "from_node": edge.getFromNode().getID(),
            "to_node": edge.getToNode().getID(),
            "length_m": float(edge.getLength()),
            "speed_limit_mps": float(edge.getSpeed()),
            "lanes": lanes,
            "priority": int(edge.getPriority()),
            "type": edge.getType(),
            "name": edge.getName() or "",
            # traffic_light, traffic_light_unregulated, traffic_light_right_on_red
            "signalised": edge.getToNode().getType().startswith("traffic_light"),
            "lon": float(lon),
            "lat": float(lat),
            "shape_lonlat": lonlat,
        })
        successors[edge.getID()] = {
            to.getID() for to, conns in edge.getOutgoing().items()
            if to.allows(VCLASS) and any(c.getFromLane().allows(VCLASS) for c in conns)
        }
        for to, conns in edge.getOutgoing().items():
            states = [c.getState() for c in conns if c.getFromLane().allows(VCLASS) and not c.getTLSID()]
            # SUMO's MSLink::havePriority: an uppercase state (M major, O off) has priority
            if states and not any(state.isupper() for state in states):
                minor_turns.add((edge.getID(), to.getID()))
    if not rows:
        msg = f"{net_file} has no edge that a passenger car may use."
        raise InputError(msg)
    edges = pd.DataFrame(rows).set_index("edge_id")
    known = set(edges.index)
    successors = {e: {s for s in succ if s in known} for e, succ in successors.items()}
    minor = frozenset((a, b) for a, b in minor_turns if a in known and b in known)
    red_wait = {turn: wait for turn, wait in signal_red_waits(net).items() if turn[0] in known and turn[1] in known}
    return Network(net_file=net_file, edges=edges, successors=successors, has_geo=has_geo, minor_turns=minor,
                   signal_red_wait_s=red_wait)


def signal_red_waits(net: Any) -> dict[tuple[str, str], float]:
    """Return each signalised turn's mean wait for the red at a random arrival, in s (SUMO meso's rule).

    ``net`` is a sumolib network read with its programmes. A link's red runs (states
    ``r`` and ``u``, wrapping round the cycle) of durations r_i give Σ r_i² ÷ (2 × cycle);
    the first programme of a signal counts, and a turn over several lanes takes the mean
    of its links. Signals without a programme are left out.
    """
    waits: dict[tuple[str, str], list[float]] = {}
    for tls in net.getTrafficLights():
        programs = tls.getPrograms()
        if not programs:
            continue
        phases = [(float(phase.duration), phase.state) for phase in next(iter(programs.values())).getPhases()]
        cycle_s = sum(duration for duration, _ in phases)
        if cycle_s <= 0:
            continue
        for in_lane, out_lane, index in tls.getConnections():
            red = [(duration, index < len(state) and state[index] in "ru") for duration, state in phases]
            waits.setdefault((in_lane.getEdge().getID(), out_lane.getEdge().getID()), []).append(
                _red_wait_s(red, cycle_s))
    return {turn: float(np.mean(values)) for turn, values in waits.items()}


def _red_wait_s(red: list[tuple[float, bool]], cycle_s: float) -> float:
    """Return Σ (red run)² ÷ (2 × cycle) over a cycle of (duration, is red) phases, wrapping round."""
    if all(is_red for _, is_red in red):
        return cycle_s / 2
    first_green = next(i for i, (_, is_red) in enumerate(red) if not is_red)
    squares, run = 0.0, 0.0
    for duration, is_red in [*red[first_green:], *red[:first_green], (0.0, False)]:
        if is_red:
            run += duration
        else:
            squares, run = squares + run * run, 0.0
    return squares / (2 * cycle_s)


def _midpoint(shape: list[tuple[float, float]]) -> tuple[float, float]:
    """Return the point halfway along a polyline."""
    pts = np.asarray(shape, dtype=float)
    if len(pts) == 1:
        return float(pts[0, 0]), float(pts[0, 1])
    seg = np.hypot(*np.diff(pts, axis=0).T)
    half = seg.sum() / 2
    i = int(np.searchsorted(np.cumsum(seg), half))
    i = min(i, len(seg) - 1)
    before = np.cumsum(seg)[i] - seg[i]
    t = (half - before) / seg[i] if seg[i] > 0 else 0.0
    p = pts[i] + t * (pts[i + 1] - pts[i])
    return float(p[0]), float(p[1])


def osm_to_network(osm_file: Path, net_file: Path, *, timeout_s: float = 1800.0) -> Path:
    """Build a SUMO network from an OpenStreetMap extract with netconvert; return its path.

    Roads a passenger car may use, signals where OSM marks them, geo-referenced (UTM),
    with the settings SUMO's own OSM import (osmBuild.py / osmWebWizard) recommends:
    ramps guessed, junction clusters joined, roundabouts guessed, geometry simplified.
    Written under a temporary name and renamed, so a failed build leaves nothing.
    """
    osm_file = Path(osm_file)
    if not osm_file.exists():
        msg = f"OpenStreetMap file {osm_file} does not exist."
        raise InputError(msg)
    net_file = Path(net_file)
    net_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = net_file.with_name(net_file.name + ".part.net.xml")
    typemap = sumo_home() / "data" / "typemap" / "osmNetconvert.typ.xml"
    command = [
        sumo_binary("netconvert"),
        "--osm-files", str(osm_file),
        "--type-files", str(typemap),
        "--output-file", str(tmp),
        "--keep-edges.by-vclass", VCLASS,
        "--remove-edges.isolated", "true",
        "--geometry.remove", "true",
        "--roundabouts.guess", "true",
        "--ramps.guess", "true",
        "--junctions.join", "true",
        "--tls.guess-signals", "true",
        "--tls.discard-simple", "true",
        "--tls.join", "true",
        "--tls.default-type", "actuated",
        "--output.street-names", "true",
        "--output.original-names", "true",
        "--proj.utm", "true",
        "--no-warnings", "true",
    ]
    out = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, check=False)
    if out.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        msg = f"netconvert could not build a network from {osm_file}:\n{out.stderr[-3000:]}"
        raise InputError(msg)
    tmp.replace(net_file)
    return net_file


def write_speed_patched_network(net_file: Path, new_speed_mps: dict[str, float], out_file: Path) -> Path:
    """Write a copy of ``net_file`` whose named edges have new lane speed limits.

    The XML is edited in place (lane ``speed`` attributes), so everything else —
    signals, connections, geo-reference — stays as netconvert wrote it and the
    file opens in sumo-gui and netedit. Written under a temporary name and renamed.
    """
    net_file, out_file = Path(net_file), Path(out_file)
    opener = gzip.open if net_file.suffix == ".gz" else open
    with opener(net_file, "rb") as fh:
        tree = ET.parse(fh)
    for edge in tree.getroot().iter("edge"):
        speed = new_speed_mps.get(edge.get("id", ""))
        if speed is None:
            continue
        for lane in edge.iter("lane"):
            lane.set("speed", f"{speed:.2f}")
    with atomic_path(out_file) as tmp, (gzip.open if out_file.suffix == ".gz" else open)(tmp, "wb") as fh:
        tree.write(fh, encoding="utf-8", xml_declaration=True)
    return out_file


def fill_trip_end_points(trips: pd.DataFrame, network: Network) -> pd.DataFrame:
    """Return ``trips`` with origin/destination lon/lat, taken from the route where missing.

    A trip without recorded end points starts at the start of its first edge and ends
    at the end of its last edge.
    """
    columns = ["origin_lon", "origin_lat", "destination_lon", "destination_lat"]
    trips = trips.copy()
    if all(c in trips.columns for c in columns) and not trips[columns].isna().any().any():
        return trips
    shapes = network.edges["shape_lonlat"]
    first, last = first_and_last(trips["edges"])
    start = pd.Series(first, index=trips.index).map(lambda e: shapes.at[e][0])
    end = pd.Series(last, index=trips.index).map(lambda e: shapes.at[e][-1])
    fill = {
        "origin_lon": start.map(lambda p: p[0]), "origin_lat": start.map(lambda p: p[1]),
        "destination_lon": end.map(lambda p: p[0]), "destination_lat": end.map(lambda p: p[1]),
    }
    for column, values in fill.items():
        trips[column] = trips[column].fillna(values) if column in trips.columns else values.astype(float)
    return trips
