"""Stage 8: the full-scale weekday demand as SUMO vehicles, and the uniform up-sampling baseline.

Each path's whole vehicles of an interval get departure times drawn the way the probes
of that path (else of its OD pair, else of the interval) departed, jittered a little so
that identical probes do not stack. The probe trips of one reference day go in as
vehicles of their own — their own route and departure, id ``probe_<trip_id>`` — so
that the supply stage can compare each to its observation; they stand in for that
many of the estimated vehicles of their path, so the total stays as estimated.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from calibration import io
from calibration._arrays import as_python_lists, interval_by_end

PROBE_PREFIX = "probe_"


def probe_vehicle_id(trip_id: str) -> str:
    """Return the SUMO vehicle id of the vehicle that replays probe trip ``trip_id``."""
    return f"{PROBE_PREFIX}{trip_id}"


REFERENCE_DAY_MIN_TRIPS = 0.75  # "typical": of the busiest probe day's trips, so that the tagged sample stays large


def probe_days(trips: pd.DataFrame, *, reference: str = "most_trips",
               intervals_s: Sequence[tuple[float, float]] | None = None) -> list:
    """Return the days of the probe trips, the reference day first.

    ``reference="most_trips"``: the day with the most trips first, then by trips and date.
    ``reference="typical"``: the days by how near their trips' mean trip time (arrival less
    scheduled departure) in each main interval of ``intervals_s`` (all but the first and
    the last) comes to every probe day's mean, in seconds as a root mean square over the
    main intervals (the λ term's own measure of an interval; `typical_day_distance`), among
    the days with at least ``REFERENCE_DAY_MIN_TRIPS`` of the busiest day's trips and trips
    in every main interval that has any; then the others by trips. One day's peak is one realisation (on the jam twin
    a day's PM is 10 % from the other days' mean as a standard deviation), and SPSA's
    trip-by-trip term replays the reference day: a typical one keeps that term and the
    typical weekday from pulling apart.

    Draw j of the weekday (``departures.draws``) replays day ``probe_days(...)[j]``'s probes.
    """
    counts = trips["date"].value_counts()
    if not len(counts):
        return []
    first = counts.idxmax()
    by_trips = [first, *sorted((d for d in counts.index if d != first), key=lambda d: (-counts[d], str(d)))]
    if reference == "most_trips":
        return by_trips
    if reference != "typical":
        msg = f"reference {reference!r}: choose 'most_trips' or 'typical'."
        raise ValueError(msg)
    if intervals_s is None or len(intervals_s) < 3:
        msg = "reference 'typical' needs intervals_s with a warm-up, at least one main interval and a cool-down."
        raise ValueError(msg)
    distance = typical_day_distance(trips, intervals_s)
    eligible = distance[(counts.reindex(distance.index) >= REFERENCE_DAY_MIN_TRIPS * counts.max())].dropna()
    typical = sorted(eligible.index, key=lambda d: (eligible[d], str(d)))
    return [*typical, *(d for d in by_trips if d not in eligible.index)]


def typical_day_distance(trips: pd.DataFrame, intervals_s: Sequence[tuple[float, float]]) -> pd.Series:
    """Return each probe day's root mean square, over the main intervals, of its mean trip time less every day's, s.

    A trip belongs to the interval it departs in. A main interval without any trip is left
    out; a day without trips in a main interval that other days have trips in is NaN.
    """
    dates = trips["date"].to_numpy()
    depart = trips["depart_s"].to_numpy(float)
    time_s = trips["arrival_s"].to_numpy(float) - depart
    squares = []
    for begin, end in list(intervals_s)[1:-1]:
        inside = (depart >= begin) & (depart < end) & np.isfinite(time_s)
        if inside.any():  # an interval without any probe trip says nothing of the days
            day_mean = pd.Series(time_s[inside]).groupby(dates[inside]).mean()
            squares.append((day_mean - time_s[inside].mean()) ** 2)
    if not squares:
        return pd.Series(np.nan, index=pd.unique(dates), name="rms_s")
    table = pd.concat(squares, axis=1).reindex(pd.unique(dates))
    return np.sqrt(table.mean(axis=1, skipna=False)).rename("rms_s")


def departure_draw_seed(seed: int, j: int) -> int:
    """Return the seed of the departures of draw ``j`` of the weekday, of a run with ``seed``.

    Draw 0 keeps ``seed``, so one draw (``departures.draws: 1``) writes the route file it always did.
    """
    if j < 0:
        msg = f"a departure draw is numbered from 0; got j={j}"
        raise ValueError(msg)
    return seed if j == 0 else 7 * 10**6 + seed * 1000 + j


@dataclass(frozen=True)
class Demand:
    """One weekday of vehicles.

    Attributes
    ----------
    vehicles
        ``vehicle_id``, ``depart_s``, ``path_id`` (−1 for a probe whose own route
        is used), ``interval``, ``is_probe``, ``trip_id`` (probes only), ``edges``.
    routes
        The distinct routes, ``route_id`` → edges (shared by vehicles in the file).
    """

    vehicles: pd.DataFrame
    reference_date: object | None = None

    def per_interval(self) -> pd.Series:
        """Return the number of vehicles in each interval."""
        return self.vehicles.groupby("interval").size()


def _draw_from_pools(
    rng: np.random.Generator, pool_s: np.ndarray, start: np.ndarray, size: np.ndarray,
    begin_s: np.ndarray, end_s: np.ndarray, jitter_s: float, pool_weight: np.ndarray | None = None,
) -> np.ndarray:
    """Return one departure per vehicle in [begin_s, end_s), resampled from its pool with jitter.

    Vehicle ``i`` draws from ``pool_s[start[i] : start[i] + size[i]]`` (each departure with
    probability proportional to its ``pool_weight``, equal without), shifted by a
    uniform jitter and reflected at the interval's edges so the profile is kept near them
    too; a vehicle with an empty pool (``size`` 0) departs uniformly in its interval.
    All arguments but ``pool_s``, ``pool_weight`` and ``jitter_s`` are per vehicle.
    """
    n = len(start)
    has_pool = size > 0
    if pool_weight is None or not len(pool_s):
        pick = start + np.floor(rng.random(n) * size).astype(np.int64)
    else:
        # Inverse CDF within each vehicle's slice of the cumulative weights.
        cumulative = np.cumsum(pool_weight, dtype=float)
        last = np.maximum(start + size - 1, 0)
        below = np.where(start > 0, cumulative[np.maximum(start - 1, 0)], 0.0)
        target = below + rng.random(n) * (cumulative[last] - below)
        pick = np.clip(np.searchsorted(cumulative, target, side="right"), start, last)
    picked = pool_s[np.where(has_pool, pick, 0)] if len(pool_s) else np.zeros(n)
    times = picked + rng.uniform(-jitter_s, jitter_s, n)
    times = np.where(times < begin_s, 2 * begin_s - times, times)
    times = np.where(times >= end_s, 2 * end_s - times - 1e-3, times)
    times = np.clip(times, begin_s, np.nextafter(end_s, begin_s))
    return np.where(has_pool, times, rng.uniform(begin_s, end_s))


def _pools(trips: pd.DataFrame, levels: Sequence[list[str]]) -> tuple[np.ndarray, np.ndarray, list[pd.DataFrame]]:
    """Return the probe departures and weights grouped by each level's keys, and each level's groups.

    The departures of one group are contiguous in the returned arrays; each level's table
    holds its key columns, ``start`` (position of the group's first departure) and ``size``.
    """
    parts, weights, tables, offset = [], [], [], 0
    for keys in levels:
        ordered = trips.dropna(subset=keys).sort_values(keys, kind="stable")
        groups = ordered.groupby(keys, sort=False).size().rename("size").reset_index()
        groups["start"] = offset + np.concatenate([[0], np.cumsum(groups["size"].to_numpy())[:-1]]).astype(np.int64)
        parts.append(ordered["depart_s"].to_numpy(float))
        weights.append(ordered["weight"].to_numpy(float) if "weight" in ordered else np.ones(len(ordered)))
        tables.append(groups)
        offset += len(ordered)
    if not parts:
        return np.empty(0), np.empty(0), tables
    return np.concatenate(parts), np.concatenate(weights), tables


def build_demand(
    path_vehicles: pd.DataFrame,
    paths: pd.DataFrame,
    trips: pd.DataFrame,
    *,
    intervals_s: Sequence[tuple[float, float]],
    reference_date: object | None = None,
    jitter_s: float = 300.0,
    seed: int = 0,
) -> Demand:
    """Return the weekday's vehicles: estimated path vehicles plus the reference day's probes.

    Parameters
    ----------
    path_vehicles
        ``interval``, ``path_id``, ``vehicles`` (whole vehicles from rounding).
    paths
        The path set (``path_id``, ``origin_zone``, ``destination_zone``, ``edges``).
    trips
        The cleaned probe trips with ``path_id`` (their representative path),
        ``date``, ``depart_s``, ``edges``, and optionally ``weight``: how many observed
        trips each stands for in the departure profile (default 1; see
        :meth:`calibration.cleaning.CleaningResult.departure_weights`).
    reference_date
        The day whose probes replay as tagged vehicles; default the day
        with the most probe trips (`probe_days`). None of them if ``reference_date`` is False.
    """
    rng = np.random.default_rng(seed)
    trips = trips.copy()
    trips["interval"] = interval_by_end(trips["depart_s"].to_numpy(float), intervals_s)
    if reference_date is None:
        reference_date = probe_days(trips)[0]
    reference = trips[trips["date"] == reference_date] if reference_date is not False else trips.iloc[:0]
    taken = reference.groupby(["interval", "path_id"]).size().rename("taken").reset_index()

    od_of_path = paths.set_index("path_id")[["origin_zone", "destination_zone"]]
    trips = trips.join(od_of_path, on="path_id")
    edges_of_path = paths.set_index("path_id")["edges"]

    # Each path's vehicles depart the way its probes did in the interval, else those of
    # its OD pair, else those of the interval (a pool per level, looked up by merge).
    levels = [["interval", "path_id"], ["interval", "origin_zone", "destination_zone"], ["interval"]]
    pool_s, pool_weight, tables = _pools(trips, levels)
    wanted = (path_vehicles[["interval", "path_id", "vehicles"]]
              .merge(taken, on=["interval", "path_id"], how="left")
              .join(od_of_path, on="path_id"))
    wanted["n"] = wanted["vehicles"].astype(np.int64) - wanted["taken"].fillna(0).astype(np.int64)
    wanted = wanted[wanted["n"] > 0].reset_index(drop=True)
    start = np.zeros(len(wanted), dtype=np.int64)
    size = np.zeros(len(wanted), dtype=np.int64)
    for keys, table in zip(levels, tables, strict=True):
        found = wanted[keys].merge(table, on=keys, how="left")
        use = (size == 0) & found["size"].notna().to_numpy()
        start[use] = found["start"].to_numpy()[use].astype(np.int64)
        size[use] = found["size"].to_numpy()[use].astype(np.int64)
    row = np.repeat(np.arange(len(wanted)), wanted["n"].to_numpy())
    interval = wanted["interval"].to_numpy(np.int64)[row]
    bounds = np.asarray(intervals_s, dtype=float)
    depart = _draw_from_pools(rng, pool_s, start[row], size[row], bounds[interval, 0], bounds[interval, 1],
                              jitter_s, pool_weight)
    vehicles = pd.DataFrame({"interval": interval, "path_id": wanted["path_id"].to_numpy()[row],
                             "depart_s": depart, "is_probe": False, "trip_id": None})
    vehicles["edges"] = vehicles["path_id"].map(edges_of_path)
    probes = pd.DataFrame({
        "interval": reference["interval"].to_numpy(),
        "path_id": reference["path_id"].to_numpy(),
        "depart_s": reference["depart_s"].to_numpy(float),
        "is_probe": True,
        "trip_id": reference["trip_id"].to_numpy(),
        "edges": as_python_lists(reference["edges"]),
    })
    return _with_ids(pd.concat([vehicles, probes], ignore_index=True), "v", reference_date)


def _with_ids(vehicles: pd.DataFrame, prefix: str, reference_date: object) -> Demand:
    """Return the vehicles sorted by departure with ids: ``probe_<trip_id>`` or prefix + position."""
    vehicles = vehicles.sort_values("depart_s", kind="stable").reset_index(drop=True)
    vehicles["vehicle_id"] = [
        probe_vehicle_id(t) if p else f"{prefix}{i}"
        for i, (p, t) in enumerate(zip(vehicles["is_probe"], vehicles["trip_id"], strict=True))
    ]
    return Demand(vehicles=vehicles[["vehicle_id", "depart_s", "path_id", "interval", "is_probe",
                                     "trip_id", "edges"]], reference_date=reference_date)


def upsample_probes(
    trips: pd.DataFrame,
    *,
    penetration_rates: Sequence[float],
    intervals_s: Sequence[tuple[float, float]],
    n_days: int | None = None,
    reference_date: object | None = None,
    jitter_s: float = 300.0,
    seed: int = 0,
) -> Demand:
    """Return the baselines' demand: every probe trip repeated 1/(penetration × days) times.

    This is the paper's uniform up-sampling: each observed trip, on its own route,
    stands for the trips it samples, pooled over the observed days. Long and rare
    routes are up-sampled as much as common ones — the weakness the method removes.
    The reference day's probes are tagged as in ``build_demand``.
    """
    rng = np.random.default_rng(seed)
    n_days = n_days or int(trips["date"].nunique())
    if reference_date is None:
        reference_date = probe_days(trips)[0]
    intervals = interval_by_end(trips["depart_s"].to_numpy(float), intervals_s)
    factor = 1.0 / (np.asarray(penetration_rates, dtype=float)[intervals] * n_days)
    # stochastic rounding keeps the expected total exact
    copies = np.floor(factor).astype(int) + (rng.random(len(trips)) < factor % 1)
    is_reference = (trips["date"] == reference_date).to_numpy()
    # A reference-day probe replays itself and stands for one of its copies.
    extra = np.maximum(np.where(is_reference, copies - 1, copies), 0)
    row = np.repeat(np.arange(len(trips)), extra)
    depart_s = trips["depart_s"].to_numpy(float)
    bounds = np.asarray(intervals_s, dtype=float)[intervals[row]]
    # Each copy draws from a pool of one departure, its own trip's.
    depart = _draw_from_pools(rng, depart_s, row, np.ones(len(row), dtype=np.int64), bounds[:, 0],
                              bounds[:, 1], jitter_s)
    reference = np.flatnonzero(is_reference)
    # Python lists only for the trips that become vehicles, one list per trip shared by its copies.
    used, at = np.unique(np.concatenate([reference, row]), return_inverse=True)
    edges = as_python_lists(trips["edges"].iloc[used])[at]
    vehicles = pd.concat([
        pd.DataFrame({"interval": intervals[reference], "depart_s": depart_s[reference], "is_probe": True,
                      "trip_id": trips["trip_id"].to_numpy()[reference], "edges": edges[:len(reference)]}),
        pd.DataFrame({"interval": intervals[row], "depart_s": depart, "is_probe": False, "trip_id": None,
                      "edges": edges[len(reference):]}),
    ], ignore_index=True)
    vehicles["path_id"] = -1
    return _with_ids(vehicles, "u", reference_date)


def write_route_file(demand: Demand, path: Path) -> Path:
    """Write the demand as a SUMO route file (vehicles sorted by departure, routes shared).

    Routes are defined once and referenced by id; probe vehicles carry a ``probe``
    parameter with their trip id, which sumo-gui shows and tools can filter on.
    """
    root = ET.Element("routes")
    root.append(ET.Comment(f" trajcal demand: {len(demand.vehicles)} vehicles, "
                           f"{int(demand.vehicles['is_probe'].sum())} tagged probe trips "
                           f"of {demand.reference_date} "))
    route_ids: dict[tuple[str, ...], str] = {}
    for edges in demand.vehicles["edges"]:
        key = tuple(edges)
        if key not in route_ids:
            route_ids[key] = f"r{len(route_ids)}"
            ET.SubElement(root, "route", id=route_ids[key], edges=" ".join(key))
    for row in demand.vehicles.itertuples(index=False):
        vehicle = ET.SubElement(root, "vehicle", id=row.vehicle_id, depart=f"{row.depart_s:.2f}",
                                route=route_ids[tuple(row.edges)])
        if row.is_probe:
            ET.SubElement(vehicle, "param", key="probe", value=str(row.trip_id))
    ET.indent(root, space="    ")
    with io.atomic_path(path) as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    return Path(path)
