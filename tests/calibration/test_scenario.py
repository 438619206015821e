"""The scenario folder, with real SUMO: plain ``sumo -c`` reproduces the adapter's run and its fit."""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError, SimulationError
from calibration.demand import Demand, write_route_file
from calibration.evaluation import evaluate_scenario
from calibration.scenario import CONFIG_NAME, read_route_vehicles, run_scenario, write_scenario
from calibration.simulation import run_simulation

pytestmark = pytest.mark.sumo

# Options and vType attributes, and rerouting, so that the random stream matters too.
PARAMETERS = {"meso_tauff": 1.4, "meso_taujj": 1.8, "meso_tls_penalty": 0.8, "speed_factor": 0.9,
              "min_gap": 3.0, "rerouting_probability": 0.5, "rerouting_period": 120.0}
INTERVALS = [(0.0, 600.0), (600.0, 2400.0), (2400.0, 3600.0)]
SEED = 5


@pytest.fixture()
def case(adlershof, route_file_factory, tmp_path):
    """A 600-vehicle demand, a TAZ file, counts on two busy edges, and 'observed' times of 60 vehicles."""
    routes = route_file_factory(600, seed=4, horizon_s=3000)
    taz = tmp_path / "zones.taz.xml"
    edges = sorted(adlershof.edges.index)
    taz.write_text("<additional>\n" + "".join(
        f'    <taz id="{k}" edges="{" ".join(edges[k::3])}"/>\n' for k in range(3)) + "</additional>\n")
    vehicles = read_route_vehicles(routes)
    rng = np.random.default_rng(0)
    tagged = vehicles[vehicles["depart_s"].between(600, 2400)].sample(60, random_state=1)
    observed = pd.DataFrame({"vehicle_id": tagged["vehicle_id"], "depart_s": tagged["depart_s"],
                             "observed_s": rng.uniform(40, 200, len(tagged))})
    busy = pd.Series([e for route in vehicles["edges"] for e in route]).value_counts().index[:2]
    counts = pd.DataFrame({"edge_id": list(busy) * 2, "begin_s": [0.0, 0.0, 1800.0, 1800.0],
                           "end_s": [1800.0, 1800.0, 3600.0, 3600.0], "count": [30.0, 20.0, 25.0, 15.0]})
    return {"routes": routes, "taz": taz, "vehicles": vehicles, "observed": observed, "counts": counts,
            "lengths": adlershof.edges["length_m"]}


def _fit(sim, case):
    return evaluate_scenario(sim, case["observed"], case["counts"], case["vehicles"], INTERVALS,
                             edge_length_m=case["lengths"])


def test_plain_sumo_on_the_folder_reproduces_the_adapters_fit(adlershof_file, case, tmp_path):
    adapter = run_simulation(adlershof_file, [case["routes"]], parameters=PARAMETERS, seed=SEED,
                             additional_files=[case["taz"]])
    config = write_scenario(tmp_path / "scenario", adlershof_file, case["routes"], PARAMETERS,
                            taz_file=case["taz"], seed=SEED)
    rerun = run_scenario(config)

    assert rerun.command[-2:] == ["-c", str(config)]
    merged = adapter.trips.merge(rerun.trips, on="vehicle_id", suffixes=("_adapter", "_folder"))
    assert len(merged) == len(adapter.trips) == len(rerun.trips) == 600
    assert np.array_equal(merged["travel_time_s_adapter"].to_numpy(), merged["travel_time_s_folder"].to_numpy(),
                          equal_nan=True)
    assert (merged["edges_adapter"] == merged["edges_folder"]).all()  # rerouted alike

    expected, got = _fit(adapter, case), _fit(rerun, case)
    assert got.throughput == expected.throughput
    assert got.mse_s2 == expected.mse_s2 and np.isfinite(got.mse_s2)
    assert got.loss_s2 == expected.loss_s2
    assert got.geh_share_below_5 == expected.geh_share_below_5
    assert got.counts["simulated"].tolist() == expected.counts["simulated"].tolist()
    assert got.counts["simulated"].sum() > 0
    # the parameters were applied: vType attributes in the folder's additional file
    vtype = ET.parse(tmp_path / "scenario" / "vtype.add.xml").getroot().find("vType")
    assert vtype.get("speedFactor") == "0.9" and vtype.get("minGap") == "3"


def test_the_folder_is_self_contained_and_can_be_moved(adlershof_file, case, tmp_path):
    config = write_scenario(tmp_path / "scenario", adlershof_file, case["routes"], PARAMETERS,
                            taz_file=case["taz"], seed=SEED, end_s=1200)
    root = ET.parse(config).getroot()
    values = {elem.tag: elem.get("value") for elem in root.iter() if elem.get("value") is not None}
    assert values["mesosim"] == "true" and values["seed"] == str(SEED) and values["end"] == "1200"
    assert values["meso-tauff"] == "1.4" and values["device.rerouting.probability"] == "0.5"
    for key in ("net-file", "route-files", "additional-files", "tripinfo-output", "statistic-output"):
        for name in values[key].split(","):
            assert not name.startswith("/") and "/" not in name, (key, name)
    assert values["additional-files"] == "vtype.add.xml,zones.taz.xml"
    for name in ("network.net.xml", "demand.rou.xml", "vtype.add.xml", "zones.taz.xml"):
        assert (tmp_path / "scenario" / name).exists()
    assert not list((tmp_path / "scenario").glob(".*"))  # no temporary files left

    moved = shutil.move(tmp_path / "scenario", tmp_path / "elsewhere")
    result = run_scenario(moved / CONFIG_NAME)
    assert (moved / "tripinfo.xml").exists() and result.summary["loaded"] > 0
    assert result.trips["depart_s"].max() <= 1200


def test_missing_input_is_named(adlershof_file, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        write_scenario(tmp_path / "s", adlershof_file, tmp_path / "nothing.rou.xml", {})


def test_route_vehicles_read_from_both_route_forms(case, tmp_path):
    inline = read_route_vehicles(case["routes"])  # <vehicle><route edges=.../></vehicle>
    demand = Demand(vehicles=inline.assign(is_probe=False, trip_id=None))
    shared = read_route_vehicles(write_route_file(demand, tmp_path / "shared.rou.xml"))  # route="r0"
    assert shared["vehicle_id"].tolist() == inline["vehicle_id"].tolist()
    assert shared["edges"].tolist() == inline["edges"].tolist()
    assert np.allclose(shared["depart_s"], inline["depart_s"], atol=0.01)


def test_a_broken_folder_fails_with_sumos_log(adlershof_file, case, tmp_path):
    config = write_scenario(tmp_path / "scenario", adlershof_file, case["routes"], {}, seed=SEED)
    (tmp_path / "scenario" / "demand.rou.xml").write_text(
        '<routes><vehicle id="x" depart="0"><route edges="no-such-edge"/></vehicle></routes>')
    with pytest.raises(SimulationError, match=r"(?s)exited with code 1.*no-such-edge"):
        run_scenario(config)
