"""The twin's raw GPS sampler: fixes along each probe trip's true route, as a connected car records them.

Each probe trip record (``depart_s`` .. ``arrival_s``, ``edges``, ``exit_times_s``) is
turned into fixes every ``interval_s`` seconds: the vehicle's position at that time
along its route (linear in time within each edge, between the edge's entry and exit),
moved by Gaussian noise of ``noise_m`` per axis, a few fixes thrown far off (outliers,
multipath), a few missing (dropouts, tunnels). A trace starts with the trip's first
record and ends with its last, as an engine start and stop are recorded, so the GPS
agrees with whatever the trip records say a trip's start and end are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from calibration.map_matching import MatchGraph, build_graph


class GpsTraceSpec(BaseModel):
    """How the twin's probes record GPS."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="write input/gps_points.parquet beside the matched trips")
    interval_s: float = Field(5.0, ge=1, le=30, description="time between fixes, s")
    noise_m: float = Field(10.0, ge=0, le=50, description="std. dev. of a fix's position per axis, m")
    # A receiver's error drifts rather than jumps: white noise at 1 s would put 55 m between two
    # fixes of a parked car every few hundred fixes, which no receiver does.
    noise_correlation_s: float = Field(10.0, ge=0, description="time constant of the error's drift (AR(1)), s")
    outlier_share: float = Field(0.01, ge=0, le=0.2, description="share of fixes thrown 50-150 m off")
    dropout_share: float = Field(0.03, ge=0, le=0.5, description="share of fixes missing one by one")
    gap_share: float = Field(0.002, ge=0, le=0.1, description="chance per fix that a 60-180 s gap starts")
    seed: int = Field(0, ge=0)


def route_positions(lengths_m: np.ndarray, depart_s: float, exit_times_s: np.ndarray,
                    times_s: np.ndarray) -> np.ndarray:
    """Return the distance along the route at ``times_s`` (linear in time within each edge)."""
    # each edge is entered when the one before is left; its start and end along the route, m
    entry = np.concatenate([[depart_s], exit_times_s[:-1]])
    ends = np.cumsum(lengths_m)
    starts = ends - lengths_m
    # the edge driven at each time, and the fraction of its time spent on it so far
    k = np.clip(np.searchsorted(exit_times_s, times_s, side="left"), 0, len(lengths_m) - 1)
    span = np.maximum(exit_times_s[k] - entry[k], 1e-9)
    u = np.clip((times_s - entry[k]) / span, 0.0, 1.0)
    return starts[k] + u * lengths_m[k]


def _points_on(shapes: list[np.ndarray], lengths: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Return x/y at distances ``s`` along the concatenated shapes."""
    # length of every segment of the concatenated shapes, m
    pts = np.concatenate(shapes)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    # the jump between one edge's end and the next's start is no distance driven
    edge_of_point = np.repeat(np.arange(len(shapes)), [len(sh) for sh in shapes])
    seg[edge_of_point[1:] != edge_of_point[:-1]] = 0.0
    # distance driven at each shape point; x and y interpolated at the distances asked for
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.clip(s, 0.0, cum[-1])
    return np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])])


def _drifting_noise(rng: np.random.Generator, times_s: np.ndarray, sigma_m: float, tau_s: float) -> np.ndarray:
    """Return an (n, 2) Gaussian error of std. dev. ``sigma_m`` per axis, correlated as exp(-dt / tau_s)."""
    white = rng.normal(0.0, sigma_m, size=(len(times_s), 2))
    if tau_s <= 0 or len(times_s) < 2:
        return white
    rho = np.exp(-np.diff(times_s) / tau_s)
    out = np.empty_like(white)
    out[0] = white[0]
    for k in range(1, len(times_s)):  # stationary AR(1): the marginal std. dev. stays sigma_m
        out[k] = rho[k - 1] * out[k - 1] + np.sqrt(1.0 - rho[k - 1] ** 2) * white[k]
    return out


def synthesize_gps(trips: pd.DataFrame, graph: MatchGraph, spec: GpsTraceSpec = GpsTraceSpec()) -> pd.DataFrame:
    """Return raw GPS fixes of ``trips`` (the trip contract, with ``exit_times_s``) in the GPS contract.

    Columns ``trip_id``, ``date``, ``time_s`` (seconds since the day's midnight), ``lon``,
    ``lat``, ``speed_mps`` (along the route between fixes, before noise). Reproducible from
    ``spec.seed``; each trip draws from its own stream, so a trip's trace does not depend on
    the others.
    """
    rows = []
    for i, trip in enumerate(trips.itertuples(index=False)):
        rng = np.random.default_rng([spec.seed, i])
        edges = list(trip.edges)
        idx = [graph.index[e] for e in edges]
        lengths = graph.shape_length_m[idx]
        exits = np.asarray(trip.exit_times_s, dtype=float)
        depart, arrival = float(trip.depart_s), float(trip.arrival_s)
        # a fix every interval_s from the first record, and one at the last
        times = np.arange(depart, arrival, spec.interval_s)
        times = np.append(times, arrival) if arrival - times[-1] > 1e-6 else times
        # the true position (distance along the route, then x/y) and speed at each fix
        s = route_positions(lengths, depart, exits, times)
        xy = _points_on([graph.shapes_xy[j] for j in idx], lengths, s)
        speed = np.concatenate([[0.0], np.diff(s) / np.maximum(np.diff(times), 1e-9)])
        xy = xy + _drifting_noise(rng, times, spec.noise_m, spec.noise_correlation_s)
        # outliers thrown 50-150 m in a random direction; dropouts and gaps spare the first and last fix
        n = len(times)
        inner = np.zeros(n, dtype=bool)
        inner[1:-1] = True
        outlier = inner & (rng.uniform(size=n) < spec.outlier_share)
        angle = rng.uniform(0, 2 * np.pi, size=n)
        far = rng.uniform(50.0, 150.0, size=n)
        xy[outlier] += np.column_stack([np.cos(angle), np.sin(angle)])[outlier] * far[outlier, None]
        keep = ~(inner & (rng.uniform(size=n) < spec.dropout_share))
        for start in np.flatnonzero(inner & (rng.uniform(size=n) < spec.gap_share)):
            gap = rng.uniform(60.0, 180.0)
            keep &= ~(inner & (times >= times[start]) & (times < times[start] + gap))
        lon, lat = graph.xy_to_lonlat(xy[keep, 0], xy[keep, 1])
        rows.append(pd.DataFrame({"trip_id": trip.trip_id, "date": trip.date, "time_s": times[keep],
                                  "lon": lon, "lat": lat, "speed_mps": speed[keep]}))
    if not rows:
        return pd.DataFrame(columns=["trip_id", "date", "time_s", "lon", "lat", "speed_mps"])
    return pd.concat(rows, ignore_index=True)


def write_probe_gps(trips: pd.DataFrame, net_file: Path, out_file: Path, spec: GpsTraceSpec, *,
                   probe_seed: int) -> Path:
    """Write the raw GPS fixes of the twin's probe ``trips`` to ``out_file`` (the GPS contract); return it.

    The probe draw's seed and ``spec.seed`` seed the fixes, so another probe draw records
    its GPS anew and the same twin writes the same file.
    """
    from calibration.gps import write_gps_points

    graph = build_graph(Path(net_file))
    points = synthesize_gps(trips, graph, spec.model_copy(update={"seed": probe_seed * 1000 + spec.seed}))
    return write_gps_points(out_file, points)
