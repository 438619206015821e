"""The twin city's builder: a synthetic city with known truth, simulated in SUMO.

Every later stage is measured against it. The hidden city (:mod:`twincity.city`: zones,
gravity demand by hour, true routes) is drawn once; each weekday is its own Poisson draw
of that demand, simulated in SUMO with true supply parameters that differ from SUMO's
defaults and lie outside trajcal's model class by default (:mod:`twincity.spec`). The
city then sees what a real one would: a Bernoulli sample of probe trips (with a few
abnormal ones, as real probe data has) and their raw GPS (:mod:`twincity.gps`), hourly
counts on a dozen busy main-road links, and the network. The truth is kept beside it,
with its congestion (:mod:`twincity.congestion`).

Layout written by `build_twin`::

    out_dir/input/   trips.parquet, counts.parquet, network.net.xml, gps_points.parquet
    out_dir/truth/   od_flow.parquet, path_flow.parquet, link_flow.parquet,
                     zones.parquet, trips.parquet, parameters.json,
                     congestion.json, routes/day{d}.rou.xml

A run of the calibration finds the truth by its configuration's ``truth_dir``
(``trajcal twin`` writes ``truth_dir: truth`` into the config.yaml it generates).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calibration import io
from calibration import parameters as param_space
from calibration._errors import SimulationError
from calibration.network import Network, read_network
from calibration.simulation import run_simulation, sumo_version
from calibration.units import DAY_S, HOUR_S
from twincity.city import City, draw_day, local_xy_m, make_city, write_route_file
from twincity.congestion import congestion_report
from twincity.gps import write_probe_gps
from twincity.spec import FAST_LIMIT_MPS, SLOW_LIMIT_MPS, TwinSpec, day_seed, outside_model_class

_COUNT_MIN_PRIORITY = 7  # secondary and primary roads
_COUNT_SPACING_M = 300.0  # first try; halved until enough count links are found


@dataclass(frozen=True)
class TwinResult:
    """What `build_twin` gives back: where everything is and how congested the city is.

    Attributes
    ----------
    out_dir
        The twin's folder; ``input/`` is what the city has, ``truth/`` the rest.
    trips_file, counts_file, network_file
        The city's inputs.
    truth_dir
        The known truth.
    congestion
        The content of ``truth/congestion.json``.
    n_vehicles
        Simulated vehicles over all days.
    n_probes, n_abnormal
        Probe trips in ``trips_file`` and how many are abnormal.
    wall_time_s
        Time of the whole build.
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


def _entries(trips: pd.DataFrame) -> pd.DataFrame:
    """Return one row per edge entered: ``edge_id``, ``entry_s`` (exit of the edge before)."""
    # Vehicles never inserted have no route record; a route and its exit times always pair up.
    driven = trips[trips["edges"].map(lambda v: isinstance(v, list) and len(v) > 0)
                   & trips["depart_s"].notna()]
    driven = driven[driven["edges"].map(len) == driven["exit_times_s"].map(len)]
    lengths = driven["edges"].map(len).to_numpy()
    edges = np.concatenate(driven["edges"].to_numpy())
    exits = np.concatenate([np.asarray(v, dtype=float) for v in driven["exit_times_s"]])
    # an edge is entered when the one before is left; a trip's first edge at its departure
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
    x, y = local_xy_m(pts[:, 0], pts[:, 1])
    # distance along the polyline at each vertex, m; interpolate lon and lat at u of the whole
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
    # chances proportional to the weights, with mean penetration_rate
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
    # Gaussian noise in metres, east and north, turned into degrees at each point's latitude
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
    # alternately a clock that runs back and GPS drift, in a random order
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
    x, y = local_xy_m(edges["lon"].to_numpy(), edges["lat"].to_numpy())
    xy = pd.DataFrame({"x": x, "y": y}, index=edges.index)
    spacing = _COUNT_SPACING_M
    # greedy by traffic: take an edge unless it is near or next to one taken; relax the spacing until enough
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


# --- the build -----------------------------------------------------------------------------

def build_twin(spec: TwinSpec, out_dir: Path, *, progress: Callable[[str], None] | None = None,
               workers: int = 1, day_cache: Path | None = None) -> TwinResult:
    """Return the twin city built in ``out_dir``: inputs a city would have, and the truth.

    The recipe: copy the network, make the hidden city (zones, routes, path flows), draw
    and simulate each day, draw the probes, then write what the city has (``input/``)
    and the truth (``truth/``).

    Parameters
    ----------
    spec : TwinSpec
        What to build; the same spec gives the same twin, file for file.
    out_dir : Path
        The twin's folder; ``input/`` and ``truth/`` are written into it.
    progress : callable, optional
        Called with a short message as the build goes (one per simulated hour of each
        day); called from worker threads, one at a time.
    workers : int
        Days simulated side by side (each is a SUMO process); the output does not
        depend on it.
    day_cache : Path, optional
        A folder keeping each simulated day, keyed by everything its SUMO run depends on
        (network, route file, true parameters, seed, micro or meso, SUMO's version): another
        probe draw of the same city (``probe_seed``) takes its days from there instead of
        simulating them again.

    Returns
    -------
    TwinResult
        Where the inputs and the truth are, and how congested the city is.

    Raises
    ------
    SimulationError
        A day's SUMO run failed or ran past ``spec.timeout_s``, or more days gridlocked
        than ``spec.max_dropped_days()`` allows.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    input_dir, truth_dir = out_dir / "input", out_dir / "truth"
    say = _serialised(progress)

    net, source, network_file = _copy_network(spec, input_dir)
    say(f"network: {len(net.edges)} drivable edges")
    city = make_city(net, spec)
    say(f"demand: {spec.trips_per_day:,.0f} trips/day over {len(city.zones)} zones, "
        f"{len(city.paths)} true paths")
    plans, route_files = _write_day_plans(city, spec, truth_dir)
    outcomes, dates, dropped = _simulate_days(spec, network_file, city, route_files, plans, say,
                                              workers=workers, day_cache=day_cache)

    days_truth, probe_tables, link_tables, day_summaries = [], [], [], []
    for day, ((sim, summary), plan) in enumerate(zip(outcomes, plans, strict=True)):
        trips = _day_truth(city, net, plan, sim, day, dates[day])
        link_tables.append(_entries(trips).assign(day=day))
        probe_tables.append(_draw_day_probes(trips, net, spec, day))
        days_truth.append(trips)
        day_summaries.append(_day_summary(trips, summary, day, dates[day]))

    probes = _make_abnormal(pd.concat(probe_tables, ignore_index=True), net, spec)
    truth = _observed_truth(pd.concat(days_truth, ignore_index=True), probes, net)
    entries = pd.concat(link_tables, ignore_index=True)
    link_flow = _hourly_link_flow(entries)
    count_links = _choose_count_links(net, entries, spec.n_count_links)
    counts = _counts(link_flow, count_links, spec.n_days)
    say(f"probes: {len(probes):,} ({int((probes['abnormal'] != '').sum())} abnormal); "
        f"counts on {len(count_links)} links")

    trips_file, counts_file = _write_inputs(input_dir, probes, counts, network_file, spec, say)
    congestion = congestion_report(truth) | {"days": day_summaries, "dropped_days": dropped}
    _write_truth(truth_dir, city, plans, link_flow, truth, probes, congestion, spec,
                 source=source, count_links=count_links, dates=dates)
    wall_time_s = time.perf_counter() - start
    say(f"twin built in {wall_time_s:.0f} s")
    return TwinResult(
        spec=spec, out_dir=out_dir, trips_file=trips_file, counts_file=counts_file,
        network_file=network_file, truth_dir=truth_dir, congestion=congestion,
        n_vehicles=len(truth), n_probes=len(probes),
        n_abnormal=int((probes["abnormal"] != "").sum()), wall_time_s=wall_time_s,
    )


def _serialised(progress: Callable[[str], None] | None) -> Callable[[str], None]:
    """Return ``progress`` behind a lock (the days' threads report through it), or a no-op.

    Parameters
    ----------
    progress : callable or None
        The caller's progress callback.

    Returns
    -------
    callable
        Takes one message; safe to call from several threads.
    """
    lock = threading.Lock()

    def say(message: str) -> None:
        if progress is not None:
            with lock:
                progress(message)

    return say


def _copy_network(spec: TwinSpec, input_dir: Path) -> tuple[Network, Path, Path]:
    """Return the parsed network, its source file and its copy among the city's inputs.

    Parameters
    ----------
    spec : TwinSpec
        Names the network (None: the bundled one).
    input_dir : Path
        The twin's ``input/`` folder; the copy keeps the source's compression.

    Returns
    -------
    tuple of (Network, Path, Path)
        The network, the file it was read from, and ``input/network.net.xml(.gz)``.
    """
    source = spec.network_file()
    net = read_network(source)
    name = "network.net.xml.gz" if source.suffix == ".gz" else "network.net.xml"
    network_file = input_dir / name
    with io.atomic_path(network_file) as tmp:
        shutil.copyfile(source, tmp)
    return net, source, network_file


def _write_day_plans(city: City, spec: TwinSpec, truth_dir: Path) -> tuple[list[pd.DataFrame], list[Path]]:
    """Return each day's drawn vehicles and the true route file written for it.

    Parameters
    ----------
    city : City
        The hidden city (its path flows are the days' Poisson means).
    spec : TwinSpec
        Days, seed and the vehicle types the route files define.
    truth_dir : Path
        The twin's ``truth/`` folder; files go to ``routes/day{d}.rou.xml``, and route
        files of an earlier, longer build here are removed.

    Returns
    -------
    tuple of (list of DataFrame, list of Path)
        Per day, its vehicles (``draw_day``) and its route file.
    """
    for stale in (truth_dir / "routes").glob("day*.rou.xml"):  # of an earlier build here
        stale.unlink()
    plans = [_write_day_plan(city, spec, day, truth_dir / "routes" / f"day{day}.rou.xml")
             for day in range(spec.n_days)]
    return plans, [truth_dir / "routes" / f"day{day}.rou.xml" for day in range(spec.n_days)]


def _write_day_plan(city: City, spec: TwinSpec, day: int, route_file: Path) -> pd.DataFrame:
    """Return weekday ``day``'s drawn vehicles (``draw_day``), written as a true route file to ``route_file``."""
    vehicles = draw_day(city, spec, day)
    write_route_file(route_file, vehicles, [" ".join(e) for e in city.paths["edges"]], spec.vehicle_types())
    return vehicles


def _simulate_days(spec: TwinSpec, network_file: Path, city: City, route_files: list[Path],
                   plans: list[pd.DataFrame], say: Callable[[str], None], *, workers: int,
                   day_cache: Path | None = None,
                   ) -> tuple[list[tuple[pd.DataFrame, dict[str, float]]], list[dt.date], list[dict[str, Any]]]:
    """Return each kept day's SUMO trip records and run summary, its date, and the days dropped.

    With ``spec.max_teleports`` a day SUMO stops as gridlocked is dropped and the next
    weekday (its own demand draw, seed and date) is simulated in its place, as a city
    leaves a day of a network-wide incident out of its typical weekday; the kept days
    keep their weekday order and are numbered 0, 1, … in it.

    Parameters
    ----------
    spec : TwinSpec
        The true parameters, the seed, micro or meso, the wall-clock and teleport limits.
    network_file : Path
        The network the truth is simulated on (the city's input copy).
    city : City
        The hidden city, for a replacement day's demand.
    route_files, plans : list
        Each day's true route file and vehicle table (``_write_day_plans``); updated in
        place to the kept days.
    say : callable
        Progress, once per simulated hour of each day and when a day is done.
    workers : int
        Days simulated side by side, each a SUMO process of its own.
    day_cache : Path, optional
        Where each day's outcome is kept and looked up (see `build_twin`).

    Returns
    -------
    outcomes : list of (DataFrame, dict)
        Per kept day, in day order: SUMO's trip table without its vehicle type, with a
        ``teleports`` count per vehicle; and the run's summary.
    dates : list of datetime.date
        The kept days' dates.
    dropped : list of dict
        The gridlocked days left out: weekday number, date, teleports, trips not arrived.

    Raises
    ------
    SimulationError
        A day's SUMO run failed or ran past ``spec.timeout_s``, or more than
        ``spec.max_dropped_days()`` days gridlocked; days not started are cancelled.
    """
    calendar = spec.dates(spec.n_days + spec.max_dropped_days())
    index = list(range(spec.n_days))  # the weekday each kept day is

    def simulate(day: int, plan: pd.DataFrame, route_file: Path) -> tuple[pd.DataFrame, dict[str, float]]:
        label = f"day {day + 1}/{spec.n_days} ({calendar[day]}, {len(plan):,} trips)"
        last_hour = [-1]

        def on_step(t: float) -> None:
            if int(t // HOUR_S) > last_hour[0]:
                last_hour[0] = int(t // HOUR_S)
                say(f"{label}: simulated {last_hour[0]:02d}:00")

        cached = None if day_cache is None else _day_cache_files(day_cache, spec, network_file, route_file, day)
        if cached is not None and all(p.exists() for p in cached):
            trips, summary = pd.read_pickle(cached[0]), json.loads(cached[1].read_text())
            if _cached_day_holds(trips, summary, spec.max_teleports):
                say(f"{label}: from the day cache {cached[0].parent}")
                return trips, summary
        result = run_simulation(network_file, [route_file], parameters=spec.true_parameters,
                                seed=day_seed(spec.seed, day), timeout_s=spec.timeout_s,
                                max_teleports=spec.max_teleports, progress=on_step,
                                microscopic=spec.microscopic, log_teleports=True)
        say(f"{label}: done in {result.summary['wall_time_s']:.1f} s, "
            f"throughput {result.throughput:.2%}")
        assert result.teleports is not None  # run with log_teleports=True
        teleports = result.teleports.groupby("vehicle_id").size().rename("teleports")
        trips = result.trips.drop(columns="vehicle_type").merge(teleports, on="vehicle_id", how="left")
        trips["teleports"] = trips["teleports"].fillna(0).astype(int)
        summary = result.summary | {"max_teleports": spec.max_teleports}
        if cached is not None:
            with io.atomic_path(cached[0]) as tmp:  # a pickle: the table comes back exactly, dtypes and all
                trips.to_pickle(tmp, compression=None)
            io.write_json(cached[1], summary)
        return trips, summary

    done: dict[int, tuple[pd.DataFrame, dict[str, float]]] = {}
    dropped: list[dict[str, Any]] = []
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        # A replacement starts as soon as its gridlocked day ends. Which position it takes
        # depends on the order the days end in, the days kept do not: the first n_days
        # weekdays that clear, sorted below.
        running = {pool.submit(simulate, k, plans[k], route_files[k]): k for k in range(spec.n_days)}
        try:
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in sorted(finished, key=lambda f: index[running[f]]):
                    k = running.pop(future)
                    trips, summary = future.result()
                    if not summary.get("gridlocked"):
                        done[k] = (trips, summary)
                        continue
                    dropped.append(_dropped_day(index[k], calendar, plans[k], trips, summary))
                    if len(dropped) > spec.max_dropped_days():
                        raise SimulationError(_too_many_gridlocked(spec, dropped))
                    day, index[k] = index[k], spec.n_days + len(dropped) - 1
                    plans[k] = _write_day_plan(city, spec, index[k], route_files[k])  # over the dropped day's
                    say(f"day {day + 1} ({calendar[day]}) gridlocked: SUMO stopped it past {spec.max_teleports} "
                        f"teleports; dropped, weekday {index[k] + 1} ({calendar[index[k]]}) simulated in its place")
                    running[pool.submit(simulate, index[k], plans[k], route_files[k])] = k
        except BaseException:
            for future in running:  # days not started yet need not run
                future.cancel()
            raise
    dropped.sort(key=lambda d: d["weekday"])
    outcomes = [done[k] for k in range(spec.n_days)]
    # Kept days in weekday order (a replacement comes last), their route files renamed to match.
    order = sorted(range(spec.n_days), key=index.__getitem__)
    if order != list(range(spec.n_days)):
        staged = [route_files[k].rename(route_files[k].with_suffix(".moving")) for k in order]
        for position, (k, path) in enumerate(zip(order, staged, strict=True)):
            route_files[k] = path.rename(path.with_name(f"day{position}.rou.xml"))
        outcomes = [outcomes[k] for k in order]
        plans[:] = [plans[k] for k in order]
        route_files[:] = [route_files[k] for k in order]
        index = [index[k] for k in order]
    return outcomes, [calendar[d] for d in index], dropped


def _dropped_day(day: int, calendar: Sequence[dt.date], plan: pd.DataFrame, trips: pd.DataFrame,
                 summary: Mapping[str, float]) -> dict[str, Any]:
    """Return the record of a gridlocked day left out of the twin (``congestion.json``, ``dropped_days``)."""
    return {"weekday": day, "date": calendar[day].isoformat(), "trips": len(plan),
            "teleports": int(trips["teleports"].sum()), "not_arrived": int(len(plan) - trips["arrived"].sum()),
            "wall_time_s": summary["wall_time_s"]}


def _too_many_gridlocked(spec: TwinSpec, dropped: Sequence[Mapping[str, Any]]) -> str:
    """Return the error of a build with more gridlocked days than it may drop, and what to change."""
    weekdays = sorted(d["weekday"] + 1 for d in dropped)
    return (f"{len(dropped)} twin days gridlocked (SUMO stopped them past {spec.max_teleports} teleports; "
            f"weekdays {weekdays}), more than the {spec.max_dropped_days()} a build of {spec.n_days} days may "
            f"drop: the demand is too heavy for this network; lower trips_per_day ({spec.trips_per_day:,.0f}) "
            "or add lanes.")


def _cached_day_holds(trips: pd.DataFrame, summary: Mapping[str, Any], max_teleports: int | None) -> bool:
    """Return whether a day cached with one teleport limit is the day a run with ``max_teleports`` gives.

    The limit only stops a run: a day that finished below it is the same day with any
    limit above it or none; a gridlocked one only with the limit it stopped at.
    """
    if summary.get("gridlocked"):
        return summary.get("max_teleports") == max_teleports
    return max_teleports is None or int(trips["teleports"].sum()) <= max_teleports


def _day_cache_files(day_cache: Path, spec: TwinSpec, network_file: Path, route_file: Path,
                     day: int) -> tuple[Path, Path]:
    """Return the (trips, summary) files of a day's SUMO run in ``day_cache``, named by what the run depends on."""
    h = hashlib.sha256()
    for path in (network_file, route_file):
        h.update(hashlib.sha256(Path(path).read_bytes()).digest())
    # Not the wall-clock or teleport limits: a day that ran to its end is the same day
    # whatever they are (`_cached_day_holds` checks a cached day against the limit).
    h.update(json.dumps({"parameters": spec.true_parameters, "seed": day_seed(spec.seed, day),
                         "microscopic": spec.microscopic, "sumo": sumo_version()},
                        sort_keys=True, default=str).encode())
    stem = Path(day_cache) / h.hexdigest()[:24]
    return stem.with_suffix(".trips.pkl"), stem.with_suffix(".summary.json")


def _day_truth(city: City, net: Network, plan: pd.DataFrame, sim: pd.DataFrame, day: int,
               date: dt.date) -> pd.DataFrame:
    """Return the day's truth trip table: every planned vehicle, its path and what SUMO made of it.

    Parameters
    ----------
    city : City
        The true paths (their ids, zones and planned edges).
    net : Network
        For the route lengths of the speed from the scheduled departure.
    plan : DataFrame
        The day's vehicles (``draw_day``).
    sim : DataFrame
        SUMO's trip records of the day (``_simulate_days``); a vehicle never inserted has none.
    day : int
        The twin day (0-based).
    date : datetime.date
        Its date.

    Returns
    -------
    DataFrame
        One row per planned vehicle: ``day``, ``date``, the plan's and SUMO's columns,
        ``path_id``, origin and destination zone, ``rerouted``, ``schedule_speed_mps``.
    """
    trips = plan.merge(sim, on="vehicle_id", how="left", validate="one_to_one")
    trips["arrived"] = trips["arrived"].fillna(False).astype(bool)
    trips.insert(0, "day", day)
    trips.insert(1, "date", date)
    path = city.paths.iloc[trips["path_index"].to_numpy()]
    trips["path_id"] = path["path_id"].to_numpy()
    trips["origin_zone"] = path["origin_zone"].to_numpy()
    trips["destination_zone"] = path["destination_zone"].to_numpy()
    trips["teleports"] = trips["teleports"].fillna(0).astype(int)
    trips["reroute_count"] = trips["reroute_count"].fillna(0).astype(int)
    trips["rerouted"] = _rerouted(trips["edges"], path["edges"])
    trips["schedule_speed_mps"] = _schedule_speed_mps(trips, net)
    return trips


def _draw_day_probes(trips: pd.DataFrame, net: Network, spec: TwinSpec, day: int) -> pd.DataFrame:
    """Return the day's probe trips as the city records them; mark them in ``trips`` (``is_probe``).

    Parameters
    ----------
    trips : DataFrame
        The day's truth (``_day_truth``); gains the column ``is_probe`` in place.
    net : Network
        For the probes' noisy origin and destination points.
    spec : TwinSpec
        Penetration rate, length bias, GPS noise and the probe draw's seed.
    day : int
        The twin day (0-based); each day draws from a stream of its own.

    Returns
    -------
    DataFrame
        The probes: starting at their scheduled departure, with ``trip_id`` and
        origin/destination lon/lat.
    """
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
    # The same stream draws the points after the probes, origins before destinations.
    probes["origin_lon"], probes["origin_lat"] = _gps_points(
        net, probes["edges"].map(lambda v: v[0]), rng, spec.gps_noise_m)
    probes["destination_lon"], probes["destination_lat"] = _gps_points(
        net, probes["edges"].map(lambda v: v[-1]), rng, spec.gps_noise_m)
    return probes


def _day_summary(trips: pd.DataFrame, summary: Mapping[str, float], day: int, date: dt.date) -> dict[str, Any]:
    """Return one day's line of ``congestion.json``: throughput, teleports, time loss, peaks.

    Parameters
    ----------
    trips : DataFrame
        The day's truth with ``is_probe`` (``_draw_day_probes``).
    summary : mapping
        SUMO's run summary of the day (teleports, wall time).
    day : int
        The twin day (0-based).
    date : datetime.date
        Its date.

    Returns
    -------
    dict
        Plain JSON values.
    """
    day_congestion = congestion_report(trips)
    return {
        "day": day, "date": date.isoformat(), "trips": len(trips),
        "arrived": int(trips["arrived"].sum()), "throughput": float(trips["arrived"].mean()),
        "teleports": summary.get("teleports", 0.0), "wall_time_s": summary["wall_time_s"],
        "mean_time_loss_s": float(trips.loc[trips["arrived"], "time_loss_s"].mean()),
        "interval_time_loss_s": [i["mean_time_loss_s"] for i in day_congestion["intervals"]],
        "mean_depart_delay_s": day_congestion["day"]["mean_depart_delay_s"],
        "slow_trip_share": day_congestion["day"]["slow_trip_share"],
        "rerouted_share": float(trips.loc[trips["arrived"], "rerouted"].mean()),
        "ratio_am_peak_to_midday": day_congestion["ratio_am_peak_to_midday"],
        "ratio_pm_peak_to_midday": day_congestion["ratio_pm_peak_to_midday"],
    }


def _observed_truth(truth: pd.DataFrame, probes: pd.DataFrame, net: Network) -> pd.DataFrame:
    """Return the truth of all days with what the city observed: trip ids, abnormal kinds, speed rule.

    Parameters
    ----------
    truth : DataFrame
        Every day's truth (``_day_truth``), stacked.
    probes : DataFrame
        The probes with their data errors (``_make_abnormal``).
    net : Network
        For the route lengths of the speed rule.

    Returns
    -------
    DataFrame
        ``truth`` with ``trip_id``, ``abnormal`` (empty for a normal probe or no probe),
        ``observed_arrival_s`` and ``outside_speed_limits``.
    """
    truth = truth.merge(probes[["day", "vehicle_id", "trip_id", "abnormal",
                                "arrival_s"]].rename(columns={"arrival_s": "observed_arrival_s"}),
                        on=["day", "vehicle_id"], how="left")
    truth["abnormal"] = truth["abnormal"].fillna("")
    # Congestion alone pushes some real trips below 5 mph; the cleaning rule drops them
    # too, so the truth says which trips, as the city sees them, break the speed limits.
    observed = truth["observed_arrival_s"].fillna(truth["arrival_s"])
    truth["outside_speed_limits"] = truth["arrived"] & _outside_speed_limits(
        truth["edges"], truth["scheduled_depart_s"], observed, net)
    return truth


def _hourly_link_flow(entries: pd.DataFrame) -> pd.DataFrame:
    """Return the true link flow: vehicles entering each edge per day and hour.

    Parameters
    ----------
    entries : DataFrame
        One row per edge entered (``_entries``) with its ``day``.

    Returns
    -------
    DataFrame
        ``edge_id``, ``day``, ``interval`` (the hour, past 24 for trips after midnight),
        ``entries``, ``begin_s``, ``end_s``.
    """
    entries["interval"] = (entries["entry_s"] // HOUR_S).astype(int)
    link_flow = (entries.groupby(["edge_id", "day", "interval"]).size()
                 .rename("entries").reset_index())
    link_flow["begin_s"] = link_flow["interval"] * HOUR_S
    link_flow["end_s"] = link_flow["begin_s"] + HOUR_S
    return link_flow


def _write_inputs(input_dir: Path, probes: pd.DataFrame, counts: pd.DataFrame, network_file: Path,
                  spec: TwinSpec, say: Callable[[str], None]) -> tuple[Path, Path]:
    """Write what the city has besides its network: the probe trips, the counts, the raw GPS.

    Parameters
    ----------
    input_dir : Path
        The twin's ``input/`` folder.
    probes : DataFrame
        The probe trips, abnormal ones among them.
    counts : DataFrame
        Hourly counts (``_counts``).
    network_file : Path
        The network copy the GPS is sampled on.
    spec : TwinSpec
        Whether and how to write raw GPS (``spec.gps``), and the probe draw's seed.
    say : callable
        Progress.

    Returns
    -------
    tuple of (Path, Path)
        ``input/trips.parquet`` and ``input/counts.parquet``.
    """
    trips_file = io.write_trips(input_dir / "trips.parquet", probes.sort_values(
        ["date", "depart_s", "trip_id"]).reset_index(drop=True))
    counts_file = io.write_counts(input_dir / "counts.parquet", counts)
    if spec.gps.enabled:  # the same probe trips as raw GPS fixes, for a calibration from GPS
        write_probe_gps(io.read_trips(trips_file), network_file, input_dir / "gps_points.parquet", spec.gps,
                        probe_seed=spec.probe_draw_seed())
        say(f"GPS: fixes every {spec.gps.interval_s:g} s (noise {spec.gps.noise_m:g} m) in input/gps_points.parquet")
    return trips_file, counts_file


_TRUTH_TRIP_COLUMNS = [
    "day", "date", "vehicle_id", "path_id", "origin_zone", "destination_zone", "scheduled_depart_s",
    "depart_s", "arrival_s", "travel_time_s", "time_loss_s", "depart_delay_s", "route_length_m", "arrived",
    "is_probe", "trip_id", "abnormal", "outside_speed_limits", "vehicle_type", "reroute_count", "rerouted",
    "teleports", "schedule_speed_mps",
]


def _write_truth(truth_dir: Path, city: City, plans: Sequence[pd.DataFrame], link_flow: pd.DataFrame,
                 truth: pd.DataFrame, probes: pd.DataFrame, congestion: Mapping[str, Any], spec: TwinSpec, *,
                 source: Path, count_links: Sequence[str], dates: Sequence[dt.date]) -> None:
    """Write the truth beside the inputs: flows, zones, trips, congestion and ``parameters.json``.

    Parameters
    ----------
    truth_dir : Path
        The twin's ``truth/`` folder (the route files are there already).
    city : City
        The hidden zones, access edges and true paths.
    plans : sequence of DataFrame
        Each day's vehicles, for the realised path flows.
    link_flow : DataFrame
        The true hourly link flow (``_hourly_link_flow``).
    truth : DataFrame
        The truth trip table (``_observed_truth``).
    probes : DataFrame
        The probe trips the city has.
    congestion : mapping
        What ``congestion.json`` holds.
    spec : TwinSpec
        The build's spec, recorded in ``parameters.json``.
    source : Path
        The network file the twin was built on.
    count_links : sequence of str
        The counted edges.
    dates : sequence of datetime.date
        The kept days' dates (a gridlocked day's is missing).
    """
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
    io.write_table(truth_dir / "trips.parquet", truth[_TRUTH_TRIP_COLUMNS])
    io.write_json(truth_dir / "congestion.json", dict(congestion))
    abnormal = probes["abnormal"] != ""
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
        "count_links": list(count_links),
        "n_paths": len(city.paths),
        "n_probes": len(probes),
        "n_abnormal": int(abnormal.sum()),
        "n_normal_probes_outside_speed_limits": int(
            (truth["is_probe"] & truth["outside_speed_limits"] & (truth["abnormal"] == "")).sum()),
    })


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
    # every count link and hour, zero where nobody entered; the mean over the days
    total = within.groupby(["edge_id", "interval"])["entries"].sum().reindex(grid, fill_value=0)
    counts = (total / n_days).rename("count").reset_index()
    counts["begin_s"] = counts["interval"] * HOUR_S
    counts["end_s"] = counts["begin_s"] + HOUR_S
    counts["weight"] = 1.0
    return counts[["edge_id", "begin_s", "end_s", "count", "weight"]]


def _truth_flows(city: City, plans: Sequence[pd.DataFrame], n_days: int) -> pd.DataFrame:
    """Return the true path flow per hour: expected and realised trips per average day."""
    n_paths = len(city.paths)
    # realised vehicles per hour and path, summed over the days
    realised = np.zeros((24, n_paths))
    for plan in plans:
        hour = (plan["scheduled_depart_s"] // HOUR_S).astype(int).to_numpy()
        np.add.at(realised, (hour, plan["path_index"].to_numpy()), 1.0)
    # one row per (hour, path), hour-major as path_flow ravels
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
