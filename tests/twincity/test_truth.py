"""The twin's truth outside the model class, with real SUMO: rerouting drivers, trucks, micro, floors.

Small cities (a few thousand trips a day) so that each truth option runs in seconds.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from calibration import parameters as param_space
from calibration._errors import ConfigError
from calibration.demand import PROBE_PREFIX
from calibration.simulation import run_simulation
from twincity.floor import floor_case, typical_day_route_files
from twincity.spec import CAR_TYPE, MODEL_CLASS_PARAMETERS, TRUCK_TYPE, TRUE_PARAMETERS, TwinSpec, outside_model_class
from twincity.twin import build_twin

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def meso_twin(tmp_path_factory):
    """Two days of a small city whose truth has rerouting drivers, a minor penalty, speed spread and trucks."""
    spec = TwinSpec.small(trips_per_day=4_000.0, true_parameters=dict(TRUE_PARAMETERS), truck_share=0.15,
                          timeout_s=900.0)  # rerouting triples SUMO's CPU time; a busy machine more
    return build_twin(spec, tmp_path_factory.mktemp("twin-outside"), workers=2)


@pytest.fixture(scope="module")
def truth(meso_twin) -> pd.DataFrame:
    return pd.read_parquet(meso_twin.truth_dir / "trips.parquet")


def observed_of_day(truth: pd.DataFrame, day: int, n: int) -> pd.DataFrame:
    """Return the first ``n`` probes of ``day`` as the method's tagged trips (O_k table)."""
    probes = truth[truth["is_probe"] & (truth["day"] == day)].head(n)
    return pd.DataFrame({"vehicle_id": PROBE_PREFIX + probes["trip_id"],
                         "depart_s": probes["depart_s"].to_numpy(),
                         "observed_s": probes["travel_time_s"].to_numpy()})


def test_demo_and_jam_truths_are_no_point_of_the_parameter_space():
    for spec in (TwinSpec.demo(), TwinSpec.jam()):
        reasons = outside_model_class(spec)
        assert any("second vehicle type" in r for r in reasons)
        assert any("outside the parameter space's bounds" in r for r in reasons)
        # Not even a single vehicle type of the trucks' length is a θ.
        with pytest.raises(ConfigError, match="outside its bounds"):
            param_space.check_values({"length": spec.truck_attributes["length"]})
        # The rest of the truth: rerouting drivers, minor penalty and speed spread beside the seven.
        assert spec.true_parameters["rerouting_probability"] == 0.3
        assert spec.true_parameters["rerouting_period"] == 300.0
        assert spec.true_parameters["meso_minor_penalty"] > 0
        assert spec.true_parameters["speed_dev"] != param_space.PARAMETER_SPACE["speed_dev"].default
    assert outside_model_class(TwinSpec.small()) == []
    assert TwinSpec.small().true_parameters == MODEL_CLASS_PARAMETERS
    assert outside_model_class(TwinSpec.small(microscopic=True)) == [
        "simulated with SUMO's microscopic model (trajcal calibrates meso)"]
    with pytest.raises(ValueError, match="unknown vType attribute"):
        TwinSpec.small(truck_attributes={"lenght": 12.0})


def test_the_truth_is_written_with_the_twin(meso_twin):
    meta = json.loads((meso_twin.truth_dir / "parameters.json").read_text())
    assert meta["true_parameters"] == TRUE_PARAMETERS
    assert meta["truth"]["truck_share"] == 0.15
    assert meta["truth"]["microscopic"] is False
    assert meta["truth"]["vehicle_types"][TRUCK_TYPE]["length"] == 12.0
    assert meta["truth"]["outside_model_class"] == outside_model_class(meso_twin.spec)


def test_rerouting_drivers_leave_their_planned_routes(meso_twin, truth):
    arrived = truth[truth["arrived"]]
    rerouted = arrived["reroute_count"] > 0
    # 30 % carry the device; only some of those find a faster route.
    assert 0.02 < rerouted.mean() < 0.35
    assert (arrived.loc[arrived["rerouted"], "reroute_count"] > 0).all()
    assert arrived["rerouted"].sum() > 0
    # The probes carry the routes they drove.
    path_flow = pd.read_parquet(meso_twin.truth_dir / "path_flow.parquet").drop_duplicates("path_id")
    planned = path_flow.set_index("path_id")["edges"].map(tuple)
    probes = pd.read_parquet(meso_twin.trips_file)
    driven = probes.merge(truth[["trip_id", "path_id", "rerouted", "abnormal"]], on="trip_id")
    moved = driven[driven["rerouted"]]
    assert len(moved) > 0
    assert (moved["edges"].map(tuple) != moved["path_id"].map(planned)).all()


def test_trucks_are_their_own_longer_slower_type(meso_twin, truth):
    trucks = truth["vehicle_type"] == TRUCK_TYPE
    assert set(truth["vehicle_type"]) == {CAR_TYPE, TRUCK_TYPE}
    assert abs(trucks.mean() - 0.15) < 4 * np.sqrt(0.15 * 0.85 / len(truth))
    # The route file defines the truck type and types exactly the truth's trucks.
    root = ET.parse(meso_twin.truth_dir / "routes" / "day0.rou.xml").getroot()
    (vtype,) = root.iter("vType")
    assert vtype.get("id") == TRUCK_TYPE and float(vtype.get("length")) == 12.0
    typed = {v.get("id") for v in root.iter("vehicle") if v.get("type") == TRUCK_TYPE}
    day0 = truth[truth["day"] == 0]
    assert typed == set(day0.loc[day0["vehicle_type"] == TRUCK_TYPE, "vehicle_id"])
    # Slower on the same path off-peak (speed factor 0.8 against the cars' 0.9).
    hour = truth["scheduled_depart_s"] // 3600
    off_peak = truth[truth["arrived"] & ~truth["rerouted"] & ((hour < 7) | (hour >= 19) | hour.between(10, 14))]
    by_path = off_peak.groupby(["path_id", "vehicle_type"])["travel_time_s"].median().unstack().dropna()
    assert (by_path[TRUCK_TYPE] / by_path[CAR_TYPE]).median() > 1.03


def test_floors_replay_the_truth_with_its_trucks_and_rerouting(meso_twin, truth, tmp_path):
    case = floor_case(meso_twin.truth_dir, observed_of_day(truth, 0, 60))
    assert case.parameters == TRUE_PARAMETERS and case.microscopic is False
    ((other_day, routes),) = typical_day_route_files(meso_twin.truth_dir, case, tmp_path).items()
    assert [t.get("id") for t in ET.parse(routes).getroot().iter("vType")] == [TRUCK_TYPE]
    # The typical-day floor's run, up to 10:00 (SUMO's rerouting costs the same each simulated second).
    sim = run_simulation(meso_twin.network_file, [routes], parameters=case.parameters, seed=case.seed,
                         end_s=36_000.0, timeout_s=900, microscopic=case.microscopic)
    assert sim.command[sim.command.index("--mesosim") + 1] == "true"
    # Trucks stay trucks: the other day's under their new ids, the reference day's probes as they were.
    simulated = sim.trips.set_index("vehicle_id")["vehicle_type"]
    day = truth[(truth["day"] == other_day) & (truth["scheduled_depart_s"] < 30_000)]
    other_trucks = "d" + str(other_day) + "_" + day.loc[(day["vehicle_type"] == TRUCK_TYPE) & ~day["is_probe"],
                                                      "vehicle_id"]
    assert len(other_trucks) > 0 and (simulated[other_trucks] == TRUCK_TYPE).all()
    probes = truth[(truth["day"] == case.day) & truth["is_probe"] & (truth["scheduled_depart_s"] < 30_000)]
    assert (simulated[probes["vehicle_id"]].to_numpy() == probes["vehicle_type"].to_numpy()).all()
    # Drivers reroute in the floor as in the truth.
    assert (sim.trips["reroute_count"] > 0).mean() > 0.02
    assert sim.trips.loc[sim.trips["depart_s"] < 30_000, "arrived"].mean() > 0.99


def test_microscopic_model_is_another_simulation(meso_twin, tmp_path):
    """One car alone: meso crosses free edges without loss, micro accelerates from standstill."""
    root = ET.parse(meso_twin.truth_dir / "routes" / "day0.rou.xml").getroot()
    first = next(v for v in root.iter("vehicle") if v.get("type") is None)
    route_file = tmp_path / "one.rou.xml"
    route_file.write_text(f'<routes><vehicle id="car" depart="0"><route edges="{first.find("route").get("edges")}"/>'
                          "</vehicle></routes>")
    meso = run_simulation(meso_twin.network_file, [route_file], seed=1, timeout_s=300)
    micro = run_simulation(meso_twin.network_file, [route_file], seed=1, timeout_s=300, microscopic=True)
    assert meso.trips["arrived"].all() and micro.trips["arrived"].all()
    assert meso.trips["time_loss_s"].iloc[0] == 0.0
    assert micro.trips["time_loss_s"].iloc[0] > 1.0
    assert micro.command[micro.command.index("--mesosim") + 1] == "false"


def test_a_microscopic_truth_is_built_and_its_floor_is_micro(tmp_path):
    spec = TwinSpec.small(trips_per_day=500.0, n_days=1, microscopic=True, truck_share=0.15, timeout_s=900.0,
                          true_parameters=dict(TRUE_PARAMETERS))
    result = build_twin(spec, tmp_path)
    meta = json.loads((result.truth_dir / "parameters.json").read_text())
    assert meta["truth"]["microscopic"] is True
    assert any("microscopic" in r for r in meta["truth"]["outside_model_class"])
    truth = pd.read_parquet(result.truth_dir / "trips.parquet")
    assert truth["arrived"].mean() > 0.99
    assert {CAR_TYPE, TRUCK_TYPE} == set(truth["vehicle_type"])
    case = floor_case(result.truth_dir, observed_of_day(truth, 0, 20))
    assert case.microscopic is True
