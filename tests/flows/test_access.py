"""The access correction with real SUMO: a queue the probes did not see is thinned, its runs cached."""

from __future__ import annotations

import random

import pandas as pd
import pytest

from calibration import io
from calibration.access_waits import model_access_waits
from calibration.config import AccessDemandConfig, SimulationConfig
from calibration.demand import Demand, write_route_file
from calibration.simulation import run_simulation

pytestmark = pytest.mark.sumo

INTERVALS = [(0.0, 1.0), (1.0, 1800.0), (1800.0, 1801.0)]
SLOW = {"meso_tauff": 2.5, "meso_taufj": 2.5, "meso_taujf": 3.5, "meso_taujj": 3.0}  # the longest headways


def _walk(network, rng: random.Random, start: str, length: int) -> list[str]:
    route = [start]
    while len(route) < length:
        nxt = sorted(e for e in network.successors.get(route[-1], ()) if e not in route)
        if not nxt:
            break
        route.append(rng.choice(nxt))
    return route


@pytest.fixture()
def queued_case(adlershof, adlershof_file, tmp_path):
    """1,100 vehicles in half an hour, 800 of them from one access edge at long headways: it queues to get on."""
    from tasks.evaluation import ScenarioCase

    rng = random.Random(4)
    drivable = [e for e in adlershof.edges.index if len(adlershof.successors.get(e, ())) >= 2]
    access = next(e for e in drivable if len(_walk(adlershof, rng, e, 8)) == 8)
    starts = [access] * 800 + [rng.choice(drivable) for _ in range(300)]
    rows = [{"vehicle_id": f"v{i}", "depart_s": rng.uniform(1.0, 1800.0), "edges": _walk(adlershof, rng, s, 8),
             "is_probe": False, "trip_id": None} for i, s in enumerate(starts)]
    vehicles = pd.DataFrame(rows).sort_values("depart_s", kind="stable").reset_index(drop=True)
    vehicles.loc[vehicles.index[::30], "is_probe"] = True
    vehicles["trip_id"] = vehicles["vehicle_id"].where(vehicles["is_probe"])
    routes = write_route_file(Demand(vehicles), tmp_path / "demand.rou.xml")
    vehicles_file = io.write_table(tmp_path / "vehicles.parquet", vehicles)
    tagged = vehicles[vehicles["is_probe"]]
    observed = io.write_table(tmp_path / "observed.parquet", pd.DataFrame(
        {"vehicle_id": tagged["vehicle_id"], "depart_s": tagged["depart_s"], "observed_s": 120.0}))
    case = ScenarioCase(adlershof_file, routes, vehicles_file, SLOW, observed, seed=3)
    return case, vehicles, access


def test_a_queue_the_probes_did_not_see_is_thinned_within_their_sampling_error(
        prefect_harness, adlershof, adlershof_file, queued_case, tmp_path):
    from prefect import flow

    from flows.access import correct_access
    from tasks.caching import results_in, storage_from_setting

    case, vehicles, access = queued_case
    edges = adlershof.edges[["length_m", "speed_limit_mps"]]
    before = model_access_waits(run_simulation(adlershof_file, [case.route_file], parameters=SLOW, seed=3,
                                               record_routes=True).trips,
                                edges, INTERVALS).set_index(["edge_id", "interval"])
    assert before.loc[(access, 1), "mean_wait_s"] > 120.0  # the model queues there
    # the probes (100 departures there, on 10 days) waited 10 s: the model's departures there go down,
    # by up to 2 × 10 %
    probes = pd.DataFrame({"edge_id": [access], "interval": [1], "begin_s": [1.0], "end_s": [1800.0],
                           "probes": [100], "days": [10], "days_over": [0], "mean_wait_s": [10.0],
                           "p90_wait_s": [20.0], "probe_wait_h": [0.3]})
    counts = pd.DataFrame({"edge_id": pd.Series(dtype=str), "begin_s": pd.Series(dtype=float),
                           "end_s": pd.Series(dtype=float), "count": pd.Series(dtype=float)})
    simulation = SimulationConfig(workers=2)
    out = tmp_path / "run" / "demand" / "access"

    @flow
    def correction_then_evaluation():
        from calibration.simulation import sumo_version
        from tasks.evaluation import simulate_scenario

        with results_in(storage_from_setting(tmp_path / "cache", None)):
            corrected, correction = correct_access(case, vehicles, None, probes, None, edges, counts, INTERVALS,
                                                   simulation, AccessDemandConfig(), out)
            # the evaluation's run of the calibrated model
            future = simulate_scenario.submit("Calibrated", corrected, counts, INTERVALS, simulation,
                                              sumo_version(), edges)
            future.wait()
            return corrected, correction, future.state

    corrected, correction, state = correction_then_evaluation()
    (gap,) = correction.gaps.itertuples()
    assert (gap.edge_id, gap.direction) == (access, -1) and gap.strength in (1.0, 2.0)
    at_access = vehicles["edges"].str[0].eq(access) & ~vehicles["is_probe"]
    assert gap.moved == -round(gap.strength * 0.1 * at_access.sum())
    assert getattr(gap, f"wait_s_{gap.strength:g}") < gap.wait_s_0  # fewer departures, a shorter queue
    written = pd.read_parquet(corrected.vehicles_file)
    assert len(written) == len(vehicles) + gap.moved and written["is_probe"].sum() == vehicles["is_probe"].sum()
    assert corrected.route_file == out / "demand.rou.xml" and corrected.route_file.exists()
    table = pd.read_csv(out / "access_correction.csv")
    assert table["edge_id"].tolist() == [access] and table["interval"].tolist() == ["00:00-00:30"]
    # the evaluation's run of the chosen demand at the run's seed is the correction's own, from the cache
    assert state.name == "Cached", state
    assert state.result().access_waits.set_index(["edge_id", "interval"]).loc[(access, 1), "mean_wait_s"] < (
        gap.wait_s_0)
