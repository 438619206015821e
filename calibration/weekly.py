"""Weekly recalibration: the days a week reads, its trips, warm start, changes and ``current``.

Which days a week reads, its trips from date partitions, the warm start from the last good
week, what changed, and the ``current`` pointer.

A city's trips arrive as one folder per day, ``<partitions_dir>/date=YYYY-MM-DD/*.parquet``,
each file in the trip contract of ``calibration.io``, or raw GPS points in the contract of
``calibration.gps`` (recognised by their columns; one kind per week). Week ``W`` (an ISO week, ``2024-W10``)
reads the weekdays of the ``weeks`` weeks ending with ``W`` and writes everything into
``<root_dir>/<city>/<W>/``. The week's calibration becomes the city's current one —
``<root_dir>/<city>/current.json`` — only when it succeeded; a week with missing or bad
data fails naming the partition, and the last good week stays current.

No Prefect here: the tasks in ``tasks/weekly.py`` call these functions.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import pandas as pd
import yaml
from pydantic import Field, field_validator

from calibration import gps, io
from calibration import parameters as param_space
from calibration._errors import InputError
from calibration.baselines import CALIBRATED
from calibration.config import MethodSettings, RunConfig, SupplyConfig

Weekday = Literal["mon", "tue", "wed", "thu", "fri", "sat", "sun"]
WORKING_DAYS: tuple[Weekday, ...] = ("mon", "tue", "wed", "thu", "fri")
WEEKDAYS: tuple[str, ...] = ("mon", "tue", "wed", "thu", "fri", "sat", "sun")
WEEK_PATTERN = r"^\d{4}-W(0[1-9]|[1-4]\d|5[0-3])$"
CURRENT_FILE = "current.json"
WEEK_DONE_FILE = "week.json"
PartitionKind = Literal["trips", "gps"]
# Bounds that reject no fix: a week on an OSM extract has no network to bound its GPS before matching.
WORLD_LONLAT = (-180.0, -90.0, 180.0, 90.0)
# Settings a week passes unchanged to its calibration run: the method's, shared with RunConfig.
RUN_SETTINGS = tuple(MethodSettings.model_fields)


class WeeklyConfig(MethodSettings):
    """The weekly recalibration of one city: where its data arrive, what a week reads, where it goes.

    The calibration settings (``penetration_rate`` … ``simulation``) are ``MethodSettings``,
    the same as a ``RunConfig``'s; ``supply.initial`` is used only by a city's first week,
    later weeks start from the last good week's calibrated parameters.
    """

    city: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="name used for runs and folders")
    timezone: str = Field("Europe/Berlin", description="the city's IANA time zone; weeks and the schedule use it")
    partitions_dir: Path = Field(description="folder of date=YYYY-MM-DD/*.parquet partitions: trips or GPS points")
    counts: Path = Field(description="link counts (Parquet, see README)")
    network: Path = Field(description="SUMO .net.xml(.gz) or OpenStreetMap .osm(.gz)")
    root_dir: Path = Field(Path("weeks"), description="each week goes to root_dir/city/ISO week (weeks/lyon/2024-W10/)")
    weeks: int = Field(4, ge=1, le=52, description="weeks of trips each calibration reads, ending with its week")
    week: str | None = Field(None, pattern=WEEK_PATTERN,
                             description="ISO week to calibrate (2024-W10); empty: the last complete week")
    weekdays: list[Weekday] = Field(default_factory=lambda: list(WORKING_DAYS),
                                    min_length=1, description="days of the week that make a typical weekday")
    max_missing_days: int = Field(0, ge=0, description="days without a partition a week tolerates (holidays)")
    result_storage: Path | None = Field(
        None, description="Prefect result/cache folder; default: root_dir/city/.trajcal-cache")

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, name: str) -> str:
        try:
            ZoneInfo(name)
        except (ZoneInfoNotFoundError, ValueError):
            msg = f"timezone {name!r} is not an IANA time zone (e.g. Europe/Berlin, America/New_York)"
            raise ValueError(msg) from None
        return name

    def _run_settings(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in RUN_SETTINGS}

    @property
    def city_dir(self) -> Path:
        """Return the folder of this city's weeks: ``<root_dir>/<city>``."""
        return Path(self.root_dir) / self.city

    def week_dir(self, week: str) -> Path:
        """Return the folder of one week's inputs and outputs."""
        return self.city_dir / week


# --- weeks -------------------------------------------------------------------------------

def iso_week(day: dt.date) -> str:
    """Return the ISO week of ``day`` as ``YYYY-Www``."""
    year, week, _ = day.isocalendar()
    return f"{year}-W{week:02d}"


def week_monday(week: str) -> dt.date:
    """Return the Monday of ISO week ``YYYY-Www``."""
    year, number = week.split("-W")
    return dt.date.fromisocalendar(int(year), int(number), 1)


def shift_week(week: str, weeks: int) -> str:
    """Return the ISO week ``weeks`` weeks after (negative: before) ``week``."""
    return iso_week(week_monday(week) + dt.timedelta(weeks=weeks))


def last_complete_week(moment: dt.datetime, timezone: str) -> str:
    """Return the ISO week before the one ``moment`` falls in, in the city's time zone.

    A run scheduled for Monday 03:00 calibrates the week that ended the night before.
    """
    if moment.tzinfo is None:
        msg = "moment must carry a time zone (a naive datetime is ambiguous)"
        raise ValueError(msg)
    local_day = moment.astimezone(ZoneInfo(timezone)).date()
    return iso_week(local_day - dt.timedelta(days=7))


def window_days(week: str, weeks: int, weekdays: Sequence[str]) -> list[dt.date]:
    """Return the days a week reads: the chosen weekdays of ``weeks`` weeks ending with ``week``."""
    wanted = {WEEKDAYS.index(d) for d in weekdays}
    first = week_monday(shift_week(week, -(weeks - 1)))
    days = (first + dt.timedelta(days=i) for i in range(7 * weeks))
    return [day for day in days if day.weekday() in wanted]


# --- partitions --------------------------------------------------------------------------

def partition_name(day: dt.date) -> str:
    """Return the folder name of one day's partition: ``date=YYYY-MM-DD``."""
    return f"date={day.isoformat()}"


def write_partitions(trips: pd.DataFrame, out_dir: Path) -> list[Path]:
    """Write a trip table as one partition per day, ``date=YYYY-MM-DD/part.parquet``; return the files."""
    written = []
    for day, group in trips.groupby("date", sort=True):
        written.append(io.write_trips(Path(out_dir) / partition_name(day) / "part.parquet",
                                      group.reset_index(drop=True)))
    return written


def land_partitions(trips: pd.DataFrame, out_dir: Path, *, replace: bool = False) -> list[Path]:
    """Write a day's (or several days') trips into their partitions; return the files written.

    A day that already has a partition is an error naming it, unless ``replace``: a
    feed delivered twice must not double a day's trips.
    """
    days = sorted(pd.to_datetime(trips["date"]).dt.date.unique())
    _clear_days(Path(out_dir), days, replace=replace, what="trips")
    return write_partitions(trips, out_dir)


def land_gps_partitions(points: pd.DataFrame, out_dir: Path, *, replace: bool = False) -> list[Path]:
    """Write GPS fixes (``gps.read_gps_table``'s table) into their days' partitions; return the files written.

    A trip goes whole to the day its first fix is of, so a trip over midnight stays one.
    A vehicle's trace is cut at local midnight and each day's piece is named
    ``<vehicle_id>@YYYY-MM-DD``: a fleet's vehicles recur every day, and a week's ids must
    be unique across its partitions. A day that already has a partition is an error naming
    it, unless ``replace``.
    """
    id_column = _gps_id_column(points)
    fix_time = _fix_times(points)
    if id_column == "trip_id":
        day = fix_time.groupby(points["trip_id"].to_numpy()).transform("min").dt.date
    else:
        day = fix_time.dt.date
    if day.isna().any():
        row = int(np.flatnonzero(day.isna().to_numpy())[0])
        msg = (f"GPS row {row} ({id_column}={points[id_column].iloc[row]!r}) has no date or time: it belongs "
               f"to no day's partition.")
        raise InputError(msg)
    if id_column == "vehicle_id":
        points = points.assign(vehicle_id=points["vehicle_id"] + "@" + day.astype(str))
    days = sorted(day.unique())
    out_dir = Path(out_dir)
    _clear_days(out_dir, days, replace=replace, what="GPS points")
    return [gps.write_gps_points(out_dir / partition_name(d) / "part.parquet",
                                 points[(day == d).to_numpy()].reset_index(drop=True)) for d in days]


def _clear_days(out_dir: Path, days: Sequence[dt.date], *, replace: bool, what: str) -> None:
    """Remove the partitions of ``days`` when ``replace``; else raise InputError naming those that exist."""
    there = [d for d in days if any((out_dir / partition_name(d)).glob("*.parquet"))]
    if there and not replace:
        names = ", ".join(partition_name(d) for d in there)
        msg = (f"{out_dir}: {names} already hold data; pass --replace to overwrite them "
               f"(a day's {what} delivered twice would count twice).")
        raise InputError(msg)
    for day in there:
        for old in (out_dir / partition_name(day)).glob("*.parquet"):
            old.unlink()


def feed_coverage(partitions_dir: Path, weekdays: Sequence[str] = WEEKDAYS[:5]) -> dict[str, Any]:
    """Return which days the partitions hold: the days, the complete ISO weeks of ``weekdays``, the latest week."""
    partitions_dir = Path(partitions_dir)
    days = sorted(dt.date.fromisoformat(p.name.removeprefix("date="))
                  for p in partitions_dir.glob("date=*") if any(p.glob("*.parquet")))
    wanted = {WEEKDAYS.index(d) for d in weekdays}
    by_week: dict[str, set[int]] = {}
    for day in days:
        by_week.setdefault(iso_week(day), set()).add(day.weekday())
    complete = [w for w, present in sorted(by_week.items()) if wanted <= present]
    return {"days": days, "weeks": sorted(by_week), "complete_weeks": complete,
            "latest_week": max(by_week) if by_week else None}


def feed_advice(coverage: dict[str, Any], *, weeks: int, weekdays: Sequence[str]) -> str | None:
    """Return what to set for a weekly run on a feed shorter than ``weeks`` weeks of ``weekdays``, or None."""
    latest = coverage["latest_week"]
    if latest is None:
        return None
    # The run of week W reads the weeks ending with W: count those that are there, from W back.
    present = set(coverage["weeks"])
    run_of = 0
    while run_of < weeks and shift_week(latest, -run_of) in present:
        run_of += 1
    n_missing = len(set(window_days(latest, max(run_of, 1), weekdays)) - set(coverage["days"]))
    if run_of >= weeks and not n_missing:
        return None
    settings = {"week": latest, "weeks": max(run_of, 1)} | ({"max_missing_days": n_missing} if n_missing else {})
    why = [f"{run_of} of the {weeks} week(s) a run reads end with {latest}"] if run_of < weeks else []
    if n_missing:
        why.append(f"{n_missing} of their {', '.join(weekdays)} have no partition")
    given = ", ".join(f"{k}: {v}" for k, v in settings.items())
    return (f"the feed is shorter than the weekly run's settings ({'; '.join(why)}): set {given} "
            f"(or limit weekdays to the days there are), or deploy with fewer TRAJCAL_WEEKS.")


@dataclass(frozen=True)
class WeekTrips:
    """A week's trips concatenated from its partitions, and what was read."""

    week: str
    trips: pd.DataFrame
    partitions: list[dict[str, Any]]
    missing_days: list[dt.date]

    def record(self) -> dict[str, Any]:
        """Return what was read, for ``input/partitions.json``."""
        return {"week": self.week, "kind": "trips", "trips": len(self.trips), "partitions": self.partitions,
                "missing": [partition_name(d) for d in self.missing_days]}


@dataclass(frozen=True)
class WeekGps:
    """A week's raw GPS fixes concatenated from its partitions, and what was read.

    ``points`` has ``gps.read_gps_table``'s columns (the id column, ``date``, ``time_s``,
    ``lon``, ``lat``, optional ones), in the partitions' order: the matching validates
    and splits them again, so every rejected trip is listed with its reason.
    """

    week: str
    points: pd.DataFrame
    id_column: str
    partitions: list[dict[str, Any]]
    missing_days: list[dt.date]

    def record(self) -> dict[str, Any]:
        """Return what was read, for ``input/partitions.json``."""
        return {"week": self.week, "kind": "gps", "id_column": self.id_column, "fixes": len(self.points),
                "trips": sum(p["trips"] for p in self.partitions), "partitions": self.partitions,
                "missing": [partition_name(d) for d in self.missing_days]}


def partition_files(partitions_dir: Path, week: str, days: Sequence[dt.date], *,
                    max_missing_days: int = 0) -> dict[dt.date, list[Path]]:
    """Return each day's partition files; raise InputError when the folder or too many days are missing."""
    partitions_dir = Path(partitions_dir)
    if not partitions_dir.is_dir():
        msg = f"week {week}: the partitions folder {partitions_dir} does not exist."
        raise InputError(msg)
    files = {day: sorted((partitions_dir / partition_name(day)).glob("*.parquet")) for day in days}
    missing = [day for day in days if not files[day]]
    if len(missing) > max_missing_days or len(missing) == len(days):
        names = ", ".join(partition_name(d) for d in missing)
        msg = (f"week {week}: {len(missing)} of the {len(days)} days it reads have no trips in "
               f"{partitions_dir}: {names} missing or empty (up to {max_missing_days} may be missing; "
               f"raise max_missing_days for a holiday). The last good week stays current.")
        raise InputError(msg)
    return files


def file_kind(file: Path) -> PartitionKind | None:
    """Return what a partition file holds by its columns: ``gps`` points, ``trips``, or None if unreadable."""
    names = gps.gps_schema_names(file)
    if names is None:
        return None
    return "gps" if gps.is_gps_schema(names) else "trips"


def week_kind(files: dict[dt.date, list[Path]], week: str) -> PartitionKind:
    """Return what a week's partition files hold; raise InputError naming a trip and a GPS partition if both.

    An unreadable file counts as neither: the reader of the week's kind names what is wrong with it.
    """
    first: dict[str, str] = {}  # kind → the first partition file of that kind
    for day, day_files in files.items():
        for file in day_files:
            kind = file_kind(file)
            if kind is not None:
                first.setdefault(kind, f"{partition_name(day)} ({file.name})")
    if len(first) > 1:
        msg = (f"week {week}: partition {first['trips']} holds map-matched trips (an edges column) and "
               f"partition {first['gps']} raw GPS points (time, lon, lat); the partitions of one week must "
               f"all be one or the other. The last good week stays current.")
        raise InputError(msg)
    return "gps" if "gps" in first else "trips"


def read_week(partitions_dir: Path, week: str, days: Sequence[dt.date], *,
              known_edges: set[str] | None = None, gps_settings: gps.GpsSettings | None = None,
              bounds_lonlat: tuple[float, float, float, float] | None = None,
              max_missing_days: int = 0) -> WeekTrips | WeekGps:
    """Return the week's trips, or its GPS points, from the partitions of ``days``, each partition validated.

    The kind is recognised by the files' columns (see ``week_kind``). GPS is read with
    ``gps_settings`` (default ``GpsSettings()``) and checked against ``bounds_lonlat``, the
    network's (default: no bounds, for a network still to be built). Raises InputError
    naming the partition for missing days, a mix of kinds, a partition that breaks its
    contract or holds another day's trips or fixes, and an id two partitions share.
    """
    files = partition_files(partitions_dir, week, days, max_missing_days=max_missing_days)
    missing = [day for day in days if not files[day]]
    if week_kind(files, week) == "gps":
        points, id_column, record = _read_gps_partitions(files, week, gps_settings or gps.GpsSettings(),
                                                         bounds_lonlat or WORLD_LONLAT)
        return WeekGps(week, points, id_column, record, missing)
    trips, record = _read_trip_partitions(files, week, known_edges)
    return WeekTrips(week, trips, record, missing)


def read_week_trips(partitions_dir: Path, week: str, days: Sequence[dt.date], *,
                    known_edges: set[str] | None = None, max_missing_days: int = 0) -> WeekTrips:
    """Return the trips of ``days`` from their partitions, each validated against the trip contract.

    Raises InputError naming the partition when more than ``max_missing_days`` days have no
    partition, when a partition's file breaks the contract (see ``io.read_trips``), when it
    holds trips of another day, when two partitions share a trip id, or when the week's
    partitions hold GPS points (``read_week`` reads both).
    """
    found = read_week(partitions_dir, week, days, known_edges=known_edges, max_missing_days=max_missing_days)
    if not isinstance(found, WeekTrips):
        msg = f"week {week}: the partitions in {partitions_dir} hold raw GPS points, not map-matched trips."
        raise InputError(msg)
    return found


def _repeated_id(ids: pd.Series, seen: dict[str, str], week: str, where: str, id_column: str) -> None:
    """Raise InputError when an id of the partition file ``where`` was in an earlier one; else remember them."""
    clash = ids[ids.isin(seen)]
    if len(clash):
        first = clash.iloc[0]
        msg = (f"week {week}: partition {where} repeats {id_column} {first!r} of partition {seen[first]} "
               f"({clash.nunique()} {id_column}(s) in all); {id_column}s must be unique across the week's partitions.")
        raise InputError(msg)
    seen.update(dict.fromkeys(ids.unique(), where))


def _read_trip_partitions(files: dict[dt.date, list[Path]], week: str,
                          known_edges: set[str] | None) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    frames, record = [], []
    seen: dict[str, str] = {}  # trip id → the partition file that had it
    for day, day_files in files.items():
        for file in day_files:
            frame = _read_partition_file(file, week, day, known_edges)
            _repeated_id(frame["trip_id"], seen, week, f"{partition_name(day)} ({file.name})", "trip_id")
            frames.append(frame)
            record.append({"partition": partition_name(day), "file": file.name, "trips": len(frame)})
    return pd.concat(frames, ignore_index=True), record


def _read_partition_file(file: Path, week: str, day: dt.date, known_edges: set[str] | None) -> pd.DataFrame:
    try:
        frame = io.read_trips(file, known_edges=known_edges)
    except InputError as exc:
        msg = f"week {week}: partition {partition_name(day)} is bad: {exc} The last good week stays current."
        raise InputError(msg) from exc
    dates = pd.to_datetime(frame["date"]).dt.date
    other = dates != day
    if other.any():
        i = int(other.to_numpy().nonzero()[0][0])
        msg = (f"week {week}: partition {partition_name(day)} ({file}) holds trips of another day: "
               f"row {i} (trip_id={frame['trip_id'].iloc[i]!r}) is dated {dates.iloc[i]} "
               f"({int(other.sum())} row(s) in all). The last good week stays current.")
        raise InputError(msg)
    return frame


def _read_gps_partitions(files: dict[dt.date, list[Path]], week: str, settings: gps.GpsSettings,
                         bounds_lonlat: tuple[float, float, float, float],
                         ) -> tuple[pd.DataFrame, str, list[dict[str, Any]]]:
    frames, record = [], []
    seen: dict[str, str] = {}  # trip or vehicle id → the partition file that had it
    id_first: tuple[str, str] | None = None  # the week's id column, and the partition that set it
    for day, day_files in files.items():
        for file in day_files:
            where = f"{partition_name(day)} ({file.name})"
            raw, row = _read_gps_partition_file(file, week, day, settings, bounds_lonlat)
            id_column = raw.attrs["id_column"]
            if id_first is None:
                id_first = (id_column, where)
            elif id_column != id_first[0]:
                msg = (f"week {week}: partition {where} identifies its GPS by {id_column} and partition "
                       f"{id_first[1]} by {id_first[0]}; one week's partitions need one of trip_id or "
                       f"vehicle_id. The last good week stays current.")
                raise InputError(msg)
            _repeated_id(raw[id_column], seen, week, where, id_column)
            frames.append(raw)
            record.append({"partition": partition_name(day), "file": file.name, **row})
    assert id_first is not None  # partition_files leaves at least one day with files
    return pd.concat(frames, ignore_index=True), id_first[0], record


def _read_gps_partition_file(file: Path, week: str, day: dt.date, settings: gps.GpsSettings,
                             bounds_lonlat: tuple[float, float, float, float]) -> tuple[pd.DataFrame, dict[str, int]]:
    """Return a partition file's fixes and what it holds: fixes, trips that pass validation, rejected trips."""
    try:
        raw = gps.read_gps_table(file, settings)
    except InputError as exc:
        msg = f"week {week}: partition {partition_name(day)} is bad: {exc} The last good week stays current."
        raise InputError(msg) from exc
    id_column = raw.attrs["id_column"]
    _check_gps_day(raw, file, week, day, id_column)
    # The day's trips checked as matching will check them: a partition none of whose trips
    # could be matched (lon and lat swapped, another city's feed) is bad, not an empty day.
    valid = gps.validate_points(raw, bounds_lonlat, settings)
    if valid.n_trips == 0:
        msg = (f"week {week}: partition {partition_name(day)} ({file}) is bad: none of its "
               f"{raw[id_column].nunique()} GPS {id_column}(s) passed validation ({valid.rejected_counts()}). "
               f"The last good week stays current.")
        raise InputError(msg)
    row = {"fixes": len(raw), "trips": valid.n_trips, "rejected": len(valid.rejected)}
    if id_column == "vehicle_id":
        row["vehicles"] = int(raw["vehicle_id"].nunique())
    return raw, row


def _fix_times(points: pd.DataFrame) -> pd.Series:
    """Return each fix's local time stamp (``date`` plus ``time_s``, which may run past midnight)."""
    return pd.to_datetime(points["date"], errors="coerce") + pd.to_timedelta(points["time_s"], unit="s")


def _gps_id_column(points: pd.DataFrame) -> str:
    return points.attrs.get("id_column", "trip_id" if "trip_id" in points.columns else "vehicle_id")


def _check_gps_day(raw: pd.DataFrame, file: Path, week: str, day: dt.date, id_column: str) -> None:
    """Raise InputError naming the row when a trip (or trace) of the file starts on another day.

    A trip belongs to the day it starts, as a trip table's ``date`` is its departure's: its
    fixes may run past midnight, into the next day but no further.
    """
    fix_time = _fix_times(raw)
    start_day = fix_time.groupby(raw[id_column].to_numpy()).transform("min").dt.normalize()
    target = pd.Timestamp(day)
    # a fix without a time is validation's to reject, with its reason
    bad = fix_time.notna() & ((start_day != target) | (fix_time.dt.normalize() > target + pd.Timedelta(days=1)))
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        what = "trip" if id_column == "trip_id" else "trace"
        msg = (f"week {week}: partition {partition_name(day)} ({file}) holds GPS of another day: row {i} "
               f"({id_column}={raw[id_column].iloc[i]!r}) is a fix of {fix_time.iloc[i]:%Y-%m-%d %H:%M:%S}, "
               f"its {what} starting on {start_day.iloc[i]:%Y-%m-%d} ({int(bad.sum())} fix(es) in all); a {what} "
               f"belongs to the partition of the day it starts. The last good week stays current.")
        raise InputError(msg)


# --- the last good week and the warm start ------------------------------------------------

def read_current(city_dir: Path) -> dict[str, Any] | None:
    """Return the city's ``current.json`` (the week whose calibration is in use), or None."""
    path = Path(city_dir) / CURRENT_FILE
    return json.loads(path.read_text()) if path.exists() else None


def previous_good_week(city_dir: Path, week: str) -> str | None:
    """Return the latest week before ``week`` whose calibration succeeded, or None."""
    city_dir = Path(city_dir)
    if not city_dir.is_dir():
        return None
    done = sorted(p.parent.name for p in city_dir.glob(f"*/{WEEK_DONE_FILE}"))
    earlier = [w for w in done if w < week]  # ISO weeks 'YYYY-Www' sort as text
    return earlier[-1] if earlier else None


def calibrated_parameters(week_dir: Path) -> dict[str, Any]:
    """Return the calibrated parameters a week's supply stage wrote."""
    path = Path(week_dir) / "supply" / "calibrated_parameters.json"
    if not path.exists():
        msg = f"{path} does not exist: week {Path(week_dir).name} has no calibrated parameters."
        raise InputError(msg)
    return json.loads(path.read_text())["parameters"]


def warm_started(supply: SupplyConfig, previous: dict[str, Any] | None) -> SupplyConfig:
    """Return ``supply`` starting SPSA from last week's values of the parameters it calibrates."""
    if not previous:
        return supply
    names = supply.calibrated_names()
    start = {**supply.initial, **{k: v for k, v in previous.items() if k in names}}
    return SupplyConfig.model_validate({**supply.model_dump(), "initial": start})


def week_run_config(config: WeeklyConfig, week: str, trips_file: Path,
                    previous: dict[str, Any] | None = None) -> RunConfig:
    """Return the calibration run of one week: its trips, its folder, the warm-started supply."""
    settings = config._run_settings() | {"supply": warm_started(config.supply, previous)}
    return RunConfig.model_validate({
        **settings, "trips": trips_file, "counts": config.counts, "network": config.network,
        "output_dir": config.week_dir(week), "city": config.city,
        "result_storage": config.result_storage or config.city_dir / ".trajcal-cache",
    })


# --- what changed since last week ---------------------------------------------------------

FIT_LABELS = {
    "travel_time_mse_s2": "travel-time MSE (s²)", "travel_time_rmse_s": "travel-time RMSE (s)",
    "travel_time_mape_pct": "travel-time MAPE (%)", "trips_within_15pct_pct": "trips within 15 % (%)",
    "throughput_pct": "throughput (%)", "geh_below_5_pct": "counted link windows with GEH < 5 (%)",
    "spsa_iterations": "SPSA iterations", "spsa_status": "SPSA stopped because",
    "observed_trips": "observed trips", "days": "days of trips",
}

@dataclass(frozen=True)
class WeekSummary:
    """What a week's calibration gave: parameters, vehicles per interval, fit."""

    week: str
    parameters: dict[str, Any]
    demand: pd.DataFrame  # interval, begin_h, end_h, vehicles
    fit: dict[str, Any]


def read_week_summary(week_dir: Path) -> WeekSummary:
    """Return the summary of a finished week from the files its run wrote."""
    week_dir = Path(week_dir)
    supply = json.loads((week_dir / "supply" / "calibrated_parameters.json").read_text())
    run = yaml.safe_load((week_dir / "config.yaml").read_text())
    manifest = json.loads((week_dir / "manifest.json").read_text())
    vehicles = pd.read_parquet(week_dir / "demand" / "vehicles.parquet", columns=["interval"])
    per_interval = vehicles["interval"].value_counts()
    demand = pd.DataFrame([
        {"interval": i, "begin_h": float(b), "end_h": float(e), "vehicles": int(per_interval.get(i, 0))}
        for i, (b, e) in enumerate(run["intervals_h"])
    ])
    # The evaluated model's figures, as the report and the comparison table give them (SPSA's own
    # lowest loss is a perturbed point's, on one seed: it is not the model that was written).
    metrics_file = week_dir / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.exists() else {}
    calibrated = metrics.get("scenarios", {}).get(CALIBRATED, {})
    fit = {
        "travel_time_mse_s2": calibrated.get("mse_s2"), "travel_time_rmse_s": calibrated.get("rmse_s"),
        "travel_time_mape_pct": _pct_of(calibrated.get("mape")),
        "trips_within_15pct_pct": _pct_of(calibrated.get("within_15pct")),
        "throughput_pct": _pct_of(calibrated.get("throughput")),
        "geh_below_5_pct": _pct_of(calibrated.get("geh_share_below_5")),
        "spsa_iterations": supply.get("iterations"), "spsa_status": supply.get("status"),
        "observed_trips": manifest["trips"]["observed"], "days": manifest["trips"]["days"],
    }
    return WeekSummary(week_dir.name, supply["parameters"], demand, fit)


def _pct_of(share: float | None) -> float | None:
    return None if share is None else 100.0 * share


def _change(new: Any, old: Any) -> dict[str, Any]:
    row: dict[str, Any] = {"last_week": old, "this_week": new}
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (new, old))
    if numeric:
        row["change"] = new - old
        row["change_pct"] = 100.0 * (new - old) / old if old else None
    else:
        row["changed"] = new != old
    return row


def compare_weeks(current: WeekSummary, previous: WeekSummary | None) -> dict[str, Any]:
    """Return this week against last week: parameters, vehicles per interval and fit, with changes."""
    if previous is None:
        return {
            "week": current.week, "previous_week": None,
            "parameters": {k: {"this_week": v} for k, v in current.parameters.items()},
            "demand": [{"interval": r["interval"], "begin_h": r["begin_h"], "end_h": r["end_h"],
                        "this_week": r["vehicles"]} for r in current.demand.to_dict("records")],
            "fit": {k: {"this_week": v} for k, v in current.fit.items()},
        }
    names = list(dict.fromkeys([*current.parameters, *previous.parameters]))
    old_demand = previous.demand.set_index("interval")["vehicles"]
    demand = []
    for row in current.demand.to_dict("records"):
        vehicles = row.pop("vehicles")
        demand.append({**row, **_change(vehicles, int(old_demand.get(row["interval"], 0)))})
    return {
        "week": current.week, "previous_week": previous.week,
        "parameters": {n: _change(current.parameters.get(n), previous.parameters.get(n)) for n in names},
        "demand": demand,
        "fit": {k: _change(v, previous.fit.get(k)) for k, v in current.fit.items()},
    }


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:,.4g}" if abs(value) < 1000 else f"{value:,.0f}"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value).replace("|", "\\|")  # a status message must not split the table


def _with_unit(name: str) -> str:
    spec = param_space.PARAMETER_SPACE.get(name)
    return f"{name} ({spec.unit})" if spec is not None and spec.unit else name


def _pct(value: Any) -> str:
    return "–" if value is None else f"{value:+.1f}%"


def changes_markdown(changes: dict[str, Any], city: str) -> str:
    """Return the comparison as a short Markdown report."""
    previous = changes["previous_week"]
    lines = [f"# {city}: week {changes['week']}", ""]
    if previous is None:
        lines += ["First calibration of this city: there is no earlier week to compare with.", ""]
    else:
        lines += [f"Compared with week {previous}, the calibration this one started from.", ""]

    def table(title: str, first: str, rows: list[tuple[str, dict[str, Any]]]) -> None:
        lines.extend([f"## {title}", ""])
        if previous is None:
            lines.extend([f"| {first} | this week |", "|---|---:|"])
            lines.extend(f"| {name} | {_cell(r['this_week'])} |" for name, r in rows)
        else:
            lines.extend([f"| {first} | last week | this week | change |", "|---|---:|---:|---:|"])
            for name, r in rows:
                change = _pct(r.get("change_pct")) if "change" in r else ("changed" if r.get("changed") else "")
                lines.append(f"| {name} | {_cell(r['last_week'])} | {_cell(r['this_week'])} | {change} |")
        lines.append("")

    table("Supply parameters", "parameter", [(_with_unit(n), r) for n, r in changes["parameters"].items()])
    table("Demand: vehicles per interval", "interval",
          [(f"{r['begin_h']:g}-{r['end_h']:g} h", r) for r in changes["demand"]])
    table("Fit of the calibrated model (as in the report)", "measure",
          [(FIT_LABELS.get(k, k), r) for k, r in changes["fit"].items()])
    return "\n".join(lines)


# --- publishing a good week ---------------------------------------------------------------

def publish_week(city_dir: Path, week: str, *, warm_start_from: str | None,
                 finished_at: dt.datetime) -> dict[str, Any]:
    """Mark ``week`` as succeeded and make it current unless a later week already is; return current.

    Both files are written atomically, so a reader sees the old pointer or the new one.
    """
    city_dir = Path(city_dir)
    stamp = finished_at.isoformat(timespec="seconds")
    io.write_json(city_dir / week / WEEK_DONE_FILE,
                  {"week": week, "warm_start_from": warm_start_from, "finished_at": stamp})
    current = read_current(city_dir)
    if current is None or current["week"] <= week:
        current = {"week": week, "path": week, "updated_at": stamp,
                   "calibrated_parameters": f"{week}/supply/calibrated_parameters.json"}
        io.write_json(city_dir / CURRENT_FILE, current)
    return current
