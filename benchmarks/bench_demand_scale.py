"""The demand flow at Birmingham size: wall time, peak memory and the flow QP of one interval.

The instance is built the way the paper's city looks to the method, without simulating it:

* a ``netgenerate`` grid of 28 × 28 junctions, 150 m blocks, 2 lanes (3,024 edges),
  geo-referenced at Birmingham, Alabama (UTM 16N) so that zoning sees real longitude and latitude;
* 60 hidden zones (k-means on edge midpoints), 10 access edges each, a gravity OD matrix of
  280,000 trips a day with AM and PM peaks, and per OD pair a handful of routes: shortest
  paths under log-normally perturbed free-flow costs between random access edges
  (``scipy.sparse.csgraph.dijkstra``), with Dirichlet route shares;
* probe trips: each of 20 weekdays a Poisson draw of 7.5% of that demand (about 420,000
  probe trips), exit times from free-flow speeds with per-edge noise, 0.5% abnormal trips
  (far too slow or too fast), GPS end points with 5 m noise;
* 12 counted links (busy, spread out), hourly counts of the expected full-scale flow.

Then, each in a process of its own so that memory is measured cleanly:

1. the whole demand flow, ``flows.demand.estimate_demand``, on a fresh cache: wall time,
   the run time of every task (from Prefect's API), peak RSS of the flow's process (and of
   the process tree, which adds Prefect's temporary server), and the peak RSS seen while
   each task ran;
2. the QP of the biggest interval (most trips), taken from the flow's persisted results:
   ``estimate_flows`` lifted (median of ``--runs``) and ``formulation="naive"`` beside it,
   killed after ``--naive-timeout`` s or above ``--naive-memory-gb`` (its time is then a
   lower bound).

Run::

    .venv/bin/python benchmarks/bench_demand_scale.py            # full size (minutes)
    .venv/bin/python benchmarks/bench_demand_scale.py --days 2   # a quick look

Writes ``benchmarks/results/demand.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing as mp
import os
import pickle
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from sklearn.cluster import KMeans

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from calibration import io  # noqa: E402
from calibration.network import Network, read_network  # noqa: E402
from calibration.simulation import sumo_binary  # noqa: E402
from bench_flow_qp import time_qp  # noqa: E402  (the same timing loop, one place)

HOUR_S = 3600.0
BIRMINGHAM_LONLAT = (-86.80, 33.52)  # Birmingham, Alabama: the paper's city
UTM16N = "+proj=utm +zone=16 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
START_DATE = dt.date(2024, 3, 4)  # a Monday
TURN_COST_S = 2.0
TARGETS = {"qp_median_s": 1.0, "demand_flow_s": 300.0, "peak_rss_mb": 2048.0}

# Hourly departure weights: AM peak 7-10 h, PM peak 15-19 h, about twice the midday rate.
_PROFILE_AM = np.array([0.2, 0.1, 0.1, 0.1, 0.3, 1, 3, 9, 10, 7, 3, 2.5, 2.5, 2.5, 2.5, 3, 3.5, 3.5,
                        3, 2, 1.5, 1, 0.6, 0.3])
_PROFILE_PM = np.array([0.3, 0.1, 0.1, 0.1, 0.2, 0.5, 1, 2.5, 3, 3, 3, 2.5, 2.5, 2.5, 3, 7, 9, 10,
                        8, 3, 2, 1.5, 1, 0.6])


# --- the instance ----------------------------------------------------------------------------

def make_network(work: Path, *, grid_number: int, grid_length_m: float, lanes: int,
                 options: Sequence[str] = ()) -> Path:
    """Write a netgenerate grid geo-referenced at Birmingham, AL (UTM 16N); return its path.

    ``options`` are passed on to netgenerate (e.g. ``--default-junction-type traffic_light``).
    """
    from pyproj import Transformer

    raw = work / "grid.raw.net.xml"
    command = [sumo_binary("netgenerate"), "--grid", "--grid.number", str(grid_number),
               "--grid.length", f"{grid_length_m:g}", "--default.lanenumber", str(lanes),
               "--no-turnarounds", "true", *options, "--output-file", str(raw)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        msg = f"netgenerate failed:\n{done.stderr[-2000:]}"
        raise RuntimeError(msg)
    side = (grid_number - 1) * grid_length_m
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32616", always_xy=True)
    east, north = to_utm.transform(*BIRMINGHAM_LONLAT)
    offset = (side / 2 - east, side / 2 - north)  # net = projected + offset: the grid's centre is there
    (lon0, lat0), (lon1, lat1) = (to_utm.transform(east - side / 2, north - side / 2, direction="INVERSE"),
                                  to_utm.transform(east + side / 2, north + side / 2, direction="INVERSE"))
    location = (f'<location netOffset="{offset[0]:.2f},{offset[1]:.2f}" convBoundary="0.00,0.00,'
                f'{side:.2f},{side:.2f}" origBoundary="{lon0:.6f},{lat0:.6f},{lon1:.6f},{lat1:.6f}" '
                f'projParameter="{UTM16N}"/>')
    text = re.sub(r"<location [^>]*/>", location, raw.read_text(), count=1)
    net_file = work / "network.net.xml"
    io.write_text(net_file, text)
    raw.unlink()
    return net_file


def _local_xy_m(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lat0 = np.deg2rad(np.mean(lat))
    return (np.deg2rad(lon - np.mean(lon)) * 6_371_000 * np.cos(lat0), np.deg2rad(lat - np.mean(lat)) * 6_371_000)


def make_city(net: Network, args: argparse.Namespace, rng: np.random.Generator) -> dict[str, Any]:
    """Return zones, routes and the expected full-scale hourly flow of every route."""
    edges = net.edges
    n = len(edges)
    x, y = _local_xy_m(edges["lon"].to_numpy(), edges["lat"].to_numpy())
    zone = KMeans(n_clusters=args.zones, n_init=3, random_state=args.seed).fit_predict(np.column_stack([x, y]))
    access = [rng.choice(np.flatnonzero(zone == z), size=min(args.access_edges, int((zone == z).sum())),
                         replace=False) for z in range(args.zones)]

    index = {e: i for i, e in enumerate(edges.index)}
    pairs = [(index[e], index[s]) for e, succ in net.successors.items() for s in sorted(succ)]
    rows, cols = (np.array(v, dtype=np.int64) for v in zip(*pairs, strict=True))
    cost_s = edges["length_m"].to_numpy() / edges["speed_limit_mps"].to_numpy() + TURN_COST_S

    # Each OD pair's route pool: (origin access edge, destination access edge, cost draw).
    od = [(o, d) for o in range(args.zones) for d in range(args.zones) if o != d]
    k_od = 1 + rng.poisson(args.extra_routes, len(od))
    spec_od = np.repeat(np.arange(len(od)), k_od)
    spec_o = np.array([rng.choice(access[od[i][0]]) for i in spec_od])
    spec_d = np.array([rng.choice(access[od[i][1]]) for i in spec_od])
    spec_draw = rng.integers(0, args.cost_draws, len(spec_od))
    routes: dict[tuple[int, tuple[int, ...]], None] = {}
    for draw in range(args.cost_draws):
        mine = np.flatnonzero(spec_draw == draw)
        if not len(mine):
            continue
        noise = np.ones(n) if draw == 0 else rng.lognormal(0.0, args.cost_sigma, n)
        graph = csr_matrix((cost_s[cols] * noise[cols], (rows, cols)), shape=(n, n))
        sources, row_of = np.unique(spec_o[mine], return_inverse=True)
        _, pred = dijkstra(graph, directed=True, indices=sources, return_predecessors=True)
        for j, r in zip(mine, row_of, strict=True):
            o, d = spec_o[j], spec_d[j]
            path = [int(d)]
            while path[-1] != o and path[-1] >= 0:
                path.append(int(pred[r, path[-1]]))
            if path[-1] == o:
                routes.setdefault((int(spec_od[j]), tuple(reversed(path))), None)
    route_od = np.array([k[0] for k in routes], dtype=np.int64)
    route_codes = [np.array(k[1], dtype=np.int64) for k in routes]

    # Gravity OD demand with two departure profiles (outbound AM-heavy, return PM-heavy).
    zx = np.bincount(zone, weights=x, minlength=args.zones) / np.bincount(zone, minlength=args.zones)
    zy = np.bincount(zone, weights=y, minlength=args.zones) / np.bincount(zone, minlength=args.zones)
    mass = rng.lognormal(0.0, 0.5, args.zones)
    o_of = np.array([o for o, _ in od]), np.array([d for _, d in od])
    distance = np.hypot(zx[o_of[0]] - zx[o_of[1]], zy[o_of[0]] - zy[o_of[1]])
    gravity = mass[o_of[0]] * mass[o_of[1]] * np.exp(-distance / args.deterrence_m)
    od_daily = args.trips_per_day * gravity / gravity.sum()
    share = np.empty(len(route_od))
    for i in range(len(od)):
        mine = np.flatnonzero(route_od == i)
        if len(mine):
            share[mine] = rng.dirichlet(np.full(len(mine), 2.0))
    profile = np.where((o_of[0] < o_of[1])[:, None], _PROFILE_AM / _PROFILE_AM.sum(),
                       _PROFILE_PM / _PROFILE_PM.sum())  # (n_od, 24)
    route_flow = (od_daily[route_od] * share)[None, :] * profile[route_od].T  # (24, n_routes)
    return {"zone": zone, "route_od": route_od, "route_codes": route_codes, "route_flow": route_flow,
            "od": od, "od_daily": od_daily}


def make_probes(net: Network, city: dict[str, Any], args: argparse.Namespace,
                rng: np.random.Generator) -> pa.Table:
    """Return the probe trips of every day as an Arrow table in the trip contract."""
    edges = net.edges
    names = np.asarray(edges.index, dtype=object)
    length = edges["length_m"].to_numpy()
    speed = edges["speed_limit_mps"].to_numpy()
    lengths = np.array([len(c) for c in city["route_codes"]], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    flat_routes = np.concatenate(city["route_codes"])

    days, hours, routes = [], [], []
    for day in range(args.days):
        counts = rng.poisson(city["route_flow"] * args.penetration_rate)
        hour, route = np.nonzero(counts)
        reps = counts[hour, route]
        days.append(np.full(reps.sum(), day))
        hours.append(np.repeat(hour, reps))
        routes.append(np.repeat(route, reps))
    day, hour, route = np.concatenate(days), np.concatenate(hours), np.concatenate(routes)
    n_trips = len(route)
    depart = hour * HOUR_S + rng.uniform(0.0, HOUR_S, n_trips)

    n_edges = lengths[route]
    offsets = np.zeros(n_trips + 1, dtype=np.int64)
    np.cumsum(n_edges, out=offsets[1:])
    at = np.repeat(starts[route] - offsets[:-1], n_edges) + np.arange(offsets[-1])
    flat = flat_routes[at]
    trip_of = np.repeat(np.arange(n_trips), n_edges)
    # Traversal time: free flow at 55-100% of the limit plus up to 3 s at the junction.
    traversal = length[flat] / (speed[flat] * rng.uniform(0.55, 1.0, len(flat))) + rng.uniform(0.0, 3.0, len(flat))
    n_abnormal = round(args.abnormal_share * n_trips)
    factor = np.ones(n_trips)
    chosen = rng.choice(n_trips, n_abnormal, replace=False)
    factor[chosen] = np.where(np.arange(n_abnormal) % 2 == 0, 15.0, 0.08)  # parking search / GPS drift
    traversal *= factor[trip_of]
    elapsed = np.cumsum(traversal)
    before = (elapsed - traversal)[offsets[:-1]]
    exit_s = depart[trip_of] + elapsed - before[trip_of]
    arrival = exit_s[offsets[1:] - 1]

    first_pt = np.array([s[0] for s in edges["shape_lonlat"]])
    last_pt = np.array([s[-1] for s in edges["shape_lonlat"]])
    noise_deg = args.gps_noise_m / 111_000.0
    o_pt = first_pt[flat[offsets[:-1]]] + rng.normal(0.0, noise_deg, (n_trips, 2))
    d_pt = last_pt[flat[offsets[1:] - 1]] + rng.normal(0.0, noise_deg, (n_trips, 2))

    dates = []
    date = START_DATE
    while len(dates) < args.days:
        if date.weekday() < 5:
            dates.append(date)
        date += dt.timedelta(days=1)
    order = np.lexsort((depart, day))
    perm_offsets = np.zeros(n_trips + 1, dtype=np.int64)
    np.cumsum(n_edges[order], out=perm_offsets[1:])
    gather = np.repeat(offsets[:-1][order] - perm_offsets[:-1], n_edges[order]) + np.arange(perm_offsets[-1])
    trip_ids = np.char.add(np.char.add("d", day.astype(str)), np.char.add("_", np.arange(n_trips).astype(str)))
    edge_values = pa.DictionaryArray.from_arrays(pa.array(flat[gather].astype(np.int32)),
                                                 pa.array(names.astype(str))).cast(pa.string())
    exit_values = pa.array(exit_s[gather], type=pa.float64())
    list_offsets = pa.array(perm_offsets.astype(np.int32), type=pa.int32())
    return pa.table({
        "trip_id": pa.array(trip_ids[order].tolist(), type=pa.string()),
        "date": pa.array(np.array(dates, dtype="datetime64[D]")[day[order]], type=pa.date32()),
        "depart_s": pa.array(depart[order], type=pa.float64()),
        "arrival_s": pa.array(arrival[order], type=pa.float64()),
        "edges": pa.ListArray.from_arrays(list_offsets, edge_values),
        "exit_times_s": pa.ListArray.from_arrays(list_offsets, exit_values),
        "origin_lon": o_pt[order, 0], "origin_lat": o_pt[order, 1],
        "destination_lon": d_pt[order, 0], "destination_lat": d_pt[order, 1],
    })


def make_counts(net: Network, city: dict[str, Any], args: argparse.Namespace,
                rng: np.random.Generator) -> pd.DataFrame:
    """Return hourly counts of the expected full-scale flow on busy links at least 600 m apart."""
    n = len(net.edges)
    lengths = np.array([len(c) for c in city["route_codes"]])
    omega = csr_matrix((np.ones(lengths.sum()), (np.concatenate(city["route_codes"]),
                                                  np.repeat(np.arange(len(lengths)), lengths))),
                       shape=(n, len(lengths)))
    hourly = (omega @ city["route_flow"].T)  # (n_edges, 24)
    x, y = _local_xy_m(net.edges["lon"].to_numpy(), net.edges["lat"].to_numpy())
    chosen: list[int] = []
    for e in np.argsort(-hourly.sum(axis=1)):
        if all(np.hypot(x[e] - x[c], y[e] - y[c]) >= args.count_spacing_m for c in chosen):
            chosen.append(int(e))
        if len(chosen) == args.counts:
            break
    names = np.asarray(net.edges.index)
    rows = [(names[e], h * HOUR_S, (h + 1) * HOUR_S, float(hourly[e, h] * (1 + 0.03 * rng.standard_normal())))
            for e in chosen for h in range(24)]
    counts = pd.DataFrame(rows, columns=["edge_id", "begin_s", "end_s", "count"])
    counts["count"] = counts["count"].clip(lower=0.0)
    counts["weight"] = 1.0
    return counts


def build_instance(work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Write network, trips and counts into ``work``; return what was built."""
    start = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    net_file = make_network(work, grid_number=args.grid_number, grid_length_m=args.grid_length, lanes=args.lanes)
    net = read_network(net_file)
    city = make_city(net, args, rng)
    table = make_probes(net, city, args, rng)
    trips_file = work / "trips.parquet"
    with io.atomic_path(trips_file) as tmp:
        pq.write_table(table, tmp)
    counts_file = io.write_counts(work / "counts.parquet", make_counts(net, city, args, rng))
    lengths = np.array([len(c) for c in city["route_codes"]])
    return {
        "network": str(net_file), "trips": str(trips_file), "counts": str(counts_file),
        "edges": int(len(net.edges)), "true_zones": args.zones, "true_od_pairs": len(city["od"]),
        "true_routes": int(len(lengths)), "route_edges_mean": float(lengths.mean()),
        "probe_trips": int(table.num_rows), "distinct_probe_routes": int(
            pd.Series(table.column("edges").to_pylist()).map(tuple).nunique()) if args.count_distinct else None,
        "full_scale_trips_per_day": float(city["route_flow"].sum()),
        "trips_file_mb": trips_file.stat().st_size / 2**20,
        "build_s": time.perf_counter() - start,
    }


# --- measuring the flow ------------------------------------------------------------------------

class RssSampler:
    """Sample the RSS of this process and of its whole process tree in a background thread."""

    def __init__(self, period_s: float = 0.2) -> None:
        self.period_s = period_s
        self.samples: list[tuple[float, float, float]] = []  # (unix time, self MB, tree MB)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.is_set():
            try:
                own = me.memory_info().rss
                tree = own + sum(c.memory_info().rss for c in me.children(recursive=True))
            except psutil.Error:
                continue
            self.samples.append((time.time(), own / 2**20, tree / 2**20))
            self._stop.wait(self.period_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def peak_between(self, begin: float, end: float) -> float:
        inside = [own for t, own, _ in self.samples if begin <= t <= end]
        return max(inside) if inside else float("nan")


def flow_child(work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Run the whole demand flow on a fresh cache; return its times and memory."""
    import resource

    from bench_demand_twin import isolate_prefect

    for folder in ("run", "cache", "prefect-home"):
        shutil.rmtree(work / folder, ignore_errors=True)
    isolate_prefect(work)
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter

    from calibration.config import RunConfig
    from flows.demand import estimate_demand

    zoning = {"n_zones": None} if args.n_zones == "bic" else {"n_zones": int(args.n_zones)}
    config = RunConfig(trips=work / "trips.parquet", counts=work / "counts.parquet",
                       network=work / "network.net.xml", output_dir=work / "run", result_storage=work / "cache",
                       city="bench-scale", penetration_rate=args.penetration_rate, seed=args.seed, zoning=zoning)
    flow = estimate_demand.with_options(result_storage=work / "cache")
    with RssSampler() as sampler:
        start, start_unix = time.perf_counter(), time.time()
        state = flow(config, return_state=True)
        wall_s, end_unix = time.perf_counter() - start, time.time()
    if not state.is_completed():
        return {"failed": str(state.message), "demand_flow_s": wall_s}

    import asyncio

    async def read() -> list:
        async with get_client() as client:
            return await client.read_task_runs(
                flow_run_filter=FlowRunFilter(id={"any_": [state.state_details.flow_run_id]}))

    deadline = time.monotonic() + 30
    while True:
        runs = asyncio.run(read())
        if (runs and all(r.state is not None and r.state.is_final() and r.end_time for r in runs)) \
                or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    tasks = []
    for r in sorted(runs, key=lambda r: r.start_time or r.expected_start_time):
        begin, end = r.start_time.timestamp(), r.end_time.timestamp()
        tasks.append({"task": r.name.rsplit("-", 1)[0] if not r.name.startswith("estimate-flows") else r.name,
                      "run_s": r.total_run_time.total_seconds(), "wall_s": end - begin,
                      "peak_rss_mb": sampler.peak_between(begin, end)})
    # Time and memory between tasks: Prefect's own work (cache keys, results, the server).
    ordered = sorted(runs, key=lambda r: r.start_time)
    gaps, previous_end, previous_name = [], start_unix, "flow start"
    for r, task in zip(ordered, tasks, strict=True):
        begin, end = r.start_time.timestamp(), r.end_time.timestamp()
        gaps.append({"after": previous_name, "before": task["task"], "gap_s": max(begin - previous_end, 0.0),
                     "peak_rss_mb": sampler.peak_between(previous_end, begin)})
        previous_end, previous_name = max(previous_end, end), task["task"]
    gaps.append({"after": previous_name, "before": "flow end", "gap_s": max(end_unix - previous_end, 0.0),
                 "peak_rss_mb": sampler.peak_between(previous_end, end_unix)})
    own_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    systems, estimates = _cached_results(work / "cache")
    result = {
        "demand_flow_s": wall_s,
        "peak_rss_mb": own_peak_mb,
        "peak_rss_tree_mb": max((tree for _, _, tree in sampler.samples), default=float("nan")),
        "tasks": tasks,
        "task_run_s_total": sum(t["run_s"] for t in tasks),
        "between_tasks": gaps,
        "between_tasks_s_total": sum(g["gap_s"] for g in gaps),
        "rss_timeline_mb": [(round(t - start_unix, 1), round(own)) for t, own, _ in sampler.samples[::5]],
    }
    if systems:
        biggest = max(systems, key=lambda s: s.total_trips)
        with open(work / "system.pkl", "wb") as fh:
            pickle.dump(biggest, fh)
        result |= {
            "paths": int(len(biggest.path_ids)), "od_pairs": int(len(biggest.od_ids)),
            "edges": int(len(biggest.edge_ids)), "biggest_interval": biggest.label,
            "biggest_interval_total_trips": float(biggest.total_trips),
            "counted_links": int(biggest.counted.sum()),
            "qp_in_flow": [{"interval": e.interval, "status": e.status, "solve_time_s": e.solve_time_s,
                            "rounds": e.rounds, "capacity_rows": e.capacity_rows_added,
                            "od_flow_total": float(e.od_flow.sum())}
                           for e in sorted(estimates, key=lambda e: e.interval)],
            "total_trips_by_interval": [float(s.total_trips) for s in systems],
        }
    run_dir = work / "run"
    vehicles = run_dir / "demand" / "vehicles.parquet"
    if vehicles.exists():
        result["vehicles"] = int(pq.read_metadata(vehicles).num_rows)
    return result


def _cached_results(cache: Path) -> tuple[list, list]:
    """Return the interval systems and flow estimates the flow persisted in ``cache``."""
    from prefect.results import ResultRecord

    from calibration.assignment import IntervalSystem
    from calibration.flow_estimation import FlowEstimate

    systems, estimates = [], []
    for path in cache.iterdir():
        if not path.is_file():
            continue
        try:
            value = ResultRecord.deserialize(path.read_bytes()).result
        except Exception:  # lock files and records of other types
            continue
        if isinstance(value, list) and value and isinstance(value[0], IntervalSystem):
            systems = value
        elif isinstance(value, FlowEstimate):
            estimates.append(value)
    return systems, estimates


# --- the QP of one interval ------------------------------------------------------------------------

def _naive_grandchild(queue: mp.Queue, system_file: str, runs: int) -> None:
    with open(system_file, "rb") as fh:
        system = pickle.load(fh)
    queue.put(time_qp(system, runs, formulation="naive"))


def qp_child(work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Time the lifted QP (median of runs) and the naive one with a time and memory cap."""
    with open(work / "system.pkl", "rb") as fh:
        system = pickle.load(fh)
    lifted = time_qp(system, args.runs)
    # The worst case of the lifted program: every capacity row from the start.
    all_rows = time_qp(system, args.runs, capacity_rows="all")
    prior_link = system.link_path_incidence @ (system.assignment_matrix @ system.od_prior)
    context = {"links_over_capacity_at_prior": int((prior_link > system.link_capacity).sum()),
               "max_prior_volume_capacity_ratio": float((prior_link / system.link_capacity).max())}
    if args.skip_naive:
        return {"lifted": lifted, "lifted_all_capacity_rows": all_rows, "naive": {}, **context}

    ctx = mp.get_context("fork")
    queue: mp.Queue = ctx.Queue()
    child = ctx.Process(target=_naive_grandchild, args=(queue, str(work / "system.pkl"), args.runs))
    start = time.perf_counter()
    child.start()
    proc = psutil.Process(child.pid)
    peak_mb, reason = 0.0, None
    while child.is_alive():
        try:
            peak_mb = max(peak_mb, proc.memory_info().rss / 2**20)
        except psutil.Error:
            pass
        elapsed = time.perf_counter() - start
        if elapsed > args.naive_timeout:
            reason = "timeout"
        elif peak_mb > args.naive_memory_gb * 1024:
            reason = "memory"
        if reason:
            child.kill()
            break
        child.join(0.25)
    child.join()
    elapsed = time.perf_counter() - start
    if reason is None and not queue.empty():
        naive = queue.get() | {"stopped": None}
    else:
        naive = {"wall_median_s": elapsed, "stopped": reason or f"exit code {child.exitcode}",
                 "note": "lower bound: killed before the first solve finished" if reason else "failed"}
    naive["peak_rss_mb"] = peak_mb
    return {"lifted": lifted, "lifted_all_capacity_rows": all_rows, "naive": naive, **context}


def _run_child(stage: str, work: Path, argv: list[str], timeout_s: float) -> dict[str, Any]:
    """Run this script's ``stage`` in a fresh process; return the JSON it wrote."""
    out = work / f"{stage}.json"
    out.unlink(missing_ok=True)
    command = [sys.executable, str(Path(__file__).resolve()), *argv, "--work", str(work), "--child", stage]
    done = subprocess.run(command, timeout=timeout_s, check=False)
    if done.returncode != 0 or not out.exists():
        return {"failed": f"child {stage} exited with {done.returncode}"}
    return json.loads(out.read_text())


# --- the run ---------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="working folder (default: a new temporary one)")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/demand.json"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid-number", type=int, default=28)
    parser.add_argument("--grid-length", type=float, default=150.0)
    parser.add_argument("--lanes", type=int, default=2)
    parser.add_argument("--zones", type=int, default=60, help="hidden zones of the synthetic city")
    parser.add_argument("--access-edges", type=int, default=10, help="origin/destination edges per zone")
    parser.add_argument("--extra-routes", type=float, default=5.0, help="mean routes per OD pair beyond one")
    parser.add_argument("--cost-draws", type=int, default=8, help="perturbed cost fields (the first unperturbed)")
    parser.add_argument("--cost-sigma", type=float, default=0.35, help="log-normal sigma of the cost noise")
    parser.add_argument("--deterrence-m", type=float, default=3000.0)
    parser.add_argument("--trips-per-day", type=float, default=280_000.0)
    parser.add_argument("--penetration-rate", type=float, default=0.075)
    parser.add_argument("--days", type=int, default=20)
    parser.add_argument("--abnormal-share", type=float, default=0.005)
    parser.add_argument("--gps-noise-m", type=float, default=5.0)
    parser.add_argument("--counts", type=int, default=12)
    parser.add_argument("--count-spacing-m", type=float, default=600.0)
    parser.add_argument("--count-distinct", action="store_true", help="count distinct probe routes (slow)")
    parser.add_argument("--n-zones", default="60", help="zones the method fits: a number, or 'bic' to search")
    parser.add_argument("--runs", type=int, default=3, help="QP runs (median reported)")
    parser.add_argument("--naive-timeout", type=float, default=300.0)
    parser.add_argument("--naive-memory-gb", type=float, default=8.0)
    parser.add_argument("--skip-build", action="store_true", help="reuse the instance in --work")
    parser.add_argument("--skip-naive", action="store_true")
    parser.add_argument("--flow-timeout", type=float, default=3600.0)
    parser.add_argument("--child", choices=["flow", "qp"], help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    """Build the instance, time the flow and the QP in child processes, write the JSON."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.child:
        work = args.work.resolve()
        result = flow_child(work, args) if args.child == "flow" else qp_child(work, args)
        io.write_json(work / f"{args.child}.json", result)
        return None

    started = dt.datetime.now().astimezone()
    work = (args.work or Path(tempfile.mkdtemp(prefix="bench-demand-scale-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    say = lambda msg: print(f"[bench-demand-scale] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    child_argv = [a for a in argv if a != "--skip-build"]
    if "--work" in child_argv:
        i = child_argv.index("--work")
        del child_argv[i:i + 2]

    instance_file = work / "instance.json"
    if args.skip_build and instance_file.exists():
        instance = json.loads(instance_file.read_text())
    else:
        say(f"building the instance in {work}")
        instance = build_instance(work, args)
        io.write_json(instance_file, instance)
    say(f"instance: {instance['edges']} edges, {instance['true_routes']} true routes, "
        f"{instance['probe_trips']:,} probe trips ({instance['build_s']:.0f} s)")

    say("demand flow (fresh cache)")
    flow = _run_child("flow", work, child_argv, args.flow_timeout)
    say(f"demand flow: {flow.get('demand_flow_s', float('nan')):.0f} s, peak RSS "
        f"{flow.get('peak_rss_mb', float('nan')):.0f} MB")
    qp: dict[str, Any] = {}
    if (work / "system.pkl").exists() and "failed" not in flow:
        say("QP of the biggest interval")
        qp = _run_child("qp", work, child_argv, args.flow_timeout)

    lifted, naive = qp.get("lifted", {}), qp.get("naive", {})
    summary: dict[str, Any] = {
        "benchmark": "demand_scale",
        "started": started.isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "qp_median_s": lifted.get("wall_median_s"),
        "qp_naive_median_s": naive.get("wall_median_s"),
        "qp_naive_stopped": naive.get("stopped"),
        "qp_naive_is_lower_bound": bool(naive.get("stopped")),
        "qp_all_capacity_rows_median_s": qp.get("lifted_all_capacity_rows", {}).get("wall_median_s"),
        "qp_speedup_naive_over_lifted": (naive["wall_median_s"] / lifted["wall_median_s"]
                                         if lifted and naive.get("wall_median_s") else None),
        "demand_flow_s": flow.get("demand_flow_s"),
        "peak_rss_mb": flow.get("peak_rss_mb"),
        "peak_rss_tree_mb": flow.get("peak_rss_tree_mb"),
        "paths": flow.get("paths"),
        "od_pairs": flow.get("od_pairs"),
        "edges": flow.get("edges"),
        "network_edges": instance["edges"],
        "probe_trips": instance["probe_trips"],
        "targets": TARGETS,
        "targets_met": {
            "qp_median_s": bool(lifted) and lifted["wall_median_s"] <= TARGETS["qp_median_s"],
            "demand_flow_s": flow.get("demand_flow_s", np.inf) <= TARGETS["demand_flow_s"],
            "peak_rss_mb": flow.get("peak_rss_mb", np.inf) < TARGETS["peak_rss_mb"],
        },
        "instance": instance,
        "flow": flow,
        "qp": qp,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "child"},
        "platform": {"platform": platform.platform(), "cpus": os.cpu_count(),
                     "memory_gb": psutil.virtual_memory().total / 2**30},
        "wall_s": (dt.datetime.now().astimezone() - started).total_seconds(),
    }
    io.write_json(args.output, summary)
    say(f"wrote {args.output}")
    return summary


if __name__ == "__main__":
    main()
