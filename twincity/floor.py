"""The floors' cases, read from a twin city's truth: its true demand, parameters and seeds.

``calibration.baselines`` simulates and scores a floor like every other scenario; what
it simulates comes from here. A run finds the truth by its configuration's
``truth_dir`` (``trajcal twin`` writes it), never by guessing a path from the trips.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from calibration import io
from calibration._errors import InputError
from calibration.demand import PROBE_PREFIX
from calibration.preflight import check_truth_dir
from twincity.spec import day_seed

__all__ = ["FloorCase", "floor_case", "read_truth_meta", "typical_day_route_files"]


def read_truth_meta(truth_dir: Path) -> dict:
    """Return the twin's ``parameters.json`` (true parameters, spec, dates) from ``truth_dir``.

    Raises
    ------
    InputError
        ``truth_dir`` is no folder, or holds no ``parameters.json`` (not a twin's truth).
    """
    meta_file = check_truth_dir(truth_dir) / "parameters.json"
    return json.loads(meta_file.read_text())


@dataclass(frozen=True, eq=False)
class FloorCase:
    """What the floor needs from a twin city.

    Attributes
    ----------
    route_file
        The true demand of the tagged trips' day (``truth/routes/day{d}.rou.xml``);
        it defines the truth's other vehicle types (trucks) itself.
    parameters
        The true supply parameters (the rerouting device among them).
    seed
        A SUMO seed the twin's own run of that day did not use.
    observed
        The observed table re-keyed to the vehicle ids of ``route_file``.
    day
        The twin day (0-based).
    microscopic
        The truth was simulated with SUMO micro; so is the floor.
    """

    route_file: Path
    parameters: dict
    seed: int
    observed: pd.DataFrame
    day: int
    microscopic: bool = False


def floor_case(truth_dir: Path, observed: pd.DataFrame, *, seed: int | None = None) -> FloorCase:
    """Return the floor's inputs for the twin: the tagged trips' true day, its route file, the truth.

    The tagged vehicles of the method's demand are ``probe_<trip_id>``; a twin probe's
    trip id names its day and vehicle, so each observation is matched to the true
    vehicle it came from. ``seed`` defaults to one the twin's own run of that day did
    not use.

    Raises
    ------
    InputError
        The tagged trips are not twin probes, or come from more than one day.
    """
    truth_dir = Path(truth_dir)
    meta = read_truth_meta(truth_dir)
    truth = pd.read_parquet(truth_dir / "trips.parquet", columns=["day", "vehicle_id", "trip_id"])
    truth = truth[truth["trip_id"].notna()]
    trip_id = observed["vehicle_id"].astype(str).str.removeprefix(PROBE_PREFIX)
    slow = observed["slow"].to_numpy(bool) if "slow" in observed.columns else False
    matched = pd.DataFrame({"trip_id": trip_id.to_numpy(), "depart_s": observed["depart_s"].to_numpy(),
                            "observed_s": observed["observed_s"].to_numpy(), "slow": slow}).merge(truth, on="trip_id")
    if matched.empty:
        msg = f"none of the tagged trips is a probe of the twin in {truth_dir}; no floor can be built."
        raise InputError(msg)
    days = matched["day"].unique()
    if len(days) != 1:
        msg = f"the tagged trips come from {len(days)} twin days ({sorted(days)}); the floor needs one."
        raise InputError(msg)
    day = int(days[0])
    twin_seed = day_seed(int(meta["spec"]["seed"]), day)  # the seed build_twin simulated the day with
    return FloorCase(
        route_file=truth_dir / "routes" / f"day{day}.rou.xml",
        parameters=dict(meta["true_parameters"]),
        seed=twin_seed + 1 if seed is None else seed,
        observed=matched[["vehicle_id", "depart_s", "observed_s", "slow"]].reset_index(drop=True),
        day=day,
        microscopic=bool(meta.get("truth", {}).get("microscopic", False)),
    )


def typical_day_route_files(truth_dir: Path, case: FloorCase, out_dir: Path) -> dict[int, Path]:
    """Write, for every twin day but the reference one, its true demand with ``case``'s probe trips.

    Each other day's probe vehicles leave (so that the total stays a day's); every probe
    vehicle of the reference day comes in with its true route and departure and its own
    id — the tagged trips, which ``case.observed`` scores, and the probes cleaning kept
    out of the travel-time comparison, which the method's demand carries as vehicles too.
    The others are renamed ``d<day>_<id>`` to keep ids unique; the vehicle types the
    true route files define (the truth's trucks) open each file, so trucks stay trucks.
    Returns day → ``floor_day<day>.rou.xml``.
    """
    truth_dir, out_dir = Path(truth_dir), Path(out_dir)
    n_days = len(read_truth_meta(truth_dir)["dates"])
    truth = pd.read_parquet(truth_dir / "trips.parquet", columns=["day", "vehicle_id", "is_probe"])
    tagged = set(case.observed["vehicle_id"])
    probes = set(truth.loc[(truth["day"] == case.day) & truth["is_probe"], "vehicle_id"]) | tagged
    reference_root = ET.parse(case.route_file).getroot()
    reference = [v for v in reference_root.iter("vehicle") if v.get("id") in probes]
    vehicle_types = {t.get("id"): t for t in reference_root.iter("vType")}
    missing = tagged - {v.get("id") for v in reference}
    if missing:
        msg = (f"{case.route_file}: {len(missing)} of the {len(tagged)} tagged trips "
               "are not in the reference day's true route file.")
        raise InputError(msg)
    written = {}
    for day in range(n_days):
        if day == case.day:
            continue
        day_file = truth_dir / "routes" / f"day{day}.rou.xml"
        if not day_file.exists():
            msg = f"{day_file}: no true route file for twin day {day}."
            raise InputError(msg)
        day_probes = set(truth.loc[(truth["day"] == day) & truth["is_probe"], "vehicle_id"])
        day_root = ET.parse(day_file).getroot()
        vehicles = [v for v in day_root.iter("vehicle") if v.get("id") not in day_probes]
        types = vehicle_types | {t.get("id"): t for t in day_root.iter("vType")}
        for vehicle in vehicles:
            vehicle.set("id", f"d{day}_{vehicle.get('id')}")
        root = ET.Element("routes")
        root.append(ET.Comment(f" true demand of twin day {day} with the {len(reference)} probe trips "
                               f"of day {case.day} ({len(tagged)} of them tagged) "))
        root.extend(types.values())
        root.extend(sorted(vehicles + reference, key=lambda v: float(v.attrib["depart"])))
        ET.indent(root, space="    ")
        out_file = out_dir / f"floor_day{day}.rou.xml"
        with io.atomic_path(out_file) as tmp:
            ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
        written[day] = out_file
    return written


