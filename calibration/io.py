"""Every file trajcal reads or writes: input contracts, validation and atomic writes.

Each reader checks its input against the contract written in the README and raises
an InputError naming the file, the column or row and what was expected. Each writer
writes under a temporary name and renames, so a failed step leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from calibration._errors import DiskFullError, InputError
from calibration.units import DAY_S

TRIP_SCHEMA = pa.schema([
    ("trip_id", pa.string()),
    ("date", pa.date32()),
    ("depart_s", pa.float64()),
    ("arrival_s", pa.float64()),
    ("edges", pa.list_(pa.string())),
])
TRIP_OPTIONAL = pa.schema([
    ("exit_times_s", pa.list_(pa.float64())),
    ("origin_lon", pa.float64()),
    ("origin_lat", pa.float64()),
    ("destination_lon", pa.float64()),
    ("destination_lat", pa.float64()),
])
COUNT_SCHEMA = pa.schema([
    ("edge_id", pa.string()),
    ("begin_s", pa.float64()),
    ("end_s", pa.float64()),
    ("count", pa.float64()),
])
COUNT_OPTIONAL = pa.schema([("weight", pa.float64())])


# --- atomic writes -----------------------------------------------------------------------

UMASK = os.umask(0o022)  # read the process umask (os.umask can only read it by setting it)
os.umask(UMASK)
"""The process umask, read once at import: files written here get the permissions ``open`` would give."""

# Below this many free bytes a failed write is taken for a full disk: pyarrow, GDAL and SUMO
# report one in words of their own, without errno 28.
_NEARLY_FULL_BYTES = 256 * 1024


def is_disk_full(exc: BaseException, folder: Path) -> bool:
    """Whether ``exc``, raised while writing into ``folder``, comes from a full disk or quota."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    if "No space left on device" in str(exc):
        return True
    try:
        return shutil.disk_usage(folder).free < _NEARLY_FULL_BYTES
    except OSError:
        return False


def disk_full_error(folder: Path, exc: BaseException | None = None) -> DiskFullError:
    """Return the error that says which folder's disk is full and how to go on."""
    try:
        free = f" ({shutil.disk_usage(folder).free / 1e6:.1f} MB free)"
    except OSError:
        free = ""
    msg = (f"no space left on the disk of {folder}{free}: free some space there (or point the "
           f"configuration elsewhere) and run the same command again; finished steps are kept.")
    return DiskFullError(msg)


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    A write that fails on a full disk raises DiskFullError naming the folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as exc:
        if is_disk_full(exc, path.parent):
            raise disk_full_error(path.parent, exc) from exc
        raise
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp makes the file owner-only (0600); give it the mode a plain open() would.
    os.chmod(tmp, 0o666 & ~UMASK)
    try:
        yield tmp
        tmp.replace(path)
    except DiskFullError:
        raise
    except Exception as exc:
        if is_disk_full(exc, path.parent):
            raise disk_full_error(path.parent, exc) from exc
        raise
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: Path, data: Mapping[str, Any]) -> Path:
    """Write ``data`` as indented JSON atomically (numpy scalars become plain numbers)."""
    return write_text(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    msg = f"cannot write {type(value).__name__} to JSON"
    raise TypeError(msg)


def write_table(path: Path, table: pd.DataFrame | pa.Table, schema: pa.Schema | None = None) -> Path:
    """Write a DataFrame or Arrow table to Parquet atomically."""
    if isinstance(table, pd.DataFrame):
        table = pa.Table.from_pandas(table, schema=schema, preserve_index=False)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def write_trips(path: Path, trips: pd.DataFrame) -> Path:
    """Write map-matched trips in the trip contract (required columns, then optional ones)."""
    fields = list(TRIP_SCHEMA) + [f for f in TRIP_OPTIONAL if f.name in trips.columns]
    return write_table(path, trips[[f.name for f in fields]], pa.schema(fields))


def write_counts(path: Path, counts: pd.DataFrame) -> Path:
    """Write link counts in the count contract."""
    fields = list(COUNT_SCHEMA) + [f for f in COUNT_OPTIONAL if f.name in counts.columns]
    return write_table(path, counts[[f.name for f in fields]], pa.schema(fields))


# --- validated reads ---------------------------------------------------------------------

def _read_parquet(path: Path, what: str) -> pa.Table:
    path = Path(path)
    if not path.exists():
        msg = f"{what} file {path} does not exist."
        raise InputError(msg)
    try:
        # partitioning=None: a `date=YYYY-MM-DD` folder must not add a second `date` column
        return pq.read_table(path, partitioning=None)
    except Exception as exc:  # pyarrow raises several types for a non-Parquet file
        msg = f"{what} file {path} is not a readable Parquet file: {exc}"
        raise InputError(msg) from exc


def _check_schema(table: pa.Table, path: Path, required: pa.Schema, optional: pa.Schema) -> pa.Table:
    """Return ``table`` cast to the contract types; raise on a missing or mistyped column."""
    names = set(table.column_names)
    missing = [f.name for f in required if f.name not in names]
    if missing:
        msg = (
            f"{path}: missing column(s) {missing}. Expected columns: "
            + ", ".join(f"{f.name} ({f.type})" for f in required)
            + "; optional: " + ", ".join(f"{f.name} ({f.type})" for f in optional) + "."
        )
        raise InputError(msg)
    columns = {}
    for f in list(required) + [f for f in optional if f.name in names]:
        column = table.column(f.name)
        if not _compatible(column.type, f.type):
            msg = f"{path}: column {f.name!r} has type {column.type}, expected {f.type}."
            raise InputError(msg)
        columns[f.name] = column.cast(f.type) if column.type != f.type else column
    return pa.table(columns)


def _compatible(actual: pa.DataType, expected: pa.DataType) -> bool:
    """Whether ``actual`` can stand for ``expected`` without losing meaning."""
    if actual == expected:
        return True
    if pa.types.is_floating(expected):
        return pa.types.is_floating(actual) or pa.types.is_integer(actual)
    if pa.types.is_string(expected):
        return pa.types.is_string(actual) or pa.types.is_large_string(actual)
    if pa.types.is_date(expected):
        return pa.types.is_date(actual)
    if pa.types.is_list(expected):
        return (pa.types.is_list(actual) or pa.types.is_large_list(actual)) and _compatible(
            actual.value_type, expected.value_type)
    return False


def _row_error(path: Path, df: pd.DataFrame, bad: pd.Series, what: str, id_column: str | None) -> None:
    """Raise an InputError naming the first offending rows if ``bad`` has any True."""
    if not bad.any():
        return
    rows = np.flatnonzero(bad.to_numpy())
    shown = ", ".join(
        f"row {i}" + (f" ({id_column}={df[id_column].iloc[i]!r})" if id_column else "") for i in rows[:5]
    )
    more = f" and {len(rows) - 5} more" if len(rows) > 5 else ""
    msg = f"{path}: {what}: {shown}{more}."
    raise InputError(msg)


# A trip may arrive after midnight, never a day after it.
LATEST_ARRIVAL_S = 2 * DAY_S
# Exit times are SUMO's or a map matcher's, written with rounding; a step back smaller than this is not one.
_EXIT_TIME_TOLERANCE_S = 1e-3
# Exit times that go back in more than this share of the trips are the file's order, not a few bad trips.
_MOST_TRIPS = 0.5


def read_trips(path: Path, known_edges: set[str] | None = None, *,
               lonlat_bounds: tuple[float, float, float, float] | None = None) -> pd.DataFrame:
    """Return the map-matched trips of ``path``, validated against the trip contract.

    Raises InputError for a missing or mistyped column, an empty table, a duplicate or
    empty trip id, a null value, a time that is not finite or not within the day
    (departure in [0, 86400) s, arrival before 172800 s), arrival before departure, an
    empty route, an edge id not in ``known_edges`` (when given), ``exit_times_s`` of the
    wrong length or not finite (or decreasing in most trips: one trip's are left to
    cleaning, which drops it), or end points off Earth or, with
    ``lonlat_bounds`` (min lon, min lat, max lon, max lat), away from the network.
    Slow trips are not rejected: a slow trip with a drivable route is congestion.

    ``edges`` and ``exit_times_s`` are Arrow-backed list columns (``pd.ArrowDtype``): a
    row's value is a Python list, and the stages read the columns through Arrow.
    """
    path = Path(path)
    table = _read_parquet(path, "trips")
    if table.num_rows == 0:
        msg = f"{path}: the trips table is empty; it needs at least one map-matched trip."
        raise InputError(msg)
    table = _check_schema(table, path, TRIP_SCHEMA, TRIP_OPTIONAL)
    # List columns stay Arrow-backed (pd.ArrowDtype): a city's trips hold ~9 million edge ids
    # and exit times, 3-4x the memory as Python lists, and such a table pickles 50x slower.
    df = table.to_pandas(types_mapper=_arrow_list_dtype)
    for column in df.columns:
        _row_error(path, df, df[column].isna(), f"column {column!r} has missing values", "trip_id")
    _row_error(path, df, df["trip_id"].str.len() == 0, "empty trip_id", None)
    _row_error(path, df, df["trip_id"].duplicated(keep="first"), "duplicate trip_id", "trip_id")
    for column in ("depart_s", "arrival_s"):
        _row_error(path, df, ~np.isfinite(df[column]),
                   f"column {column!r} must hold finite seconds since midnight", "trip_id")
    _row_error(path, df, df["arrival_s"] < df["depart_s"], "arrival_s before depart_s", "trip_id")
    _row_error(path, df, (df["depart_s"] < 0) | (df["depart_s"] >= DAY_S),
               "depart_s outside [0, 86400) seconds since midnight", "trip_id")
    _row_error(path, df, df["arrival_s"] >= LATEST_ARRIVAL_S,
               "arrival_s at or after 172800 s (a trip arrives at the latest the next day; times are "
               "seconds since the trip's own midnight)", "trip_id")
    _check_end_points(path, df, lonlat_bounds)
    edges = table.column("edges")
    n_edges = pc.list_value_length(edges).to_numpy().astype(np.int64)
    _row_error(path, df, pd.Series(n_edges == 0), "empty 'edges' list", "trip_id")
    if known_edges is not None:
        # The first unknown item in flat order is the first unknown edge of the first bad trip.
        flat = pc.list_flatten(edges)
        unknown_at = np.flatnonzero(~pc.is_in(flat, value_set=pa.array(sorted(known_edges), pa.string()))
                                    .to_numpy(zero_copy_only=False))
        if len(unknown_at):
            row_of = np.searchsorted(np.cumsum(n_edges), unknown_at, side="right")
            i = int(row_of[0])
            msg = (
                f"{path}: row {i} (trip_id={df['trip_id'].iloc[i]!r}) uses edge "
                f"{flat[int(unknown_at[0])].as_py()!r}, which is not a drivable edge of the network "
                f"({len(np.unique(row_of))} trip(s) in all). Map-match the trips to this network, "
                f"or give the network they were matched to."
            )
            raise InputError(msg)
    if "exit_times_s" in df.columns:
        n_exits = pc.list_value_length(table.column("exit_times_s")).to_numpy().astype(np.int64)
        _row_error(path, df, pd.Series(n_exits != n_edges),
                   "'exit_times_s' must hold one time per edge", "trip_id")
        _check_exit_times(path, df, table.column("exit_times_s"), n_exits)
    return df


def _check_exit_times(path: Path, df: pd.DataFrame, exits: pa.ChunkedArray, n_exits: np.ndarray) -> None:
    """Raise unless every trip's exit times are finite, within the day and never go back."""
    flat = pc.list_flatten(exits).to_numpy(zero_copy_only=False).astype(float)
    row_of = np.repeat(np.arange(len(n_exits)), n_exits)
    bad = np.zeros(len(df), dtype=bool)
    bad[row_of[~np.isfinite(flat) | (flat < 0) | (flat >= LATEST_ARRIVAL_S)]] = True
    _row_error(path, df, pd.Series(bad),
               "'exit_times_s' must hold finite seconds since midnight, before 172800 s", "trip_id")
    # A step back within one trip (the first exit of each trip starts afresh). One trip's is a
    # defect of its map matching that cleaning drops and counts (SUMO's own probes on the twin
    # have a few); most trips' is a file in another order, refused.
    step_back = np.diff(flat) < -_EXIT_TIME_TOLERANCE_S
    same_trip = row_of[1:] == row_of[:-1]
    bad = np.zeros(len(df), dtype=bool)
    bad[row_of[1:][step_back & same_trip]] = True
    with_steps = n_exits > 1
    if with_steps.any() and bad[with_steps].mean() > _MOST_TRIPS:
        _row_error(path, df, pd.Series(bad),
                   f"'exit_times_s' decrease along the route in {bad[with_steps].mean():.0%} of the trips "
                   f"(one time per edge, in driving order, expected)", "trip_id")


# How far a trip's end point may lie outside the network's bounding box, in degrees (~10 km).
LONLAT_MARGIN_DEG = 0.1


def _check_end_points(path: Path, df: pd.DataFrame,
                      lonlat_bounds: tuple[float, float, float, float] | None) -> None:
    """Raise for a recorded origin or destination off Earth or far from the network."""
    for end in ("origin", "destination"):
        lon_col, lat_col = f"{end}_lon", f"{end}_lat"
        if lon_col in df.columns:
            _row_error(path, df, ~np.isfinite(df[lon_col]) | (df[lon_col].abs() > 180),
                       f"column {lon_col!r} must be a longitude in [-180, 180] degrees (EPSG:4326)", "trip_id")
        if lat_col in df.columns:
            _row_error(path, df, ~np.isfinite(df[lat_col]) | (df[lat_col].abs() > 90),
                       f"column {lat_col!r} must be a latitude in [-90, 90] degrees (EPSG:4326)", "trip_id")
        if lonlat_bounds is None or lon_col not in df.columns or lat_col not in df.columns:
            continue
        min_lon, min_lat, max_lon, max_lat = lonlat_bounds
        m = LONLAT_MARGIN_DEG
        far = ((df[lon_col] < min_lon - m) | (df[lon_col] > max_lon + m)
               | (df[lat_col] < min_lat - m) | (df[lat_col] > max_lat + m))
        _row_error(path, df, far,
                   f"{lon_col}/{lat_col} lie more than {m:g}° outside the network "
                   f"(lon {min_lon:.3f} to {max_lon:.3f}, lat {min_lat:.3f} to {max_lat:.3f}); "
                   f"are longitude and latitude swapped, or the trips of another city?", "trip_id")


def _arrow_list_dtype(arrow_type: pa.DataType) -> pd.ArrowDtype | None:
    """``to_pandas`` types mapper: list columns as ``pd.ArrowDtype``, everything else as usual."""
    if pa.types.is_list(arrow_type) or pa.types.is_large_list(arrow_type):
        return pd.ArrowDtype(arrow_type)
    return None


def read_counts(path: Path, known_edges: set[str] | None = None) -> pd.DataFrame:
    """Return the link counts of ``path``, validated against the count contract."""
    path = Path(path)
    table = _read_parquet(path, "counts")
    if table.num_rows == 0:
        msg = f"{path}: the counts table is empty; give at least one counted link and window."
        raise InputError(msg)
    table = _check_schema(table, path, COUNT_SCHEMA, COUNT_OPTIONAL)
    df = table.to_pandas()
    for column in df.columns:
        _row_error(path, df, df[column].isna(), f"column {column!r} has missing values", "edge_id")
    for column in ("begin_s", "end_s", "count") + (("weight",) if "weight" in df.columns else ()):
        _row_error(path, df, ~np.isfinite(df[column]), f"column {column!r} must hold finite numbers",
                   "edge_id")
    _row_error(path, df, df["end_s"] <= df["begin_s"], "end_s not after begin_s", "edge_id")
    _row_error(path, df, (df["begin_s"] < 0) | (df["end_s"] > DAY_S),
               "window outside the day [0, 86400] s", "edge_id")
    _row_error(path, df, df["count"] < 0, "negative count", "edge_id")
    if "weight" in df.columns:
        _row_error(path, df, df["weight"] < 0, "negative weight", "edge_id")
    else:
        df["weight"] = 1.0
    if known_edges is not None:
        _row_error(path, df, ~df["edge_id"].isin(known_edges),
                   "edge_id is not a drivable edge of the network", "edge_id")
    # Two windows of one edge that overlap would count its vehicles twice.
    order = df.sort_values(["edge_id", "begin_s", "end_s"], kind="stable")
    latest_end = order.groupby("edge_id", sort=False)["end_s"].cummax()
    previous_end = latest_end.groupby(order["edge_id"], sort=False).shift()
    overlap = pd.Series(False, index=df.index)
    overlap[order.index[(order["begin_s"] < previous_end).to_numpy()]] = True
    _row_error(path, df, overlap.reset_index(drop=True),
               "count window overlaps an earlier window of the same edge_id (give each edge "
               "non-overlapping windows, e.g. hourly)", "edge_id")
    return df


# --- zones -------------------------------------------------------------------------------

def write_taz_file(edge_zone: pd.Series, path: Path) -> Path:
    """Write the zones as a SUMO TAZ additional file (one ``<taz>`` per zone, with its edges)."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
    for zone, members in edge_zone.groupby(edge_zone):
        edges = " ".join(sorted(map(str, members.index)))
        lines.append(f'    <taz id="{zone}" edges="{edges}"/>')
    lines.append("</additional>")
    return write_text(path, "\n".join(lines) + "\n")


def write_edge_lines(table: pd.DataFrame, shapes_lonlat: pd.Series, path: Path) -> Path:
    """Write ``table`` (one row per edge, column ``edge_id``) as GeoJSON lines for QGIS.

    ``shapes_lonlat`` maps an edge id to its shape as (lon, lat) points (the network's
    ``shape_lonlat``); rows whose edge has no shape are left out.
    """
    import geopandas
    from shapely.geometry import LineString

    shapes = shapes_lonlat.reindex(table["edge_id"].astype(str))
    keep = (shapes.notna() & shapes.map(lambda s: isinstance(s, (list, tuple, np.ndarray)) and len(s) >= 2)).to_numpy()
    frame = geopandas.GeoDataFrame(table[keep].reset_index(drop=True),
                                   geometry=[LineString(s) for s in shapes[keep]], crs="EPSG:4326")
    with atomic_path(path) as tmp:
        # the layer is named for the file, not for its temporary name
        frame.to_file(tmp, driver="GeoJSON", layer=_layer_name(path))
    return Path(path)


def _layer_name(path: Path) -> str:
    """Return the GeoJSON layer name of ``path``: its name without suffixes (``zones``, ``edge_errors``)."""
    return Path(path).name.split(".", 1)[0]


def write_zone_polygons(zones, path: Path) -> Path:
    """Write zone polygons (a GeoDataFrame in EPSG:4326) as GeoParquet or GeoJSON by suffix."""
    with atomic_path(path) as tmp:
        if Path(path).suffix == ".geojson":
            zones.to_file(tmp, driver="GeoJSON", layer=_layer_name(path))
        else:
            zones.to_parquet(tmp)
    return Path(path)
