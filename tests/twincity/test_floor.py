"""Known-answer tests for twincity.floor: the typical-day floor's route files, the truth folder's errors."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pandas as pd
import pytest

from calibration._errors import InputError
from twincity.floor import FloorCase, floor_case, typical_day_route_files


def write_routes(path, vehicles: list[tuple[str, float]]) -> None:
    root = ET.Element("routes")
    ET.SubElement(root, "route", id="r0", edges="a b")
    for vid, depart in vehicles:
        ET.SubElement(root, "vehicle", id=vid, depart=f"{depart:.2f}", route="r0")
    ET.ElementTree(root).write(path)


@pytest.fixture
def truth(tmp_path):
    (tmp_path / "routes").mkdir()
    (tmp_path / "parameters.json").write_text(json.dumps({"dates": ["2024-03-04", "2024-03-05"]}))
    # Day 0: p1 (tagged), p2 (a probe cleaning kept out of the comparison), v1. Day 1: q1 (probe), w1, w2.
    pd.DataFrame({"day": [0, 0, 0, 1, 1, 1], "vehicle_id": ["p1", "p2", "v1", "q1", "w1", "w2"],
                  "is_probe": [True, True, False, True, False, False]}).to_parquet(tmp_path / "trips.parquet")
    write_routes(tmp_path / "routes" / "day0.rou.xml", [("p1", 10.0), ("v1", 20.0), ("p2", 30.0)])
    write_routes(tmp_path / "routes" / "day1.rou.xml", [("w1", 5.0), ("q1", 15.0), ("w2", 25.0)])
    return tmp_path


def case(truth, tagged: list[str]) -> FloorCase:
    return FloorCase(route_file=truth / "routes" / "day0.rou.xml", parameters={}, seed=1,
                         observed=pd.DataFrame({"vehicle_id": tagged, "depart_s": 0.0, "observed_s": 1.0}), day=0)


def test_other_days_carry_every_probe_of_the_reference_day(truth, tmp_path):
    files = typical_day_route_files(truth, case(truth, ["p1"]), tmp_path / "out")
    assert list(files) == [1]
    vehicles = [(v.get("id"), float(v.get("depart"))) for v in ET.parse(files[1]).getroot().iter("vehicle")]
    # Day 1's own probe leaves; both day-0 probes come in under their own ids, in departure order.
    assert vehicles == [("d1_w1", 5.0), ("p1", 10.0), ("d1_w2", 25.0), ("p2", 30.0)]


def test_a_tagged_trip_missing_from_the_reference_routes_is_an_error(truth, tmp_path):
    with pytest.raises(InputError, match="1 of the 2 tagged trips"):
        typical_day_route_files(truth, case(truth, ["p1", "ghost"]), tmp_path / "out")


def test_the_true_vehicle_types_open_every_typical_day_file(truth, tmp_path):
    for day in (0, 1):
        path = truth / "routes" / f"day{day}.rou.xml"
        root = ET.parse(path).getroot()
        root.insert(0, ET.Element("vType", id="truck", length="12"))
        for vehicle in root.iter("vehicle"):
            if vehicle.get("id") in {"p2", "w2"}:
                vehicle.set("type", "truck")
        ET.ElementTree(root).write(path)
    files = typical_day_route_files(truth, case(truth, ["p1"]), tmp_path / "out")
    root = ET.parse(files[1]).getroot()
    assert [(t.get("id"), t.get("length")) for t in root.iter("vType")] == [("truck", "12")]
    assert list(root).index(next(root.iter("vType"))) < list(root).index(next(root.iter("vehicle")))
    assert {v.get("id"): v.get("type") for v in root.iter("vehicle")} == {
        "d1_w1": None, "p1": None, "d1_w2": "truck", "p2": "truck"}


def test_a_floor_from_a_folder_that_is_no_truth_names_the_entry_and_the_folder(tmp_path):
    observed = pd.DataFrame({"vehicle_id": ["probe_d0_p1"], "depart_s": 0.0, "observed_s": 1.0})
    with pytest.raises(InputError, match=r"^truth_dir: the folder \S*nowhere does not exist"):
        floor_case(tmp_path / "nowhere", observed)
    with pytest.raises(InputError, match=r"^truth_dir: \S* holds no parameters.json"):
        typical_day_route_files(tmp_path, case(tmp_path, ["p1"]), tmp_path / "out")
