"""The twin city: a synthetic city with known truth, simulated in SUMO meso.

Every later stage is measured against it. Hidden zones (k-means on edge midpoints)
hold population and jobs; a gravity model with a weekday time-of-day profile gives
the hourly OD matrix (AM trips toward the work zones, PM back); each origin-edge /
destination-edge pair has 1-3 routes with true shares (shortest paths under
perturbed free-flow costs). Each weekday is its own Poisson draw of that demand,
simulated in SUMO meso with true supply parameters that differ from SUMO's
defaults. The city then sees what a real one would: a Bernoulli sample of probe
trips (with a few abnormal ones, as real probe data has), hourly counts on a
dozen busy main-road links, and the network. The truth is kept beside it.

The truth lies outside trajcal's model class by default (:func:`outside_model_class`
says why): drivers reroute en route, minor links cost time, speeds spread, a share of
the trips are trucks (a second, longer and slower vehicle type), and the truth may be
simulated with SUMO's microscopic model instead of meso. trajcal calibrates one vehicle
type in meso, so no point of its parameter space reproduces this truth, as none
reproduces a real city's.

Layout written by `build_twin`::

    out_dir/input/   trips.parquet, counts.parquet, network.net.xml
    out_dir/truth/   od_flow.parquet, path_flow.parquet, link_flow.parquet,
                     zones.parquet, trips.parquet, parameters.json,
                     congestion.json, routes/day{d}.rou.xml
"""

from __future__ import annotations

import datetime as dt
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from sklearn.cluster import KMeans

from calibration import io
from calibration import parameters as param_space
from calibration.network import Network, bundled_network, read_network
from calibration.simulation import run_simulation, sumo_version
from calibration.twin_gps import GpsTraceSpec, write_twin_gps

MPH_MPS = 0.44704
SLOW_LIMIT_MPS = 5 * MPH_MPS  # below: parking search (the method's cleaning rule)
FAST_LIMIT_MPS = 100 * MPH_MPS  # above: GPS drift
HOUR_S = 3600.0
DAY_S = 86_400.0

# The method's default time-of-day intervals, in hours; congestion is reported on them.
CONGESTION_INTERVALS_H: tuple[tuple[int, int], ...] = (
    (0, 7), (7, 10), (10, 15), (15, 19), (19, 22), (22, 24),
)
AM_PEAK, MIDDAY, PM_PEAK = 1, 2, 3  # indices into CONGESTION_INTERVALS_H

# --- the truth ---------------------------------------------------------------------------
# True supply parameters of the passenger cars: the seven trajcal calibrates by default
# all differ from SUMO 1.28's defaults (tauff 1.13, taufj 1.13, taujf 1.73, taujj 1.4, tls
# penalty 0, speedFactor 1.0, minGap 2.5) and lie inside PARAMETER_SPACE, so a calibration
# that starts from the defaults has somewhere to go. The signal penalty is the one that
# shapes congestion: it both delays every crossing and scales a signal's flow by its
# green share (1 - penalty × red share); at 0 the network never congests, at 0.8 it
# gridlocks before both peaks congest.
MODEL_CLASS_PARAMETERS: dict[str, param_space.ParameterValue] = {
    "meso_tauff": 1.4,
    "meso_taufj": 1.4,
    "meso_taujf": 2.1,
    "meso_taujj": 1.8,
    "meso_tls_penalty": 0.5,
    "speed_factor": 0.9,
    "min_gap": 3.0,
}
# What a real city adds and the default calibration leaves at SUMO's defaults: drivers
# who reroute en route on the current travel times (30 %, every 5 minutes), a fixed time
# penalty on minor links, and a wider spread of the drivers' speed factors.
TRUE_PARAMETERS: dict[str, param_space.ParameterValue] = MODEL_CLASS_PARAMETERS | {
    "meso_minor_penalty": 0.5,
    "speed_dev": 0.2,
    "rerouting_probability": 0.3,
    "rerouting_period": 300.0,
}
CAR_TYPE = "DEFAULT_VEHTYPE"  # SUMO's default type, the one the adapter redefines from θ
TRUCK_TYPE = "truck"
# The trucks: a second vehicle type, twice a car's length (outside the length bounds of
# PARAMETER_SPACE) and slower (top speed 80 km/h, 80 % of the limit, slow to accelerate).
TRUCK_ATTRIBUTES: dict[str, float | str] = {
    "vClass": "truck", "guiShape": "truck", "length": 12.0, "minGap": 3.0,
    "maxSpeed": round(80 / 3.6, 2), "speedFactor": 0.8, "speedDev": 0.05, "accel": 0.8,
    "decel": 4.0,
}
_TRUCK_KEYS = {"vClass", "guiShape", "color", "length", "width", "minGap", "maxSpeed", "speedFactor",
               "speedDev", "accel", "decel", "emergencyDecel", "sigma", "tau", "carFollowModel"}
TRUCK_SHARE = 0.08  # of the trips, on every path and at every hour

# Hourly departure profiles of the three trip purposes (relative weights, hour 0..23)
# and each purpose's share of the day. Commuting is home→work in the morning and back
# in the evening; "other" trips (shopping, business, school runs) are symmetric between
# zones and carry most of both peaks. Measured on Adlershof with
# benchmarks/bench_twin_congestion.py: with commuting as most of the peaks, only one peak
# congested (the direction whose signals saturate first) and the other stayed free until
# the first gridlocked; with symmetric peaks the evening (origins packed in the work
# zones, 4 busy hours) still saturated first, so the morning peak is the sharper and
# higher of the two. With rerouting drivers in the truth the evening found its way round
# its bottlenecks (PM / midday time loss 1.3-1.7 at 48,000-64,000 a day, one day each),
# so the other trips' 15-19 h weights are a sixth higher than the fixed-route design's.
_PROFILE_HOME_TO_WORK = np.array([
    0, 0, 0, 0, 0.2, 1, 3, 12, 13, 10, 2.5, 1.5, 1, 1, 1, 1, 1, 1, 0.8, 0.5, 0.3, 0.2, 0.1, 0.1,
])
_PROFILE_WORK_TO_HOME = np.array([
    0.1, 0, 0, 0, 0, 0, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.0, 1.2, 7, 10, 11, 8, 2.5, 1.5, 1,
    0.5, 0.3,
])
_PROFILE_OTHER = np.array([
    0.6, 0.3, 0.2, 0.2, 0.3, 0.8, 2.5, 12, 14, 12, 4.5, 4.5, 4.5, 4.5, 4.5, 7, 11.5, 13, 9.5,
    4, 3, 2, 1.2, 0.8,
])
_PURPOSE_SHARE = {"home_to_work": 0.08, "work_to_home": 0.08, "other": 0.84}
_WORK_ZONE_SHARE = 0.25  # share of zones that are work zones (jobs, few residents)
_DETERRENCE_M = 1500.0  # gravity deterrence exp(-d / _DETERRENCE_M), zone centroid distance
_ROUTE_NOISE_SIGMA = 0.35  # log-normal perturbation of edge costs for alternative routes
_ROUTE_DRAWS = 5  # perturbed shortest-path draws per origin edge (the first unperturbed)
_ROUTE_MAX_DETOUR = 1.5  # an alternative may cost at most this times the shortest
_ROUTE_SHARE_ALPHA = np.array([4.0, 2.0, 1.0])  # Dirichlet weights of route shares
_TURN_COST_S = 2.0  # per-edge cost so that routes do not zig-zag through side streets
_U_TURN_COST_S = 60.0  # drivers turn around only when there is no other way
_ACCESS_MIN_LENGTH_M = 30.0  # a vehicle must fit on its departure edge
_ACCESS_PRIORITIES = (4, 5, 6)  # residential, unclassified, tertiary (OSM import priorities)
_COUNT_MIN_PRIORITY = 7  # secondary and primary roads
_COUNT_SPACING_M = 300.0  # first try; halved until enough count links are found

# The demo city: 57,000 trips a day, seed 2 (zones and work zones); the jam city the
# same at 64,000. Chosen with benchmarks/bench_twin_congestion.py on the truth outside
# the model class (day 0 alone: SUMO ran 6-7 minutes a day on a machine shared six
# ways). Demo: time loss from the scheduled departure (insertion wait included) at 2.6
# (AM) and 3.6 (PM) × midday, SUMO's on-road time loss 1.7 and 2.2 ×, mean insertion
# delay 20 s, 3.6 % of the probe trips below 5 mph, every trip arriving. Jam: 7.0 % of
# the probe trips below 5 mph, mean insertion delay 89 s, on-road time loss 2.1 and
# 2.3 × midday, no teleport, every trip arriving. Other seeds put one peak's bottleneck
# much closer to the other's cliff (see docs/benchmarks.md).
DEMO_TRIPS_PER_DAY = 57_000.0
DEMO_SEED = 2
JAM_TRIPS_PER_DAY = 64_000.0


class TwinSpec(BaseModel):
    """What twin city to build: demand level, days, probes, counts and the true parameters.

    ``TwinSpec()`` is the demo preset; ``TwinSpec.small()`` the one for tests.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    trips_per_day: float = Field(DEMO_TRIPS_PER_DAY, gt=0,
                                 description="expected full-scale trips of an average weekday")
    # Two weeks: a city has weeks of probe data (the weekly flow reads four). With one
    # week the calibrated AM peak came out 5.5-5.8 % short on all four probe draws
    # measured; with two, three of the four had every interval within 5 %
    # (docs/benchmarks.md, "Two weeks of probes").
    n_days: int = Field(10, ge=1, le=60, description="simulated weekdays")
    penetration_rate: float = Field(0.075, gt=0, le=1, description="probe share of completed trips")
    probe_length_bias: float = Field(
        0.0, ge=0, le=3,
        description="a trip's chance of being a probe grows as (route length / mean) ** bias; 0: uniform")
    n_zones: int = Field(10, ge=2, le=60, description="hidden zones")
    access_edges_per_zone: int = Field(4, ge=1, description="origin/destination edges per zone")
    max_routes_per_pair: int = Field(3, ge=1, le=3,
                                     description="routes per origin/destination edge pair")
    n_count_links: int = Field(12, ge=0, description="counted links")
    abnormal_share: float = Field(0.005, ge=0, le=0.5, description="abnormal share of probes")
    min_abnormal: int = Field(5, ge=0, description="at least this many abnormal probes")
    gps_noise_m: float = Field(5.0, ge=0, description="std. dev. of origin/destination points, m")
    gps: GpsTraceSpec = Field(default_factory=GpsTraceSpec, description="the probes' raw GPS (calibration.twin_gps)")
    seed: int = Field(DEMO_SEED, ge=0)
    probe_seed: int | None = Field(
        None, ge=0,
        description="seed of the probe draw alone; None: ``seed``. Another value keeps the city, its "
                    "days and counts and draws other probes (how much one sample sways a calibration)")
    # --- the truth: what SUMO simulates the city with (outside the model class by default)
    true_parameters: dict[str, float | int | str | bool] = Field(
        default_factory=lambda: dict(TRUE_PARAMETERS),
        description="supply parameters of the cars, by trajcal name (calibration.parameters)")
    truck_share: float = Field(TRUCK_SHARE, ge=0, lt=1,
                               description="share of the trips driven by trucks, a second vehicle type")
    truck_attributes: dict[str, float | str] = Field(
        default_factory=lambda: dict(TRUCK_ATTRIBUTES), description="SUMO vType attributes of the trucks")
    microscopic: bool = Field(
        False, description="simulate the truth with SUMO's microscopic model instead of meso "
                           "(the strongest test of a meso calibration; minutes per day, not seconds)")
    start_date: dt.date = Field(dt.date(2024, 3, 4), description="first weekday (a Monday)")
    network: Path | None = Field(None, description="SUMO network; None: bundled Berlin-Adlershof")
    timeout_s: float = Field(600.0, gt=0, description="wall-clock limit of each day's SUMO run")

    @field_validator("true_parameters")
    @classmethod
    def _check_parameters(cls, value: dict[str, Any]) -> dict[str, Any]:
        param_space.check_values(value)
        return value

    @field_validator("truck_attributes")
    @classmethod
    def _check_truck(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(value) - _TRUCK_KEYS)
        if unknown:
            msg = f"truck_attributes: unknown vType attribute(s) {unknown}; known: {sorted(_TRUCK_KEYS)}."
            raise ValueError(msg)
        for key in ("length", "maxSpeed", "speedFactor", "accel", "decel"):
            if key in value and not float(value[key]) > 0:
                msg = f"truck_attributes: {key} must be positive, got {value[key]!r}."
                raise ValueError(msg)
        return value

    @classmethod
    def small(cls, **overrides: Any) -> TwinSpec:
        """Return the test preset: 6,000 trips a day for 2 days, free-flowing (seconds of SUMO).

        The probe share is twice the demo's so that each time-of-day interval of two days
        still holds a hundred-odd probe trips. Its truth is inside the model class (the
        seven calibrated parameters, cars only, meso): the tests of the method's mechanics
        need a truth the method can represent. The truth options are tested on it with
        overrides (``truck_share``, ``true_parameters``, ``microscopic``).
        """
        values = {"trips_per_day": 6_000.0, "n_days": 2, "n_zones": 8, "access_edges_per_zone": 3,
                  "penetration_rate": 0.15, "timeout_s": 120.0,
                  "true_parameters": dict(MODEL_CLASS_PARAMETERS), "truck_share": 0.0}
        return cls(**(values | overrides))

    @classmethod
    def demo(cls, **overrides: Any) -> TwinSpec:
        """Return the demo preset: a congested city, 10 weekdays (the defaults)."""
        return cls(**overrides)

    @classmethod
    def jam(cls, **overrides: Any) -> TwinSpec:
        """Return the jam preset: the demo city with more demand, queues in both peaks.

        Its peaks hold the trips a GPS trace sees stuck in queues (≥ 5 % of the probe
        trips below 5 mph from their scheduled departure, a mean insertion wait ≥ 30 s)
        and still clear (every trip arrives, few teleports); see JAM_TRIPS_PER_DAY.
        """
        return cls(**({"trips_per_day": JAM_TRIPS_PER_DAY} | overrides))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TwinSpec:
        """Return the preset ``name`` (``small``, ``demo`` or ``jam``) with ``overrides``."""
        presets = {"small": cls.small, "demo": cls.demo, "jam": cls.jam}
        if name not in presets:
            msg = f"unknown twin preset {name!r}; known presets: {', '.join(presets)}."
            raise ValueError(msg)
        return presets[name](**overrides)

    def vehicle_types(self) -> dict[str, dict[str, float | str]]:
        """Return the vehicle types the route files define themselves (the trucks, if any)."""
        return {TRUCK_TYPE: dict(self.truck_attributes)} if self.truck_share > 0 else {}

    def probe_draw_seed(self) -> int:
        """Return the seed of the probe draw and of the abnormal probes."""
        return self.seed if self.probe_seed is None else self.probe_seed

    def network_file(self) -> Path:
        """Return the network file (the bundled one when none is given)."""
        return Path(self.network) if self.network is not None else bundled_network()

    def dates(self) -> list[dt.date]:
        """Return ``n_days`` consecutive weekdays from ``start_date`` on (weekends skipped)."""
        dates, day = [], self.start_date
        while len(dates) < self.n_days:
            if day.weekday() < 5:
                dates.append(day)
            day += dt.timedelta(days=1)
        return dates


def outside_model_class(spec: TwinSpec) -> list[str]:
    """Return why the twin's truth is no point of trajcal's parameter space (empty: it is one).

    trajcal simulates one vehicle type, SUMO's default, in meso, with its attributes and
    the meso options taken from θ ∈ ``PARAMETER_SPACE`` (``calibration.simulation``). A
    truth with a second vehicle type, or simulated in micro, is no such run for any θ.
    """
    reasons = []
    if spec.truck_share > 0:
        reasons.append(f"{spec.truck_share:.0%} of the trips are trucks, a second vehicle type "
                       "(θ describes one, the cars)")
        length = float(spec.truck_attributes.get("length", 0.0))
        bounds = param_space.PARAMETER_SPACE["length"]
        if not bounds.lower <= length <= bounds.upper:
            reasons.append(f"the trucks' length {length:g} m is outside the parameter space's bounds "
                           f"[{bounds.lower:g}, {bounds.upper:g}] m")
        vtype_names = {p.sumo for p in param_space.PARAMETER_SPACE.values() if p.kind == "vtype"}
        beyond = sorted(set(spec.truck_attributes) - vtype_names - {"vClass", "guiShape", "color"})
        if beyond:
            reasons.append(f"the trucks' {', '.join(beyond)} are no parameters of the space")
    if spec.microscopic:
        reasons.append("simulated with SUMO's microscopic model (trajcal calibrates meso)")
    return reasons


@dataclass(frozen=True)
class TwinResult:
    """What `build_twin` gives back: where everything is and how congested the city is.

    Attributes
    ----------
    out_dir : the twin's folder; ``input/`` is what the city has, ``truth/`` the rest.
    trips_file, counts_file, network_file : the city's inputs.
    truth_dir : the known truth.
    congestion : the content of ``truth/congestion.json``.
    n_vehicles : simulated vehicles over all days.
    n_probes, n_abnormal : probe trips in ``trips_file`` and how many are abnormal.
    wall_time_s : time of the whole build.
    """

    spec: TwinSpec
    out_dir: Path
    trips_file: Path
    counts_file: Path
    network_file: Path
    truth_dir: Path
    congestion: dict[str, Any]
    n_vehicles: int
    n_probes: int
    n_abnormal: int
    wall_time_s: float


# --- the city: zones, demand, routes ------------------------------------------------------

@dataclass(frozen=True)
class _City:
    zone_of_edge: pd.Series  # edge id → zone
    zones: pd.DataFrame  # zone: role, population, jobs, x_m, y_m, lon, lat
    access: pd.DataFrame  # edge_id, zone, weight (share of the zone's trips)
    paths: pd.DataFrame  # path_id, origin/destination edge and zone, edges, share
    path_flow: np.ndarray  # (24, n_paths) expected trips per average day


def _local_xy_m(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return equirectangular metres around the mean point (enough for a city)."""
    lat0 = np.deg2rad(np.mean(lat))
    return (np.deg2rad(lon - np.mean(lon)) * 6_371_000 * np.cos(lat0),
            np.deg2rad(lat - np.mean(lat)) * 6_371_000)


def _edge_graph(net: Network) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the edge graph (edge → edge it can turn into) as from/to index arrays.

    The third array marks U-turns (onto the same road in the other direction).
    """
    edges = net.edges
    index = {e: i for i, e in enumerate(edges.index)}
    pairs = [(index[e], index[s]) for e, succ in net.successors.items() for s in sorted(succ)]
    rows, cols = (np.array(v, dtype=np.int64) for v in zip(*pairs, strict=True))
    start, end = edges["from_node"].to_numpy(), edges["to_node"].to_numpy()
    u_turn = (start[rows] == end[cols]) & (end[rows] == start[cols])
    return rows, cols, u_turn


def _strong_component(n: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Return a mask of the edges in the largest strongly connected part of the edge graph."""
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=True, connection="strong")
    return labels == np.bincount(labels).argmax()


def _make_zones(net: Network, spec: TwinSpec, rng: np.random.Generator,
                in_core: np.ndarray) -> tuple[pd.Series, pd.DataFrame, pd.DataFrame]:
    """Return the zone of every edge, the zone table and the access edges."""
    edges = net.edges
    x, y = _local_xy_m(edges["lon"].to_numpy(), edges["lat"].to_numpy())
    km = KMeans(n_clusters=spec.n_zones, n_init=10, random_state=int(rng.integers(2**31)))
    labels = km.fit_predict(np.column_stack([x, y]))
    zone_of_edge = pd.Series(labels, index=edges.index, name="zone")

    n_work = max(2, round(spec.n_zones * _WORK_ZONE_SHARE))
    work = set(rng.choice(spec.n_zones, size=n_work, replace=False).tolist())
    zones = pd.DataFrame({"zone": np.arange(spec.n_zones)})
    zones["role"] = ["work" if z in work else "home" for z in zones["zone"]]
    is_work = zones["role"].eq("work").to_numpy()
    zones["population"] = np.where(is_work, rng.uniform(0.3, 0.8, spec.n_zones),
                                   rng.uniform(1.0, 2.0, spec.n_zones))
    zones["jobs"] = np.where(is_work, rng.uniform(3.0, 5.0, spec.n_zones),
                             rng.uniform(0.2, 0.5, spec.n_zones))
    zones["x_m"] = km.cluster_centers_[:, 0]
    zones["y_m"] = km.cluster_centers_[:, 1]
    zones["lon"] = [edges["lon"][labels == z].mean() for z in zones["zone"]]
    zones["lat"] = [edges["lat"][labels == z].mean() for z in zones["zone"]]

    rows = []
    for z in range(spec.n_zones):
        mask = (labels == z) & in_core & (edges["length_m"].to_numpy() >= _ACCESS_MIN_LENGTH_M)
        # Lower road classes first, arterials only if a zone has nothing else.
        candidates = edges.index[mask & edges["priority"].isin(_ACCESS_PRIORITIES).to_numpy()]
        if len(candidates) < spec.access_edges_per_zone:
            candidates = edges.index[mask]
        if len(candidates) == 0:
            continue
        k = min(spec.access_edges_per_zone, len(candidates))
        chosen = rng.choice(np.asarray(candidates), size=k, replace=False)
        weights = rng.dirichlet(np.full(k, 3.0))
        rows += [(str(e), z, float(w)) for e, w in zip(chosen, weights, strict=True)]
    access = pd.DataFrame(rows, columns=["edge_id", "zone", "weight"])
    if access["zone"].nunique() < 2:
        msg = "the network is too small for a twin: fewer than two zones have an access edge."
        raise ValueError(msg)
    return zone_of_edge, zones, access


def _od_shares(zones: pd.DataFrame, active: np.ndarray) -> np.ndarray:
    """Return the (24, n, n) hourly OD matrix as shares of the day's trips (gravity model)."""
    dx = zones["x_m"].to_numpy()[:, None] - zones["x_m"].to_numpy()[None, :]
    dy = zones["y_m"].to_numpy()[:, None] - zones["y_m"].to_numpy()[None, :]
    deterrence = np.exp(-np.hypot(dx, dy) / _DETERRENCE_M)
    np.fill_diagonal(deterrence, 0.0)  # no intrazonal trips: they would be a few metres
    deterrence *= np.outer(active, active)
    pop, jobs = zones["population"].to_numpy(), zones["jobs"].to_numpy()
    activity = (pop + jobs) / 2
    purposes = {
        "home_to_work": (pop, jobs, _PROFILE_HOME_TO_WORK),
        "work_to_home": (jobs, pop, _PROFILE_WORK_TO_HOME),
        "other": (activity, activity, _PROFILE_OTHER),
    }
    shares = np.zeros((24, len(zones), len(zones)))
    for name, (production, attraction, profile) in purposes.items():
        gravity = np.outer(production, attraction) * deterrence
        shares += (_PURPOSE_SHARE[name] * (profile / profile.sum()))[:, None, None] * (
            gravity / gravity.sum())[None]
    return shares


def _make_routes(net: Network, spec: TwinSpec, rng: np.random.Generator,
                 access: pd.DataFrame) -> pd.DataFrame:
    """Return 1-3 routes per access-edge pair of different zones, with true shares."""
    edges = net.edges
    n = len(edges)
    speed_factor = float(spec.true_parameters.get("speed_factor", 1.0))
    speed = edges["speed_limit_mps"].to_numpy() * speed_factor
    cost_s = edges["length_m"].to_numpy() / speed + _TURN_COST_S
    rows_idx, cols_idx, u_turn = _edge_graph(net)
    index = {e: i for i, e in enumerate(edges.index)}
    names = np.asarray(edges.index)
    origins = [index[e] for e in access["edge_id"]]
    zone_of = dict(zip(access["edge_id"], access["zone"], strict=True))

    found: dict[tuple[int, int], list[tuple[int, ...]]] = {}
    for draw in range(_ROUTE_DRAWS):
        noise = np.ones(n) if draw == 0 else rng.lognormal(0.0, _ROUTE_NOISE_SIGMA, n)
        weight = cost_s[cols_idx] * noise[cols_idx] + _U_TURN_COST_S * u_turn
        graph = csr_matrix((weight, (rows_idx, cols_idx)), shape=(n, n))
        _, pred = dijkstra(graph, directed=True, indices=origins, return_predecessors=True)
        for row, o in enumerate(origins):
            for d in origins:
                if zone_of[names[o]] == zone_of[names[d]] or pred[row, d] < 0:
                    continue
                path = [d]
                while path[-1] != o:
                    path.append(int(pred[row, path[-1]]))
                routes = found.setdefault((o, d), [])
                route = tuple(reversed(path))
                if route not in routes:
                    routes.append(route)

    records = []
    for (o, d), routes in found.items():
        free_flow = np.array([cost_s[list(r)].sum() for r in routes])
        order = np.argsort(free_flow, kind="stable")
        keep = [int(i) for i in order if free_flow[i] <= _ROUTE_MAX_DETOUR * free_flow.min()]
        keep = keep[:spec.max_routes_per_pair]
        shares = np.sort(rng.dirichlet(_ROUTE_SHARE_ALPHA[:len(keep)]))[::-1]
        for rank, (i, share) in enumerate(zip(keep, shares, strict=True)):
            records.append({
                "origin_edge": names[o], "destination_edge": names[d],
                "origin_zone": int(zone_of[names[o]]), "destination_zone": int(zone_of[names[d]]),
                "route_rank": rank, "edges": [str(names[k]) for k in routes[i]],
                "free_flow_time_s": float(free_flow[i]), "share": float(share),
            })
    paths = pd.DataFrame(records)
    paths.insert(0, "path_id", [f"p{i:05d}" for i in range(len(paths))])
    return paths


def _make_city(net: Network, spec: TwinSpec) -> _City:
    """Return the hidden zones, access edges, true paths and true hourly path flows."""
    rng = np.random.default_rng([spec.seed, 0])
    n = len(net.edges)
    rows, cols, _ = _edge_graph(net)
    in_core = _strong_component(n, rows, cols)
    zone_of_edge, zones, access = _make_zones(net, spec, rng, in_core)
    paths = _make_routes(net, spec, rng, access)
    od = _od_shares(zones, zones["zone"].isin(access["zone"]).to_numpy())
    weight = access.set_index("edge_id")["weight"]
    path_share = (paths["share"] * paths["origin_edge"].map(weight)
                  * paths["destination_edge"].map(weight)).to_numpy()
    # Renormalise per zone pair so that every zone pair's OD flow is carried in full.
    pair = paths["origin_zone"].to_numpy() * spec.n_zones + paths["destination_zone"].to_numpy()
    pair_total = pd.Series(path_share).groupby(pair).transform("sum").to_numpy()
    od_of_path = od[:, paths["origin_zone"].to_numpy(), paths["destination_zone"].to_numpy()]
    served_o, served_d = np.divmod(np.unique(pair), spec.n_zones)
    carried = od[:, served_o, served_d].sum()
    path_flow = spec.trips_per_day / carried * od_of_path * (path_share / pair_total)[None, :]
    return _City(zone_of_edge, zones, access, paths, path_flow)


# --- one day -------------------------------------------------------------------------------

def _draw_day(city: _City, spec: TwinSpec, day: int) -> pd.DataFrame:
    """Return the day's vehicles (Poisson draw of the path flows), sorted by departure."""
    rng = np.random.default_rng([spec.seed, 1, day])
    counts = rng.poisson(city.path_flow)
    hour, path = np.nonzero(counts)
    reps = counts[hour, path]
    hour, path = np.repeat(hour, reps), np.repeat(path, reps)
    depart = np.round(hour * HOUR_S + rng.uniform(0.0, HOUR_S, len(hour)), 2)
    order = np.lexsort((path, depart))
    vehicles = pd.DataFrame({"path_index": path[order], "scheduled_depart_s": depart[order]})
    vehicles.insert(0, "vehicle_id", [f"v{i:06d}" for i in range(len(vehicles))])
    # Trucks from a stream of their own: the cars' draw is the same whatever the share.
    truck = np.random.default_rng([spec.seed, 4, day]).uniform(size=len(vehicles)) < spec.truck_share
    vehicles["vehicle_type"] = np.where(truck, TRUCK_TYPE, CAR_TYPE)
    return vehicles


def write_route_file(path: Path, vehicles: pd.DataFrame, path_edges: Sequence[str],
                     vehicle_types: Mapping[str, Mapping[str, float | str]] | None = None) -> Path:
    """Write a SUMO route file: one vehicle per row with its route, by departure.

    A vehicle of ``CAR_TYPE`` (or without a ``vehicle_type`` column) is left untyped, the
    default type that a run's parameters redefine; the others carry ``type=`` and their
    ``<vType>`` (from ``vehicle_types``) opens the file, so it loads on its own.
    """
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>"]
    for type_id, attributes in (vehicle_types or {}).items():
        text = " ".join(f'{k}="{v:g}"' if isinstance(v, float) else f'{k}="{v}"'
                        for k, v in attributes.items())
        lines.append(f'    <vType id="{type_id}" {text}/>')
    types = vehicles["vehicle_type"] if "vehicle_type" in vehicles else pd.Series(CAR_TYPE, vehicles.index)
    for vid, p, depart, vtype in zip(vehicles["vehicle_id"], vehicles["path_index"],
                                     vehicles["scheduled_depart_s"], types, strict=True):
        typed = "" if vtype == CAR_TYPE else f' type="{vtype}"'
        lines.append(f'    <vehicle id="{vid}"{typed} depart="{depart:.2f}">'
                     f'<route edges="{path_edges[p]}"/></vehicle>')
    lines.append("</routes>\n")
    return io.write_text(path, "\n".join(lines))


def _entries(trips: pd.DataFrame) -> pd.DataFrame:
    """Return one row per edge entered: ``edge_id``, ``entry_s`` (exit of the edge before)."""
    # Vehicles never inserted have no route record; a route and its exit times always pair up.
    driven = trips[trips["edges"].map(lambda v: isinstance(v, list) and len(v) > 0)
                   & trips["depart_s"].notna()]
    driven = driven[driven["edges"].map(len) == driven["exit_times_s"].map(len)]
    lengths = driven["edges"].map(len).to_numpy()
    edges = np.concatenate(driven["edges"].to_numpy())
    exits = np.concatenate([np.asarray(v, dtype=float) for v in driven["exit_times_s"]])
    entry = np.empty_like(exits)
    entry[1:] = exits[:-1]
    entry[np.cumsum(lengths) - lengths] = driven["depart_s"].to_numpy()
    return pd.DataFrame({"edge_id": edges, "entry_s": entry})


# --- probes, abnormal trips, counts -----------------------------------------------------------

def _point_on(shape: list[tuple[float, float]], u: float) -> tuple[float, float]:
    """Return the lon/lat at fraction ``u`` of a polyline's length."""
    pts = np.asarray(shape, dtype=float)
    if len(pts) == 1:
        return float(pts[0, 0]), float(pts[0, 1])
    x, y = _local_xy_m(pts[:, 0], pts[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    at = u * cum[-1]
    return float(np.interp(at, cum, pts[:, 0])), float(np.interp(at, cum, pts[:, 1]))


def probe_probability(length_m: np.ndarray, eligible: np.ndarray, penetration_rate: float,
                      bias: float = 0.0) -> np.ndarray:
    """Return each trip's chance of being a probe: ∝ (length / mean length) ** bias, mean = the rate.

    Real connected-car data over-represent long trips (a trip of a few minutes is often
    not recorded at all); the paper's uniform up-sampling baselines jammed for that
    reason. ``bias`` 0 gives every eligible trip ``penetration_rate``. The mean over the
    eligible trips stays ``penetration_rate`` (chances are capped at 1 and the rest
    rescaled); ineligible trips get 0.
    """
    chance = np.zeros(len(length_m))
    if not eligible.any():
        return chance
    length = length_m[eligible]
    mean = np.nanmean(length)
    weight = (np.where(np.isfinite(length), length, mean) / mean) ** bias  # bias 0: all 1, the uniform rate
    p = weight * penetration_rate / weight.mean()
    capped = np.zeros(p.size, dtype=bool)
    while (p > 1).any():  # cap at 1 and share what is left among the others; ends: capped only grows
        capped |= p >= 1
        budget = penetration_rate * p.size - capped.sum()
        p = np.where(capped, 1.0, weight * budget / weight[~capped].sum())
    chance[eligible] = p
    return chance


def _gps_points(net: Network, edges: pd.Series, rng: np.random.Generator,
                noise_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Return noisy lon/lat of a random point on each of ``edges``."""
    shapes = net.edges["shape_lonlat"]
    pts = np.array([_point_on(shapes[e], u) for e, u in zip(edges, rng.uniform(size=len(edges)),
                                                             strict=True)]).reshape(-1, 2)
    metres = rng.normal(0.0, noise_m, size=pts.shape)
    lat0 = np.deg2rad(pts[:, 1])
    lon = pts[:, 0] + np.rad2deg(metres[:, 0] / (6_371_000 * np.cos(lat0)))
    lat = pts[:, 1] + np.rad2deg(metres[:, 1] / 6_371_000)
    return lon, lat


def _make_abnormal(probes: pd.DataFrame, net: Network, spec: TwinSpec) -> pd.DataFrame:
    """Return the probes with a few data errors: GPS drift above 100 mph or a clock that runs back.

    Both are what cleaning drops as physically implausible. A trip that is merely slow is
    not made here: below 5 mph with a drivable route and consistent time stamps is what a
    queue looks like, and cleaning keeps it (see ``calibration.cleaning``).
    """
    rng = np.random.default_rng([spec.probe_draw_seed(), 3])
    probes = probes.copy()
    probes["abnormal"] = ""
    n = min(len(probes), max(spec.min_abnormal, round(spec.abnormal_share * len(probes))))
    if n == 0:
        return probes
    chosen = rng.choice(len(probes), size=n, replace=False)
    kinds = np.where(rng.permutation(n) % 2 == 0, "clock", "fast")
    length = net.edges["length_m"]
    for i, kind in zip(chosen, kinds, strict=True):
        row = probes.iloc[i]
        j = probes.index[i]
        exits = [float(t) for t in row["exit_times_s"]]
        if kind == "clock" and len(exits) >= 2:
            # the logger's clock jumps back a minute: one edge is left before the one before it
            at = int(rng.integers(1, len(exits)))
            exits[at - 1] = exits[at] + 60.0
            probes.at[j, "exit_times_s"] = exits
            probes.at[j, "abnormal"] = kind
            continue
        edge_sum = float(length[row["edges"]].sum())
        duration = float(row["arrival_s"] - row["depart_s"])
        # GPS drift: well above 100 mph on any length measure
        target_s = min(edge_sum, row["route_length_m"]) / rng.uniform(55.0, 75.0)
        factor = target_s / max(duration, 0.1)
        depart = float(row["depart_s"])
        probes.at[j, "exit_times_s"] = [depart + (t - depart) * factor for t in exits]
        probes.at[j, "arrival_s"] = depart + duration * factor
        probes.at[j, "abnormal"] = "fast"
    return probes


def _choose_count_links(net: Network, entries: pd.DataFrame, n_links: int) -> list[str]:
    """Return busy main-road edges, spread out: no two adjacent or closer than the spacing."""
    if n_links == 0:
        return []
    edges = net.edges
    busy = entries.loc[entries["entry_s"] < DAY_S, "edge_id"].value_counts()
    main = set(edges.index[edges["priority"] >= _COUNT_MIN_PRIORITY])
    ranked = [e for e in busy.index if e in main] + [e for e in busy.index if e not in main]
    x, y = _local_xy_m(edges["lon"].to_numpy(), edges["lat"].to_numpy())
    xy = pd.DataFrame({"x": x, "y": y}, index=edges.index)
    spacing = _COUNT_SPACING_M
    while True:
        chosen: list[str] = []
        for e in ranked:
            near = any(np.hypot(*(xy.loc[e] - xy.loc[c])) < spacing for c in chosen)
            adjacent = any(e in net.successors.get(c, ()) or c in net.successors.get(e, ())
                           for c in chosen)
            if not near and not adjacent:
                chosen.append(e)
            if len(chosen) == n_links:
                return chosen
        if spacing < 1.0:
            return chosen
        spacing /= 2


# --- congestion ------------------------------------------------------------------------------

def congestion_report(trips: pd.DataFrame) -> dict[str, Any]:
    """Return time loss, insertion delay, slow trips, teleports and throughput by interval and hour.

    ``trips`` is the truth trip table (all days); a trip belongs to the interval of its
    scheduled departure. Means are over arrived trips; ``trips_per_day`` over the days.
    Per interval (and over the day):

    * ``mean_time_loss_s`` — SUMO's time loss on the road (insertion wait excluded);
    * ``mean_depart_delay_s`` — the wait to get onto the first edge (SUMO's departDelay);
      ``mean_delay_from_schedule_s`` the two together, the delay a GPS trace records;
    * ``mean_travel_time_s`` — from insertion; ``mean_travel_time_from_schedule_s`` from
      the scheduled departure, as a GPS trace records a trip (insertion wait included);
    * ``slow_trip_share`` / ``slow_probe_share`` — arrived trips / normal probe trips whose
      speed from the scheduled departure (route length over arrival − scheduled departure)
      is below 5 mph, the queued trips the paper's cleaning rule would drop;
    * ``teleports`` per day of the interval's trips, ``throughput``.
    """
    n_days = trips["day"].nunique()
    probe = trips["is_probe"] if "is_probe" in trips else pd.Series(False, index=trips.index)
    if "abnormal" in trips:
        probe = probe & trips["abnormal"].fillna("").eq("")
    slow = trips["schedule_speed_mps"] < SLOW_LIMIT_MPS

    def figures(group: pd.DataFrame) -> dict[str, float]:
        arrived = group[group["arrived"]]
        probes = arrived[probe[arrived.index]]
        return {
            "trips_per_day": len(group) / n_days,
            "mean_time_loss_s": float(arrived["time_loss_s"].mean()),
            "mean_depart_delay_s": float(arrived["depart_delay_s"].mean()),
            "mean_delay_from_schedule_s": float((arrived["time_loss_s"] + arrived["depart_delay_s"]).mean()),
            "mean_travel_time_s": float(arrived["travel_time_s"].mean()),
            "mean_travel_time_from_schedule_s": float(
                (arrived["arrival_s"] - arrived["scheduled_depart_s"]).mean()),
            "slow_trip_share": float(slow[arrived.index].mean()) if len(arrived) else float("nan"),
            "slow_probe_share": float(slow[probes.index].mean()) if len(probes) else float("nan"),
            "n_probes": int(len(probes)),
            "teleports": float(group["teleports"].sum()) / n_days,
            "throughput": float(group["arrived"].mean()) if len(group) else float("nan"),
        }

    hour = (trips["scheduled_depart_s"] // HOUR_S).astype(int)
    intervals = []
    for begin_h, end_h in CONGESTION_INTERVALS_H:
        in_interval = trips[(hour >= begin_h) & (hour < end_h)]
        intervals.append({"begin_h": begin_h, "end_h": end_h} | figures(in_interval))
    hourly = [{"hour": int(h)} | figures(group) for h, group in trips.groupby(hour)]
    midday = intervals[MIDDAY]["mean_time_loss_s"]
    midday_from_schedule = intervals[MIDDAY]["mean_delay_from_schedule_s"]
    return {
        "intervals": intervals,
        "ratio_am_peak_to_midday": intervals[AM_PEAK]["mean_time_loss_s"] / midday,
        "ratio_pm_peak_to_midday": intervals[PM_PEAK]["mean_time_loss_s"] / midday,
        "ratio_am_peak_to_midday_from_schedule": (
            intervals[AM_PEAK]["mean_delay_from_schedule_s"] / midday_from_schedule),
        "ratio_pm_peak_to_midday_from_schedule": (
            intervals[PM_PEAK]["mean_delay_from_schedule_s"] / midday_from_schedule),
        "day": figures(trips),
        "throughput": float(trips["arrived"].mean()),
        "hourly": hourly,
    }


# --- the build -----------------------------------------------------------------------------

def build_twin(spec: TwinSpec, out_dir: Path, *, progress: Callable[[str], None] | None = None,
               workers: int = 1) -> TwinResult:
    """Return the twin city built in ``out_dir``: inputs a city would have, and the truth.

    Parameters
    ----------
    spec : what to build; the same spec gives the same twin.
    progress : called with a short message as the build goes (one per simulated hour of
        each day); called from worker threads, one at a time.
    workers : days simulated side by side (each is a SUMO process); the output does not
        depend on it.

    Raises
    ------
    SimulationError
        A day's SUMO run failed or ran past ``spec.timeout_s``.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    input_dir, truth_dir = out_dir / "input", out_dir / "truth"
    lock = threading.Lock()

    def say(message: str) -> None:
        if progress is not None:
            with lock:
                progress(message)

    source = spec.network_file()
    net = read_network(source)
    name = "network.net.xml.gz" if source.suffix == ".gz" else "network.net.xml"
    network_file = input_dir / name
    with io.atomic_path(network_file) as tmp:
        shutil.copyfile(source, tmp)
    say(f"network: {len(net.edges)} drivable edges")

    city = _make_city(net, spec)
    say(f"demand: {spec.trips_per_day:,.0f} trips/day over {len(city.zones)} zones, "
        f"{len(city.paths)} true paths")
    path_edges = [" ".join(e) for e in city.paths["edges"]]
    dates = spec.dates()
    for stale in (truth_dir / "routes").glob("day*.rou.xml"):  # of an earlier build here
        stale.unlink()
    plans, route_files = [], []
    for day in range(spec.n_days):
        vehicles = _draw_day(city, spec, day)
        plans.append(vehicles)
        route_files.append(write_route_file(truth_dir / "routes" / f"day{day}.rou.xml",
                                            vehicles, path_edges, spec.vehicle_types()))

    def simulate(day: int) -> tuple[pd.DataFrame, dict[str, float]]:
        label = f"day {day + 1}/{spec.n_days} ({dates[day]}, {len(plans[day]):,} trips)"
        last_hour = [-1]

        def on_step(t: float) -> None:
            if int(t // HOUR_S) > last_hour[0]:
                last_hour[0] = int(t // HOUR_S)
                say(f"{label}: simulated {last_hour[0]:02d}:00")

        result = run_simulation(network_file, [route_files[day]], parameters=spec.true_parameters,
                                seed=spec.seed * 1000 + day, timeout_s=spec.timeout_s,
                                progress=on_step, microscopic=spec.microscopic, log_teleports=True)
        say(f"{label}: done in {result.summary['wall_time_s']:.1f} s, "
            f"throughput {result.throughput:.2%}")
        teleports = result.teleports.groupby("vehicle_id").size().rename("teleports")
        trips = result.trips.drop(columns="vehicle_type").merge(teleports, on="vehicle_id", how="left")
        trips["teleports"] = trips["teleports"].fillna(0).astype(int)
        return trips, result.summary

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = [pool.submit(simulate, day) for day in range(spec.n_days)]
        try:
            outcomes = [future.result() for future in futures]
        except BaseException:
            for future in futures:  # days not started yet need not run
                future.cancel()
            raise

    days_truth, probe_tables, link_tables, day_summaries = [], [], [], []
    for day, ((sim, summary), plan) in enumerate(zip(outcomes, plans, strict=True)):
        trips = plan.merge(sim, on="vehicle_id", how="left", validate="one_to_one")
        trips["arrived"] = trips["arrived"].fillna(False).astype(bool)
        trips.insert(0, "day", day)
        trips.insert(1, "date", dates[day])
        path = city.paths.iloc[trips["path_index"].to_numpy()]
        trips["path_id"] = path["path_id"].to_numpy()
        trips["origin_zone"] = path["origin_zone"].to_numpy()
        trips["destination_zone"] = path["destination_zone"].to_numpy()
        trips["teleports"] = trips["teleports"].fillna(0).astype(int)
        trips["reroute_count"] = trips["reroute_count"].fillna(0).astype(int)
        trips["rerouted"] = _rerouted(trips["edges"], path["edges"])
        trips["schedule_speed_mps"] = _schedule_speed_mps(trips, net)

        entries = _entries(trips)
        entries["day"] = day
        link_tables.append(entries)

        # The probe draw has a seed of its own so that one city can be sampled again.
        rng = np.random.default_rng([spec.probe_draw_seed(), 2, day])
        eligible = (trips["arrived"] & (trips["depart_s"] < DAY_S)).to_numpy()
        chance = probe_probability(trips["route_length_m"].to_numpy(float), eligible, spec.penetration_rate,
                                   spec.probe_length_bias)
        trips["is_probe"] = eligible & (rng.uniform(size=len(trips)) < chance)
        probes = trips[trips["is_probe"]].copy()
        # A GPS trace starts when the trip does: a car waiting to get onto a full first
        # edge (SUMO's depart delay) is already on its way, so the probe's trip starts at
        # the scheduled departure and its travel time holds the wait. Starting it at
        # SUMO's insertion instead hands the method a demand already metered by the
        # queues, which then re-forms too little of them (measured: AM mean travel time
        # 127 s against 135 s for the probes up-sampled at their scheduled times).
        probes["depart_s"] = probes["scheduled_depart_s"]
        probes["trip_id"] = "d" + str(day) + "_" + probes["vehicle_id"]
        probes["origin_lon"], probes["origin_lat"] = _gps_points(
            net, probes["edges"].map(lambda v: v[0]), rng, spec.gps_noise_m)
        probes["destination_lon"], probes["destination_lat"] = _gps_points(
            net, probes["edges"].map(lambda v: v[-1]), rng, spec.gps_noise_m)
        probe_tables.append(probes)
        days_truth.append(trips)
        day_congestion = congestion_report(trips)
        day_summaries.append({
            "day": day, "date": dates[day].isoformat(), "trips": len(trips),
            "arrived": int(trips["arrived"].sum()), "throughput": float(trips["arrived"].mean()),
            "teleports": summary.get("teleports", 0.0), "wall_time_s": summary["wall_time_s"],
            "mean_time_loss_s": float(trips.loc[trips["arrived"], "time_loss_s"].mean()),
            "interval_time_loss_s": [i["mean_time_loss_s"] for i in day_congestion["intervals"]],
            "mean_depart_delay_s": day_congestion["day"]["mean_depart_delay_s"],
            "slow_trip_share": day_congestion["day"]["slow_trip_share"],
            "rerouted_share": float(trips.loc[trips["arrived"], "rerouted"].mean()),
            "ratio_am_peak_to_midday": day_congestion["ratio_am_peak_to_midday"],
            "ratio_pm_peak_to_midday": day_congestion["ratio_pm_peak_to_midday"],
        })

    probes = _make_abnormal(pd.concat(probe_tables, ignore_index=True), net, spec)
    truth = pd.concat(days_truth, ignore_index=True)
    truth = truth.merge(probes[["day", "vehicle_id", "trip_id", "abnormal",
                                "arrival_s"]].rename(columns={"arrival_s": "observed_arrival_s"}),
                        on=["day", "vehicle_id"], how="left")
    truth["abnormal"] = truth["abnormal"].fillna("")
    # Congestion alone pushes some real trips below 5 mph; the cleaning rule drops them
    # too, so the truth says which trips, as the city sees them, break the speed limits.
    observed = truth["observed_arrival_s"].fillna(truth["arrival_s"])
    truth["outside_speed_limits"] = truth["arrived"] & _outside_speed_limits(
        truth["edges"], truth["scheduled_depart_s"], observed, net)

    entries = pd.concat(link_tables, ignore_index=True)
    entries["interval"] = (entries["entry_s"] // HOUR_S).astype(int)
    link_flow = (entries.groupby(["edge_id", "day", "interval"]).size()
                 .rename("entries").reset_index())
    link_flow["begin_s"] = link_flow["interval"] * HOUR_S
    link_flow["end_s"] = link_flow["begin_s"] + HOUR_S
    count_links = _choose_count_links(net, entries, spec.n_count_links)
    counts = _counts(link_flow, count_links, spec.n_days)
    say(f"probes: {len(probes):,} ({int((probes['abnormal'] != '').sum())} abnormal); "
        f"counts on {len(count_links)} links")

    # --- the city's inputs
    trips_file = io.write_trips(input_dir / "trips.parquet", probes.sort_values(
        ["date", "depart_s", "trip_id"]).reset_index(drop=True))
    counts_file = io.write_counts(input_dir / "counts.parquet", counts)
    if spec.gps.enabled:  # the same probe trips as raw GPS fixes, for a calibration from GPS
        write_twin_gps(io.read_trips(trips_file), network_file, input_dir / "gps_points.parquet", spec.gps,
                       probe_seed=spec.probe_draw_seed())
        say(f"GPS: fixes every {spec.gps.interval_s:g} s (noise {spec.gps.noise_m:g} m) in input/gps_points.parquet")

    # --- the truth
    flows = _truth_flows(city, plans, spec.n_days)
    io.write_table(truth_dir / "path_flow.parquet", flows)
    od_flow = (flows.groupby(["interval", "begin_s", "end_s", "origin_zone", "destination_zone"],
                             as_index=False)[["trips", "trips_realised"]].sum())
    io.write_table(truth_dir / "od_flow.parquet", od_flow)
    io.write_table(truth_dir / "link_flow.parquet",
                   link_flow[["edge_id", "day", "interval", "begin_s", "end_s", "entries"]])
    zones = city.zone_of_edge.rename_axis("edge_id").reset_index()
    zones["is_access"] = zones["edge_id"].isin(city.access["edge_id"])
    io.write_table(truth_dir / "zones.parquet", zones)
    columns = ["day", "date", "vehicle_id", "path_id", "origin_zone", "destination_zone",
               "scheduled_depart_s", "depart_s", "arrival_s", "travel_time_s", "time_loss_s",
               "depart_delay_s", "route_length_m", "arrived", "is_probe", "trip_id", "abnormal",
               "outside_speed_limits", "vehicle_type", "reroute_count", "rerouted", "teleports",
               "schedule_speed_mps"]
    io.write_table(truth_dir / "trips.parquet", truth[columns])

    congestion = congestion_report(truth) | {"days": day_summaries}
    io.write_json(truth_dir / "congestion.json", congestion)
    io.write_json(truth_dir / "parameters.json", {
        "true_parameters": spec.true_parameters,
        "sumo_defaults": param_space.defaults(list(spec.true_parameters)),
        # How the truth was simulated beyond θ: what a floor must replay it with.
        "truth": {
            "vehicle_types": spec.vehicle_types(),
            "truck_share": spec.truck_share,
            "microscopic": spec.microscopic,
            "outside_model_class": outside_model_class(spec),
        },
        "spec": spec.model_dump(mode="json"),
        "network": str(source),
        "sumo_version": sumo_version(),
        "dates": [d.isoformat() for d in dates],
        "zones": [
            row | {"access_edges": city.access.loc[city.access["zone"] == row["zone"],
                                                   "edge_id"].tolist()}
            for row in city.zones.to_dict(orient="records")
        ],
        "count_links": count_links,
        "n_paths": len(city.paths),
        "n_probes": len(probes),
        "n_abnormal": int((probes["abnormal"] != "").sum()),
        "n_normal_probes_outside_speed_limits": int(
            (truth["is_probe"] & truth["outside_speed_limits"] & (truth["abnormal"] == "")).sum()),
    })
    wall_time_s = time.perf_counter() - start
    say(f"twin built in {wall_time_s:.0f} s")
    return TwinResult(
        spec=spec, out_dir=out_dir, trips_file=trips_file, counts_file=counts_file,
        network_file=network_file, truth_dir=truth_dir, congestion=congestion,
        n_vehicles=len(truth), n_probes=len(probes),
        n_abnormal=int((probes["abnormal"] != "").sum()), wall_time_s=wall_time_s,
    )


def _rerouted(driven: pd.Series, planned: pd.Series) -> np.ndarray:
    """Return whether each trip drove another route than its planned path (False if it never drove)."""
    return np.array([isinstance(d, list) and tuple(d) != tuple(p)
                     for d, p in zip(driven, planned, strict=True)], dtype=bool)


def _schedule_speed_mps(trips: pd.DataFrame, net: Network) -> pd.Series:
    """Return each arrived trip's speed from its scheduled departure: route length / (arrival − schedule)."""
    length = net.edges["length_m"].to_dict()
    metres = trips["edges"].map(lambda e: sum(length[x] for x in e) if isinstance(e, list) else np.nan)
    duration = (trips["arrival_s"] - trips["scheduled_depart_s"]).clip(lower=1e-9)
    return (metres / duration).where(trips["arrived"])


def _outside_speed_limits(edges: pd.Series, depart_s: pd.Series, arrival_s: pd.Series,
                          net: Network) -> pd.Series:
    """Return whether each trip averages below 5 mph or above 100 mph over its edges."""
    length = net.edges["length_m"].to_dict()
    metres = edges.map(lambda e: sum(length[x] for x in e) if isinstance(e, list) else np.nan)
    speed = metres / (arrival_s - depart_s).clip(lower=1e-9)
    return (speed < SLOW_LIMIT_MPS) | (speed > FAST_LIMIT_MPS)


def _counts(link_flow: pd.DataFrame, count_links: Sequence[str], n_days: int) -> pd.DataFrame:
    """Return hourly counts of the day (0-24 h) on ``count_links``, averaged over the days."""
    grid = pd.MultiIndex.from_product([list(count_links), range(24)],
                                      names=["edge_id", "interval"])
    within = link_flow[link_flow["interval"] < 24]
    total = within.groupby(["edge_id", "interval"])["entries"].sum().reindex(grid, fill_value=0)
    counts = (total / n_days).rename("count").reset_index()
    counts["begin_s"] = counts["interval"] * HOUR_S
    counts["end_s"] = counts["begin_s"] + HOUR_S
    counts["weight"] = 1.0
    return counts[["edge_id", "begin_s", "end_s", "count", "weight"]]


def _truth_flows(city: _City, plans: Sequence[pd.DataFrame], n_days: int) -> pd.DataFrame:
    """Return the true path flow per hour: expected and realised trips per average day."""
    n_paths = len(city.paths)
    realised = np.zeros((24, n_paths))
    for plan in plans:
        hour = (plan["scheduled_depart_s"] // HOUR_S).astype(int).to_numpy()
        np.add.at(realised, (hour, plan["path_index"].to_numpy()), 1.0)
    hour, path = np.meshgrid(np.arange(24), np.arange(n_paths), indexing="ij")
    paths = city.paths.iloc[path.ravel()].reset_index(drop=True)
    flows = pd.DataFrame({
        "interval": hour.ravel(), "begin_s": hour.ravel() * HOUR_S,
        "end_s": (hour.ravel() + 1) * HOUR_S,
    })
    for column in ["path_id", "origin_zone", "destination_zone", "origin_edge",
                   "destination_edge", "edges"]:
        flows[column] = paths[column].to_numpy()
    flows["trips"] = city.path_flow.ravel()
    flows["trips_realised"] = realised.ravel() / n_days
    return flows
