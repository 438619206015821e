"""The SUMO adapter, with real SUMO meso runs on the bundled Adlershof network."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from calibration._errors import SimulationError
from calibration.simulation import run_simulation, sumo_version

pytestmark = pytest.mark.sumo


def test_run_returns_one_row_per_vehicle_with_routes_and_summary(adlershof_file, route_file_factory):
    routes = route_file_factory(150)
    result = run_simulation(adlershof_file, [routes], seed=3)
    trips = result.trips
    assert len(trips) == 150 == result.summary["loaded"]
    assert result.summary["arrived"] == trips["arrived"].sum() > 140
    done = trips[trips["arrived"]]
    assert (done["arrival_s"] >= done["depart_s"]).all()
    assert (done["travel_time_s"] - (done["arrival_s"] - done["depart_s"])).abs().max() < 1e-6
    assert (done["edges"].map(len) == done["exit_times_s"].map(len)).all()
    # the last exit time is the arrival
    assert (done["exit_times_s"].map(lambda x: x[-1]) - done["arrival_s"]).abs().max() <= 1.0
    assert "--mesosim" in result.command
    assert sumo_version().startswith("Eclipse SUMO sumo 1.28")


def test_parameters_reach_sumo(adlershof_file, route_file_factory):
    routes = route_file_factory(150)
    slow = run_simulation(adlershof_file, [routes], parameters={"speed_factor": 0.7}, record_routes=False)
    fast = run_simulation(adlershof_file, [routes], parameters={"speed_factor": 1.3}, record_routes=False)
    assert slow.trips["travel_time_s"].mean() > 1.3 * fast.trips["travel_time_s"].mean()
    same = run_simulation(adlershof_file, [routes], parameters={"speed_factor": 0.7}, record_routes=False)
    assert same.trips["travel_time_s"].tolist() == slow.trips["travel_time_s"].tolist()


def test_sumo_error_is_reported_with_its_log(adlershof_file, tmp_path):
    bad = tmp_path / "bad.rou.xml"
    bad.write_text('<routes><vehicle id="x" depart="0"><route edges="no-such-edge"/></vehicle></routes>')
    with pytest.raises(SimulationError, match=r"(?s)SUMO exited with code 1.*no-such-edge.*--- command ---"):
        run_simulation(adlershof_file, [bad])


def test_hung_sumo_is_killed_at_its_timeout(adlershof_file, route_file_factory):
    routes = route_file_factory(3000, horizon_s=80_000)
    start = time.perf_counter()
    with pytest.raises(SimulationError, match="ran past its timeout of 0.5 s"):
        run_simulation(adlershof_file, [routes], timeout_s=0.5, extra_options=["--step-length", "0.1"])
    assert time.perf_counter() - start < 10


def test_killed_sumo_fails_only_its_run(adlershof_file, route_file_factory, tmp_path):
    """A SUMO killed from outside (OOM killer, a user) becomes a SimulationError; the next run works."""
    routes = route_file_factory(3000, horizon_s=80_000)

    def kill_sumo_soon():
        time.sleep(1.0)
        os.system("pkill -KILL -f 'trajcal-victim' >/dev/null 2>&1")

    threading.Thread(target=kill_sumo_soon, daemon=True).start()
    with pytest.raises(SimulationError, match=f"killed by signal {int(signal.SIGKILL)}"):
        run_simulation(adlershof_file, [routes], work_dir=tmp_path / "trajcal-victim",
                       extra_options=["--step-length", "0.1"])
    ok = run_simulation(adlershof_file, [route_file_factory(50, name="ok")])
    assert ok.summary["arrived"] > 40


def test_missing_input_is_named(adlershof_file, tmp_path):
    with pytest.raises(SimulationError, match="does not exist"):
        run_simulation(adlershof_file, [tmp_path / "nothing.rou.xml"])
