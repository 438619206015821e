"""The twin's hidden city: zones, the gravity demand by hour, true routes and path flows, each day's draw.

Hidden zones (k-means on edge midpoints) hold population and jobs; a gravity model with
a weekday time-of-day profile gives the hourly OD matrix (AM trips toward the work
zones, PM back); each origin-edge / destination-edge pair has 1-3 routes with true
shares (shortest paths under perturbed free-flow costs). Each weekday is its own
Poisson draw of that demand.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from sklearn.cluster import KMeans

from calibration import io
from calibration.network import Network
from calibration.units import HOUR_S
from twincity.spec import CAR_TYPE, TRUCK_TYPE, TwinSpec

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


@dataclass(frozen=True)
class City:
    """The hidden city: zones, their access edges, the true paths and their hourly flows."""

    zone_of_edge: pd.Series  # edge id → zone
    zones: pd.DataFrame  # zone: role, population, jobs, x_m, y_m, lon, lat
    access: pd.DataFrame  # edge_id, zone, weight (share of the zone's trips)
    paths: pd.DataFrame  # path_id, origin/destination edge and zone, edges, share
    path_flow: np.ndarray  # (24, n_paths) expected trips per average day


def local_xy_m(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return equirectangular metres around the mean point (enough for a city)."""
    lat0 = np.deg2rad(np.mean(lat))
    # east and north offsets from the mean point on a sphere of the Earth's radius
    return (np.deg2rad(lon - np.mean(lon)) * 6_371_000 * np.cos(lat0),
            np.deg2rad(lat - np.mean(lat)) * 6_371_000)


def _edge_graph(net: Network) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the edge graph (edge → edge it can turn into) as from/to index arrays.

    The third array marks U-turns (onto the same road in the other direction).
    """
    edges = net.edges
    index = {e: i for i, e in enumerate(edges.index)}
    # one (edge, successor) index pair per allowed turn
    pairs = [(index[e], index[s]) for e, succ in net.successors.items() for s in sorted(succ)]
    rows, cols = (np.array(v, dtype=np.int64) for v in zip(*pairs, strict=True))
    start, end = edges["from_node"].to_numpy(), edges["to_node"].to_numpy()
    # a U-turn leads back between the same two nodes, the other way
    u_turn = (start[rows] == end[cols]) & (end[rows] == start[cols])
    return rows, cols, u_turn


def _strong_component(n: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Return a mask of the edges in the largest strongly connected part of the edge graph."""
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    # label the strongly connected parts; keep the most populous label
    _, labels = connected_components(graph, directed=True, connection="strong")
    return labels == np.bincount(labels).argmax()


def _make_zones(net: Network, spec: TwinSpec, rng: np.random.Generator,
                in_core: np.ndarray) -> tuple[pd.Series, pd.DataFrame, pd.DataFrame]:
    """Return the zone of every edge, the zone table and the access edges."""
    edges = net.edges
    x, y = local_xy_m(edges["lon"].to_numpy(), edges["lat"].to_numpy())
    # hidden zones: k-means on the edges' midpoints, in metres
    km = KMeans(n_clusters=spec.n_zones, n_init=10, random_state=int(rng.integers(2**31)))
    labels = km.fit_predict(np.column_stack([x, y]))
    zone_of_edge = pd.Series(labels, index=edges.index, name="zone")

    # a few work zones (many jobs, few residents); the rest are home zones
    n_work = max(2, round(spec.n_zones * _WORK_ZONE_SHARE))
    work = set(rng.choice(spec.n_zones, size=n_work, replace=False).tolist())
    zones = pd.DataFrame({"zone": np.arange(spec.n_zones)})
    zones["role"] = ["work" if z in work else "home" for z in zones["zone"]]
    is_work = zones["role"].eq("work").to_numpy()
    zones["population"] = np.where(is_work, rng.uniform(0.3, 0.8, spec.n_zones),
                                   rng.uniform(1.0, 2.0, spec.n_zones))
    zones["jobs"] = np.where(is_work, rng.uniform(3.0, 5.0, spec.n_zones),
                             rng.uniform(0.2, 0.5, spec.n_zones))
    # the zone's centre in metres (for distances) and the mean of its edges' lon/lat (for maps)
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
        # how the zone's trips spread over its access edges
        weights = rng.dirichlet(np.full(k, 3.0))
        rows += [(str(e), z, float(w)) for e, w in zip(chosen, weights, strict=True)]
    access = pd.DataFrame(rows, columns=["edge_id", "zone", "weight"])
    if access["zone"].nunique() < 2:
        msg = "the network is too small for a twin: fewer than two zones have an access edge."
        raise ValueError(msg)
    return zone_of_edge, zones, access


def _od_shares(zones: pd.DataFrame, active: np.ndarray) -> np.ndarray:
    """Return the (24, n, n) hourly OD matrix as shares of the day's trips (gravity model)."""
    # gravity deterrence exp(-distance / _DETERRENCE_M) between zone centres, zero to and from inactive zones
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
    # per purpose: its share of the day × its hourly profile × production·attraction·deterrence, normalised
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
    # free-flow time of each edge at the drivers' true speed, plus a cost per edge entered
    cost_s = edges["length_m"].to_numpy() / speed + _TURN_COST_S
    rows_idx, cols_idx, u_turn = _edge_graph(net)
    index = {e: i for i, e in enumerate(edges.index)}
    names = np.asarray(edges.index)
    origins = [index[e] for e in access["edge_id"]]
    zone_of = dict(zip(access["edge_id"], access["zone"], strict=True))

    found: dict[tuple[int, int], list[tuple[int, ...]]] = {}
    for draw in range(_ROUTE_DRAWS):
        noise = np.ones(n) if draw == 0 else rng.lognormal(0.0, _ROUTE_NOISE_SIGMA, n)
        # a turn costs the (perturbed) time of the edge turned into, a U-turn much more
        weight = cost_s[cols_idx] * noise[cols_idx] + _U_TURN_COST_S * u_turn
        graph = csr_matrix((weight, (rows_idx, cols_idx)), shape=(n, n))
        _, pred = dijkstra(graph, directed=True, indices=origins, return_predecessors=True)
        # walk each origin's predecessor tree back from every destination of another zone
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
        # the cheapest routes within the detour limit, shares drawn largest to the cheapest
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


def make_city(net: Network, spec: TwinSpec) -> City:
    """Return the hidden zones, access edges, true paths and true hourly path flows."""
    rng = np.random.default_rng([spec.seed, 0])
    n = len(net.edges)
    rows, cols, _ = _edge_graph(net)
    in_core = _strong_component(n, rows, cols)
    zone_of_edge, zones, access = _make_zones(net, spec, rng, in_core)
    paths = _make_routes(net, spec, rng, access)
    od = _od_shares(zones, zones["zone"].isin(access["zone"]).to_numpy())
    weight = access.set_index("edge_id")["weight"]
    # a path's share of its zone pair: route share × origin edge weight × destination edge weight
    path_share = (paths["share"] * paths["origin_edge"].map(weight)
                  * paths["destination_edge"].map(weight)).to_numpy()
    # Renormalise per zone pair so that every zone pair's OD flow is carried in full.
    pair = paths["origin_zone"].to_numpy() * spec.n_zones + paths["destination_zone"].to_numpy()
    pair_total = pd.Series(path_share).groupby(pair).transform("sum").to_numpy()
    od_of_path = od[:, paths["origin_zone"].to_numpy(), paths["destination_zone"].to_numpy()]
    # the OD shares of the zone pairs some path serves; scaled so that they carry trips_per_day
    served_o, served_d = np.divmod(np.unique(pair), spec.n_zones)
    carried = od[:, served_o, served_d].sum()
    path_flow = spec.trips_per_day / carried * od_of_path * (path_share / pair_total)[None, :]
    return City(zone_of_edge, zones, access, paths, path_flow)


# --- one day -------------------------------------------------------------------------------

def draw_day(city: City, spec: TwinSpec, day: int) -> pd.DataFrame:
    """Return the day's vehicles (Poisson draw of the path flows), sorted by departure."""
    rng = np.random.default_rng([spec.seed, 1, day])
    counts = rng.poisson(city.path_flow)
    # one row per vehicle: (hour, path) repeated by its count, departing uniformly within the hour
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
