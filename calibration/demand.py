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

PROBE_PREFIX = "probe_"


def probe_vehicle_id(trip_id: str) -> str:
    """Return the SUMO vehicle id of the vehicle that replays probe trip ``trip_id``."""
    return f"{PROBE_PREFIX}{trip_id}"


@dataclass(frozen=True)
class Demand:
    """One weekday of vehicles.

    Attributes
    ----------
    vehicles : ``vehicle_id``, ``depart_s``, ``path_id`` (−1 for a probe whose own route
        is used), ``interval``, ``is_probe``, ``trip_id`` (probes only), ``edges``.
    routes : the distinct routes, ``route_id`` → edges (shared by vehicles in the file).
    """

    vehicles: pd.DataFrame
    reference_date: object | None = None

    def per_interval(self) -> pd.Series:
        return self.vehicles.groupby("interval").size()


def _interval_of(depart_s: np.ndarray, intervals_s: Sequence[tuple[float, float]]) -> np.ndarray:
    ends = np.array([e for _, e in intervals_s])
    return np.minimum(np.searchsorted(ends, depart_s, side="right"), len(ends) - 1)


def _draw_departures(
    rng: np.random.Generator, n: int, observed: np.ndarray, begin_s: float, end_s: float, jitter_s: float,
) -> np.ndarray:
    """Return ``n`` departure times in [begin_s, end_s) resampled from ``observed`` with jitter."""
    if n == 0:
        return np.empty(0)
    if observed.size == 0:
        return rng.uniform(begin_s, end_s, n)
    times = rng.choice(observed, n) + rng.uniform(-jitter_s, jitter_s, n)
    # reflect at the interval's edges, so the profile is kept near them too
    times = np.where(times < begin_s, 2 * begin_s - times, times)
    times = np.where(times >= end_s, 2 * end_s - times - 1e-3, times)
    return np.clip(times, begin_s, np.nextafter(end_s, begin_s))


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
    path_vehicles : ``interval``, ``path_id``, ``vehicles`` (whole vehicles from rounding).
    paths : the path set (``path_id``, ``origin_zone``, ``destination_zone``, ``edges``).
    trips : the cleaned probe trips with ``path_id`` (their representative path),
        ``date``, ``depart_s``, ``edges``.
    reference_date : the day whose probes replay as tagged vehicles; default the day
        with the most probe trips. None of them if ``reference_date`` is False.
    """
    rng = np.random.default_rng(seed)
    trips = trips.copy()
    trips["interval"] = _interval_of(trips["depart_s"].to_numpy(float), intervals_s)
    if reference_date is None:
        reference_date = trips["date"].value_counts().idxmax()
    reference = trips[trips["date"] == reference_date] if reference_date is not False else trips.iloc[:0]
    taken = reference.groupby(["interval", "path_id"]).size()

    od_of_path = paths.set_index("path_id")[["origin_zone", "destination_zone"]]
    trips = trips.join(od_of_path, on="path_id")
    by_path = trips.groupby(["interval", "path_id"])["depart_s"].apply(np.asarray)
    by_od = trips.groupby(["interval", "origin_zone", "destination_zone"])["depart_s"].apply(np.asarray)
    by_interval = trips.groupby("interval")["depart_s"].apply(np.asarray)
    edges_of_path = paths.set_index("path_id")["edges"]

    rows = []
    for (interval, path_id), n in path_vehicles.set_index(["interval", "path_id"])["vehicles"].items():
        n = int(n) - int(taken.get((interval, path_id), 0))
        if n <= 0:
            continue
        begin_s, end_s = intervals_s[interval]
        o, d = od_of_path.loc[path_id]
        observed = by_path.get((interval, path_id))
        if observed is None:
            observed = by_od.get((interval, o, d))
        if observed is None:
            observed = by_interval.get(interval, np.empty(0))
        for t in _draw_departures(rng, n, observed, begin_s, end_s, jitter_s):
            rows.append((interval, int(path_id), float(t), False, None))
    vehicles = pd.DataFrame(rows, columns=["interval", "path_id", "depart_s", "is_probe", "trip_id"])
    vehicles["edges"] = vehicles["path_id"].map(edges_of_path)
    probes = pd.DataFrame({
        "interval": reference["interval"].to_numpy(),
        "path_id": reference["path_id"].to_numpy(),
        "depart_s": reference["depart_s"].to_numpy(float),
        "is_probe": True,
        "trip_id": reference["trip_id"].to_numpy(),
        "edges": reference["edges"].to_numpy(),
    })
    vehicles = pd.concat([vehicles, probes], ignore_index=True).sort_values("depart_s", kind="stable")
    vehicles["vehicle_id"] = [
        probe_vehicle_id(t) if p else f"v{i}"
        for i, (p, t) in enumerate(zip(vehicles["is_probe"], vehicles["trip_id"], strict=True))
    ]
    vehicles = vehicles.reset_index(drop=True)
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
        reference_date = trips["date"].value_counts().idxmax()
    intervals = _interval_of(trips["depart_s"].to_numpy(float), intervals_s)
    factor = 1.0 / (np.asarray(penetration_rates, dtype=float)[intervals] * n_days)
    # stochastic rounding keeps the expected total exact
    copies = np.floor(factor).astype(int) + (rng.random(len(trips)) < factor % 1)
    is_reference = (trips["date"] == reference_date).to_numpy()
    rows = []
    for i, (trip, k) in enumerate(zip(trips.itertuples(index=False), copies, strict=True)):
        begin_s, end_s = intervals_s[intervals[i]]
        extra = k - 1 if is_reference[i] else k
        if is_reference[i]:
            rows.append((intervals[i], float(trip.depart_s), True, trip.trip_id, list(trip.edges)))
        for t in _draw_departures(rng, max(extra, 0), np.array([trip.depart_s]), begin_s, end_s, jitter_s):
            rows.append((intervals[i], float(t), False, None, list(trip.edges)))
    vehicles = pd.DataFrame(rows, columns=["interval", "depart_s", "is_probe", "trip_id", "edges"])
    vehicles = vehicles.sort_values("depart_s", kind="stable").reset_index(drop=True)
    vehicles["path_id"] = -1
    vehicles["vehicle_id"] = [
        probe_vehicle_id(t) if p else f"u{i}"
        for i, (p, t) in enumerate(zip(vehicles["is_probe"], vehicles["trip_id"], strict=True))
    ]
    return Demand(vehicles=vehicles[["vehicle_id", "depart_s", "path_id", "interval", "is_probe",
                                     "trip_id", "edges"]], reference_date=reference_date)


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
