"""Raw GPS points in: the input contract, per-trip validation, vehicle traces split into trips.

A city's connected-car or fleet data arrive as fixes: a trip or vehicle id, a time stamp,
longitude and latitude (optionally speed, heading, accuracy) every 1-30 s. This module
reads them, checks every trip against the contract and gives back the trips that can be
map-matched, each rejected one with its reason — never a silent drop. The matching
itself is `calibration.map_matching`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from calibration._errors import InputError
from calibration.units import DAY_S

EARTH_RADIUS_M = 6_371_000.0
GPS_ID_COLUMNS = ("trip_id", "vehicle_id")
GPS_REQUIRED = ("time", "lon", "lat")
GPS_OPTIONAL = ("date", "speed_mps", "heading_deg", "accuracy_m")

# Reasons a trip is rejected (the keys of GpsPoints.rejected_counts()).
MISSING_VALUES = "missing time, lon or lat"
OUT_OF_RANGE = "lon/lat outside [-180, 180] x [-90, 90] (swapped columns?)"
OUTSIDE_NETWORK = "fixes far outside the network's bounds"
UNSORTED = "time stamps out of order"
DUPLICATE_TIMES = "duplicate time stamps"
IMPOSSIBLE_JUMP = "impossible jump between fixes"
TOO_FEW_POINTS = "too few fixes"


@dataclass(frozen=True)
class GpsSettings:
    """How GPS points are read and checked (the matching section of the configuration).

    Attributes
    ----------
    trip_gap_s
        A vehicle's trace is split where no fix came for this long, or where it
        stood within ``stop_radius_m`` for this long (s).
    stop_radius_m
        How far a standing vehicle's fixes may scatter (m).
    max_speed_mps
        Faster than this between two fixes is an impossible jump (m/s).
    min_points
        Fewer fixes than this and a trip is rejected.
    bounds_margin_m
        Fixes further than this outside the network's bounding box reject their trip (m).
    timezone
        Local zone of time stamps (e.g. ``Europe/Berlin``); None keeps the column's own zone.
    """

    trip_gap_s: float = 300.0
    stop_radius_m: float = 50.0
    max_speed_mps: float = 70.0
    min_points: int = 3
    bounds_margin_m: float = 2000.0
    timezone: str | None = None


@dataclass(frozen=True)
class GpsPoints:
    """GPS fixes grouped into valid trips, and the trips rejected on the way.

    Attributes
    ----------
    points
        One row per fix of a valid trip, sorted by trip and time: ``trip_id``,
        ``date`` (the local day of the trip's first fix), ``time_s`` (seconds since that
        day's local midnight; past 86,400 for a trip over midnight), ``lon``, ``lat`` and the
        optional columns given.
    rejected
        One row per rejected trip: ``trip_id``, ``reason``, ``detail``, ``n_points``.
    n_input_points
        Fixes read.
    n_outliers_dropped
        Lone fixes far from both neighbours, dropped from valid trips.
    """

    points: pd.DataFrame
    rejected: pd.DataFrame
    n_input_points: int
    n_outliers_dropped: int

    @property
    def n_trips(self) -> int:
        """Return the number of distinct trips."""
        return int(self.points["trip_id"].nunique())

    def rejected_counts(self) -> dict[str, int]:
        """Return how many trips each reason rejected."""
        return {str(k): int(v) for k, v in self.rejected["reason"].value_counts().items()}


def gps_schema_names(path: Path) -> list[str] | None:
    """Return the column names of a Parquet file or folder, or of a CSV file's header; None if unreadable."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".csv":
            return list(pd.read_csv(path, nrows=0).columns)
        return list(pq.read_schema(path).names) if path.is_file() else list(
            pq.ParquetDataset(path, partitioning=None).schema.names)
    except Exception:  # not a table at all: the trip reader gives the clear error
        return None


def is_gps_points(path: Path) -> bool:
    """Return whether ``path`` holds raw GPS points (by schema: ``time``, ``lon``, ``lat``, no ``edges``)."""
    names = gps_schema_names(path)
    return names is not None and is_gps_schema(names)


def is_gps_schema(names: list[str]) -> bool:
    """Return whether column ``names`` are raw GPS points': an id, ``time``, ``lon``, ``lat``, no ``edges``."""
    return (all(c in names for c in GPS_REQUIRED) and any(c in names for c in GPS_ID_COLUMNS)
            and "edges" not in names)


def read_gps_table(path: Path, settings: GpsSettings = GpsSettings()) -> pd.DataFrame:
    """Return the raw fixes of ``path`` with ``time`` turned into ``date`` and ``time_s``.

    Parquet (a file or a folder of partitions) or CSV. ``time`` is a timestamp with time
    zone, or seconds since local midnight beside a ``date`` column. Raises InputError
    naming the file and column for a missing or mistyped column or an empty table;
    everything per trip is `validate_points`'s.
    """
    path = Path(path)
    if not path.exists():
        msg = f"GPS points file {path} does not exist."
        raise InputError(msg)
    try:
        if path.suffix.lower() == ".csv":
            frame = pd.read_csv(path)
        else:
            frame = pq.read_table(path, partitioning=None).to_pandas()
    except Exception as exc:  # pyarrow and pandas raise several types for a broken file
        msg = f"GPS points file {path} is not a readable Parquet or CSV table: {exc}"
        raise InputError(msg) from exc
    ids = [c for c in GPS_ID_COLUMNS if c in frame.columns]
    missing = [c for c in GPS_REQUIRED if c not in frame.columns]
    if not ids or missing:
        msg = (f"{path}: missing column(s) {missing + ([] if ids else ['trip_id or vehicle_id'])}. GPS points "
               f"need trip_id (or vehicle_id), time (timestamp with time zone, or seconds since local "
               f"midnight with a date column), lon, lat (WGS84 degrees); optional: speed_mps, heading_deg, "
               f"accuracy_m.")
        raise InputError(msg)
    if frame.empty:
        msg = f"{path}: the GPS points table is empty."
        raise InputError(msg)
    for column in ("lon", "lat", "speed_mps", "heading_deg", "accuracy_m"):
        if column in frame.columns and not pd.api.types.is_numeric_dtype(frame[column]):
            msg = f"{path}: column {column!r} has type {frame[column].dtype}, expected a number (float64)."
            raise InputError(msg)
    id_column = ids[0]
    out = pd.DataFrame({id_column: frame[id_column].astype(str)})
    out["date"], out["time_s"] = _local_day_and_seconds(frame, path, settings.timezone)
    for column in ("lon", "lat") + GPS_OPTIONAL[1:]:
        if column in frame.columns:
            out[column] = frame[column].astype(float).to_numpy()
    out.attrs["id_column"] = id_column
    return out


def _local_day_and_seconds(frame: pd.DataFrame, path: Path, timezone: str | None) -> tuple[pd.Series, np.ndarray]:
    """Return each fix's local date and seconds since that date's midnight."""
    time = frame["time"]
    if pd.api.types.is_numeric_dtype(time):
        if "date" not in frame.columns:
            msg = (f"{path}: column 'time' holds seconds since midnight, so a 'date' column is needed "
                   f"(or give time as a timestamp with time zone).")
            raise InputError(msg)
        date = pd.to_datetime(frame["date"], errors="coerce")
        if date.isna().any():
            row = int(np.flatnonzero(date.isna().to_numpy())[0])
            msg = f"{path}: row {row}: 'date' {frame['date'].iloc[row]!r} is not a date (expected YYYY-MM-DD)."
            raise InputError(msg)
        return date.dt.date, time.astype(float).to_numpy()
    if not isinstance(time.dtype, pd.DatetimeTZDtype):
        # text: object columns, and pandas 3's own string type (a CSV's time column is read as that)
        text = time.dtype == object or pd.api.types.is_string_dtype(time.dtype)
        parsed = pd.to_datetime(time, errors="coerce", utc=True, format="ISO8601") if text else None
        has_zone = text and time.dropna().astype(str).str.contains(r"(?:Z|[+-]\d\d:?\d\d)$", regex=True).all()
        if parsed is None or not has_zone:
            msg = (f"{path}: column 'time' has type {time.dtype} without a time zone. Give a timestamp with "
                   f"time zone (e.g. 2024-03-04T07:30:00+01:00), or seconds since local midnight with a "
                   f"'date' column.")
            raise InputError(msg)
        time = parsed
        if timezone is None:  # strings with offsets: one fixed zone per file, the first fix's
            first = pd.Timestamp(str(frame["time"].dropna().iloc[0]))
            timezone = first.tzinfo
    if timezone is not None:
        time = time.dt.tz_convert(timezone)
    local = time.dt.tz_localize(None)
    midnight = local.dt.normalize()
    seconds = (local - midnight).dt.total_seconds().to_numpy()
    return midnight.dt.date, seconds


def network_bounds_lonlat(shapes_lonlat: pd.Series) -> tuple[float, float, float, float]:
    """Return (min_lon, min_lat, max_lon, max_lat) of the network's edge shapes."""
    pts = np.concatenate([np.asarray(s, dtype=float).reshape(-1, 2) for s in shapes_lonlat])
    return (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))


def validate_points(raw: pd.DataFrame, bounds_lonlat: tuple[float, float, float, float],
                    settings: GpsSettings = GpsSettings()) -> GpsPoints:
    """Return the valid trips of ``raw`` (from `read_gps_table`) and every rejected one with its reason.

    Checked per trip (per vehicle for vehicle traces, before they are split): missing
    values, lon/lat out of range, fixes more than ``bounds_margin_m`` outside the network's
    bounds, time stamps out of order or repeated; then, per trip, impossible jumps (a lone
    fix far from both neighbours is dropped as an outlier and counted; a jump that stays
    rejects the trip) and too few fixes.
    """
    id_column = raw.attrs.get("id_column", "trip_id" if "trip_id" in raw.columns else "vehicle_id")
    frame = raw.rename(columns={id_column: "group"}).reset_index(drop=True)
    frame["_day"] = pd.to_datetime(frame["date"]).to_numpy().astype("datetime64[D]").astype(np.int64)
    rejected: list[pd.DataFrame] = []

    def reject(bad_group: pd.Series, reason: str, detail) -> None:
        """Reject the groups of the rows ``bad_group`` marks; ``detail`` says why (text, or a row -> text function)."""
        nonlocal frame
        if frame.empty:  # every trip rejected already (the row checks' masks are one too long then)
            return
        bad_group = pd.Series(np.asarray(bad_group, dtype=bool), index=frame.index)
        groups = frame.loc[bad_group, "group"]
        if groups.empty:
            return
        if callable(detail):  # text for the first offending row of each group only
            first_row = groups.index.to_series().groupby(groups.to_numpy()).first()
            first_detail = pd.Series([detail(int(i)) for i in first_row], index=first_row.index)
        else:
            first_detail = pd.Series(detail, index=groups.unique())
        sizes = frame.groupby("group").size()
        names = groups.unique()
        rejected.append(pd.DataFrame({"trip_id": names, "reason": reason,
                                      "detail": first_detail.reindex(names).astype(str).to_numpy(),
                                      "n_points": sizes.reindex(names).to_numpy()}))
        frame = frame[~frame["group"].isin(set(names))].reset_index(drop=True)

    # Per row: missing values, impossible coordinates, outside the network.
    missing = frame[["time_s", "lon", "lat"]].isna().any(axis=1) | frame["date"].isna()
    reject(missing, MISSING_VALUES, "a fix without time, lon or lat")
    bad_range = (frame["lon"].abs() > 180) | (frame["lat"].abs() > 90)
    reject(bad_range, OUT_OF_RANGE, lambda i: f"{frame['lon'].iat[i]:.5f}, {frame['lat'].iat[i]:.5f}")
    off_m = _distance_outside_m(frame["lon"].to_numpy(), frame["lat"].to_numpy(), bounds_lonlat)
    far = pd.Series(off_m > settings.bounds_margin_m)
    reject(far, OUTSIDE_NETWORK, lambda i: f"{off_m[i]:,.0f} m outside")

    # Time order within each group, as given in the file.
    absolute = _absolute_time_s(frame)
    same_group = frame["group"].to_numpy()[1:] == frame["group"].to_numpy()[:-1]
    dt = np.diff(absolute)
    back = np.concatenate([[False], same_group & (dt < 0)])
    reject(back, UNSORTED, lambda i: f"at {frame['time_s'].iat[i]:.1f} s")
    absolute = _absolute_time_s(frame)
    same_group = frame["group"].to_numpy()[1:] == frame["group"].to_numpy()[:-1]
    repeat = np.concatenate([[False], same_group & (np.diff(absolute) == 0)])
    reject(repeat, DUPLICATE_TIMES, lambda i: f"at {frame['time_s'].iat[i]:.1f} s")

    if id_column == "vehicle_id":
        frame = _split_vehicle_traces(frame, settings)
    frame["trip_id"] = frame["group"]
    n_before = len(frame)
    frame = _drop_lone_outliers(frame, settings.max_speed_mps)
    n_outliers = n_before - len(frame)
    speed = _speeds_mps(frame)
    reject(speed > settings.max_speed_mps, IMPOSSIBLE_JUMP,
           lambda i: f"{speed[i]:,.0f} m/s (limit {settings.max_speed_mps:g})")
    sizes = frame.groupby("group")["group"].transform("size").to_numpy()
    reject(sizes < settings.min_points, TOO_FEW_POINTS,
           lambda i: f"{sizes[i]} fix(es), at least {settings.min_points} needed")

    # Each trip keeps the date of its first fix; later fixes count on from that midnight.
    frame["abs_s"] = _absolute_time_s(frame)
    first = frame.groupby("group")["abs_s"].transform("first")
    first_date = frame.groupby("group")["date"].transform("first")
    day0 = (first - frame.groupby("group")["time_s"].transform("first"))
    frame["time_s"] = frame["abs_s"] - day0
    frame["date"] = first_date
    columns = ["trip_id", "date", "time_s", "lon", "lat"] + [c for c in GPS_OPTIONAL[1:] if c in frame.columns]
    points = frame[columns].reset_index(drop=True)
    rejected_frame = (pd.concat(rejected, ignore_index=True) if rejected
                      else pd.DataFrame({"trip_id": pd.Series(dtype=str), "reason": pd.Series(dtype=str),
                                         "detail": pd.Series(dtype=str), "n_points": pd.Series(dtype=int)}))
    return GpsPoints(points=points, rejected=rejected_frame, n_input_points=len(raw),
                     n_outliers_dropped=int(n_outliers))


def _absolute_time_s(frame: pd.DataFrame) -> np.ndarray:
    """Return seconds since 1970-01-01 local time (dates and seconds since midnight together)."""
    if "_day" in frame.columns:  # converted once (a week's millions of date cells take seconds)
        days = frame["_day"].to_numpy()
    else:
        days = pd.to_datetime(frame["date"]).to_numpy().astype("datetime64[D]").astype(np.int64)
    return days * DAY_S + frame["time_s"].to_numpy(float)


def local_xy_m(lon: np.ndarray, lat: np.ndarray, lat0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Return equirectangular metres (enough between nearby fixes)."""
    k = np.deg2rad(1.0) * EARTH_RADIUS_M
    return np.asarray(lon) * k * np.cos(np.deg2rad(lat0_deg)), np.asarray(lat) * k


def _distance_outside_m(lon: np.ndarray, lat: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    min_lon, min_lat, max_lon, max_lat = bounds
    lat0 = (min_lat + max_lat) / 2
    dx = np.maximum(np.maximum(min_lon - lon, lon - max_lon), 0.0)
    dy = np.maximum(np.maximum(min_lat - lat, lat - max_lat), 0.0)
    x, y = local_xy_m(dx, dy, lat0)
    return np.hypot(x, y)


def _steps(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return distance (m), time (s) to each fix from the one before and whether they share a group."""
    lat0 = float(frame["lat"].mean()) if len(frame) else 0.0
    x, y = local_xy_m(frame["lon"].to_numpy(), frame["lat"].to_numpy(), lat0)
    t = _absolute_time_s(frame)
    same = np.concatenate([[False], frame["group"].to_numpy()[1:] == frame["group"].to_numpy()[:-1]])
    d = np.concatenate([[0.0], np.hypot(np.diff(x), np.diff(y))])
    dt = np.concatenate([[np.inf], np.diff(t)])
    return np.where(same, d, 0.0), np.where(same, dt, np.inf), same


def _speeds_mps(frame: pd.DataFrame) -> np.ndarray:
    d, dt, _ = _steps(frame)
    return d / np.maximum(dt, 1e-9)


def _drop_lone_outliers(frame: pd.DataFrame, max_speed_mps: float, max_share: float = 0.05) -> pd.DataFrame:
    """Return ``frame`` without outlier fixes: one that an impossible jump reaches, whose neighbours are close.

    At each jump faster than ``max_speed_mps`` the fix on either side is tried: the one
    whose removal leaves its neighbours reachable goes. A trip keeps its remaining jumps
    (and is rejected for them) when no single fix explains a jump, or once more than
    ``max_share`` of its fixes would go.
    """
    frame = frame.reset_index(drop=True)
    if len(frame) < 3:
        return frame
    lat0 = float(frame["lat"].mean())
    x, y = local_xy_m(frame["lon"].to_numpy(), frame["lat"].to_numpy(), lat0)
    t = _absolute_time_s(frame)
    g = frame["group"].to_numpy()
    same = g[1:] == g[:-1]
    v = np.hypot(np.diff(x), np.diff(y)) / np.maximum(np.diff(t), 1e-9)
    jumps = np.flatnonzero(same & (v > max_speed_mps)) + 1  # a jump into fix i
    if jumps.size == 0:
        return frame
    drop = np.zeros(len(frame), dtype=bool)
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    ends = np.concatenate([starts[1:], [len(frame)]])
    for s, e in zip(starts, ends, strict=True):
        if not ((jumps > s) & (jumps < e)).any():
            continue
        alive = list(range(s, e))
        budget = max(1, int(max_share * (e - s)))

        def speed(a: int, b: int) -> float:
            return float(np.hypot(x[b] - x[a], y[b] - y[a]) / max(t[b] - t[a], 1e-9))

        k = 1
        while k < len(alive) and budget > 0:
            a, b = alive[k - 1], alive[k]
            if speed(a, b) <= max_speed_mps:
                k += 1
                continue
            # drop b if its neighbours are reachable without it, else a
            if k + 1 < len(alive) and speed(a, alive[k + 1]) <= max_speed_mps:
                drop[b] = True
                alive.pop(k)
            elif k >= 2 and speed(alive[k - 2], b) <= max_speed_mps:
                drop[a] = True
                alive.pop(k - 1)
                k -= 1
            else:
                k += 1  # no single fix explains it: the jump stays
                continue
            budget -= 1
    return frame[~drop].reset_index(drop=True)


def _split_vehicle_traces(frame: pd.DataFrame, settings: GpsSettings) -> pd.DataFrame:
    """Return ``frame`` with ``group`` = ``<vehicle_id>_<k>``: a new trip after a time gap or a long stop.

    A stop is a run of fixes within ``stop_radius_m`` of its first fix lasting at least
    ``trip_gap_s``; the trip before it ends at the stop's first fix and the next starts at
    its last, the standing fixes in between belong to neither.
    """
    frame = frame.reset_index(drop=True)
    lat0 = float(frame["lat"].mean())
    x, y = local_xy_m(frame["lon"].to_numpy(), frame["lat"].to_numpy(), lat0)
    t = _absolute_time_s(frame)
    g = frame["group"].to_numpy()
    trip_no = np.zeros(len(frame), dtype=np.int64)
    keep = np.ones(len(frame), dtype=bool)
    starts = np.flatnonzero(np.concatenate([[True], g[1:] != g[:-1]]))
    ends = np.concatenate([starts[1:], [len(frame)]])
    for s, e in zip(starts, ends, strict=True):
        k, i = 0, s
        while i < e:
            trip_no[i] = k
            if i + 1 < e and t[i + 1] - t[i] >= settings.trip_gap_s:
                k += 1  # a time gap: the next fix starts a new trip
                i += 1
                continue
            # how long the vehicle stays within the stop radius of fix i
            j = i + 1
            while j < e and np.hypot(x[j] - x[i], y[j] - y[i]) <= settings.stop_radius_m:
                j += 1
            if j - 1 > i and t[j - 1] - t[i] >= settings.trip_gap_s:
                keep[i + 1:j - 1] = False  # standing fixes belong to neither trip
                k += 1
                i = j - 1  # the stop's last fix starts the next trip
                continue
            i += 1
    out = frame.copy()
    out["group"] = out["group"].astype(str) + "_" + pd.Series(trip_no).astype(str)
    return out[keep].reset_index(drop=True)


def write_gps_points(path: Path, points: pd.DataFrame) -> Path:
    """Write GPS fixes in the contract (``time`` as seconds since midnight beside ``date``).

    The id column is ``trip_id``, else ``vehicle_id`` (traces split into trips when read).
    """
    from calibration.io import write_table

    frame = points.rename(columns={"time_s": "time"})
    id_column = "trip_id" if "trip_id" in frame.columns else "vehicle_id"
    fields = [pa.field(id_column, pa.string()), pa.field("date", pa.date32()), pa.field("time", pa.float64()),
              pa.field("lon", pa.float64()), pa.field("lat", pa.float64())]
    fields += [pa.field(c, pa.float64()) for c in GPS_OPTIONAL[1:] if c in frame.columns]
    return write_table(path, frame[[f.name for f in fields]], pa.schema(fields))
