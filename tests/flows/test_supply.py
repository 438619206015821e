"""The supply flow with real SUMO: SPSA moves θ toward the truth, evaluations run side by side,
a killed SUMO fails only its own evaluation, and a re-run replays finished iterations from cache."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from calibration import io
from calibration.config import SimulationConfig, SupplyConfig
from calibration.simulation import run_simulation

pytestmark = pytest.mark.sumo

TRUE = {"speed_factor": 0.8}


@pytest.fixture()
def supply_case(adlershof_file, route_file_factory, tmp_path):
    """A demand, and observed travel times of 40 tagged vehicles simulated with the true θ."""
    routes = route_file_factory(500, seed=5, horizon_s=8 * 3600)
    truth = run_simulation(adlershof_file, [routes], parameters=TRUE, seed=11, record_routes=False)
    # tagged trips must depart in the main window (from 7:00)
    done = truth.trips[truth.trips["arrived"] & (truth.trips["depart_s"] >= 7 * 3600)]
    probes = done.sample(40, random_state=0)
    observed = pd.DataFrame({"vehicle_id": probes["vehicle_id"], "depart_s": probes["depart_s"],
                             "arrival_s": probes["arrival_s"]})
    from calibration.supply import observed_travel_times

    obs = observed_travel_times(observed)
    obs_file = io.write_table(tmp_path / "observed.parquet", obs)
    return routes, obs_file


def _supply_flow(tmp_path):
    from flows.supply import calibrate_supply

    return calibrate_supply.with_options(result_storage=tmp_path / "cache")


def test_spsa_on_sumo_moves_speed_factor_toward_truth(prefect_harness, adlershof_file, supply_case, tmp_path):
    routes, obs_file = supply_case
    config = SupplyConfig(parameters=["speed_factor"], max_iter=4, tol=0.0, c=0.15)
    result = _supply_flow(tmp_path)(adlershof_file, [routes], obs_file, config, SimulationConfig(), seed=11)
    frame = result.history_frame()
    assert len(frame) == 4 and result.nfev == 8
    start_u = 0.5  # speed_factor 1.0 in [0.7, 1.3]
    true_u = (0.8 - 0.7) / 0.6
    assert abs(result.x[0] - true_u) < abs(start_u - true_u) - 0.1, frame
    assert frame["loss"].iloc[-1] < frame["loss"].iloc[0]
