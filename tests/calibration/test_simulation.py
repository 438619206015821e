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


def test_gridlocked_run_stops_at_max_teleports_and_lost_trips_are_charged_the_penalty(adlershof_file,
                                                                                      route_file_factory):
    import numpy as np
    import pandas as pd

    from calibration.supply import UNFINISHED_PENALTY_S, travel_time_loss

    # 3,000 vehicles in 10 minutes, teleported after 10 s of waiting: a jam within minutes
    routes = route_file_factory(3000, horizon_s=600.0, name="jam")
    heavy = {"meso_tls_penalty": 2.0, "min_gap": 5.0}
    free = run_simulation(adlershof_file, [routes], parameters=heavy, time_to_teleport_s=10.0,
                          record_routes=False, log_teleports=True)
    assert free.summary["teleports"] > 20 and free.summary["gridlocked"] == 0.0
    # each teleport read from SUMO's log: who, when (a time within the run), why
    assert len(free.teleports) == free.summary["teleports"]
    assert set(free.teleports["vehicle_id"]) <= set(free.trips["vehicle_id"])
    assert free.teleports["time_s"].between(0, free.trips["arrival_s"].max()).all()
    assert free.teleports["reason"].str.contains("waited too long").all()
    stopped = run_simulation(adlershof_file, [routes], parameters=heavy, time_to_teleport_s=10.0,
                             max_teleports=20, record_routes=False)
    assert stopped.summary["gridlocked"] == 1.0
    assert stopped.trips["arrived"].sum() < free.trips["arrived"].sum()
    assert stopped.trips["depart_s"].max() < free.trips["depart_s"].max()

    # every tagged trip that did not arrive in the stopped run costs the flat penalty
    tagged = free.trips[free.trips["arrived"]].sample(200, random_state=0)
    observed = pd.DataFrame({"vehicle_id": tagged["vehicle_id"], "depart_s": tagged["depart_s"],
                             "observed_s": tagged["travel_time_s"]})
    loss = travel_time_loss(stopped, observed, window_s=(0.0, 1e6))
    arrived = stopped.trips.set_index("vehicle_id")["travel_time_s"].reindex(observed["vehicle_id"])
    lost = arrived.isna().to_numpy()
    assert lost.any() and loss.n_missing + loss.n_unfinished == lost.sum()
    errors = np.where(lost, UNFINISHED_PENALTY_S, arrived.to_numpy() - observed["observed_s"].to_numpy())
    assert loss.mse_s2 == pytest.approx(np.mean(errors**2))


def test_a_gridlocked_scenario_stops_at_max_teleports_and_counts_its_lost_trips(adlershof, adlershof_file,
                                                                                  route_file_factory):
    import pandas as pd

    from calibration.baselines import simulate_and_evaluate
    from calibration.scenario import read_route_vehicles

    routes = route_file_factory(3000, horizon_s=600.0, name="jam")
    vehicles = read_route_vehicles(routes)
    tagged = vehicles.iloc[::10]
    observed = pd.DataFrame({"vehicle_id": tagged["vehicle_id"], "depart_s": tagged["depart_s"], "observed_s": 60.0})
    counts = pd.DataFrame({"edge_id": pd.Series(dtype=str), "begin_s": pd.Series(dtype=float),
                           "end_s": pd.Series(dtype=float), "count": pd.Series(dtype=float)})
    intervals = [(0.0, 1.0), (1.0, 600.0), (600.0, 601.0)]
    fit, sim = simulate_and_evaluate(
        adlershof_file, routes, {"meso_tls_penalty": 2.0, "min_gap": 5.0}, observed=observed, counts=counts,
        vehicles=vehicles, intervals_s=intervals,
        edge_length_m=adlershof.edges["length_m"], time_to_teleport_s=10.0, max_teleports=20,
        access_edges=adlershof.edges[["length_m", "speed_limit_mps"]])
    assert sim.summary["gridlocked"] == 1.0
    assert sim.summary["teleports"] > 20
    # the vehicles SUMO had not yet loaded or brought home are not completed, and the fit says so
    assert fit.throughput < 0.9
    assert fit.n_compared < fit.n_tagged
    # where its vehicles waited to get on: every arrived vehicle counted once, its wait from the
    # scheduled departure at least its insertion delay less its first edge's time at the limit
    waits = fit.access_waits
    arrived = sim.trips[sim.trips["exit_times_s"].map(lambda x: isinstance(x, list) and len(x) > 0)]
    assert waits["vehicles"].sum() == len(arrived)
    first = arrived["edges"].str[0]
    scheduled_s = arrived["depart_s"] - arrived["depart_delay_s"]
    for row in waits.itertuples():
        begin_s, end_s = intervals[row.interval]
        from_edge = arrived[(first == row.edge_id) & (scheduled_s >= begin_s) & (scheduled_s < end_s)]
        free_flow_s = adlershof.edges.loc[row.edge_id, "length_m"] / adlershof.edges.loc[row.edge_id,
                                                                                         "speed_limit_mps"]
        assert row.vehicles == len(from_edge)
        assert row.mean_wait_s >= from_edge["depart_delay_s"].mean() - free_flow_s - 1e-9
    assert waits["mean_wait_s"].max() > 0 and waits["wait_h"].is_monotonic_decreasing
    # how long they took on each edge: every interior traversal of an arrived vehicle, by the
    # interval it entered the edge, read from SUMO's own exit times
    entered = [(edge, exits[k - 1], exits[k] - exits[k - 1])
               for route, exits in zip(arrived["edges"], arrived["exit_times_s"], strict=True)
               for k, edge in enumerate(route) if 1 <= k <= len(route) - 2 and exits[k - 1] < intervals[-1][1]]
    direct = pd.DataFrame(entered, columns=["edge_id", "entry_s", "time_s"])
    times = fit.edge_times
    assert times["vehicles"].sum() == len(direct) > 0
    busiest = times.sort_values("vehicles", ascending=False).iloc[0]
    begin_s, end_s = intervals[busiest["interval"]]
    on = direct[(direct["edge_id"] == busiest["edge_id"]) & (direct["entry_s"] >= begin_s)
                & (direct["entry_s"] < end_s)]
    assert busiest["vehicles"] == len(on) and busiest["mean_time_s"] == pytest.approx(on["time_s"].mean())
