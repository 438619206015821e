"""SPSA's evaluations on a Dask cluster, with real SUMO.

One iteration's + and − SUMO runs go to two Dask worker processes through prefect-dask's
DaskTaskRunner, and a second run of the same iteration takes both from the cache, as on the
thread pool.
"""

from __future__ import annotations

import json
import time

import pandas as pd
import pytest

from calibration import io
from calibration.config import SimulationConfig, SupplyConfig
from calibration.simulation import run_simulation
from calibration.supply import observed_travel_times
from tasks.profiling import profiled

pytestmark = pytest.mark.sumo
distributed = pytest.importorskip("distributed")
pytest.importorskip("prefect_dask")


@pytest.fixture(scope="module")
def cluster():
    """A local Dask cluster on loopback: two worker processes, one thread each."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as local:
        yield local


@pytest.fixture()
def supply_case(adlershof_file, route_file_factory, tmp_path):
    """A demand and the observed travel times of 30 vehicles simulated with speed_factor 0.8."""
    routes = route_file_factory(400, seed=5, horizon_s=8 * 3600)
    truth = run_simulation(adlershof_file, [routes], parameters={"speed_factor": 0.8}, seed=11, record_routes=False)
    done = truth.trips[truth.trips["arrived"] & (truth.trips["depart_s"] >= 7 * 3600)]
    probes = done.sample(30, random_state=0)
    observed = observed_travel_times(pd.DataFrame({
        "vehicle_id": probes["vehicle_id"], "depart_s": probes["depart_s"], "arrival_s": probes["arrival_s"]}))
    return routes, io.write_table(tmp_path / "observed.parquet", observed)


def _evaluation_states(flow_run_id, timeout_s: float = 30.0) -> dict[str, str]:
    """Return task-run name → state name once the server has recorded every task run's final state.

    A Dask worker's task states reach the server as events, recorded after the flow may
    already have returned; reading at once can still show a finished run as ``Running``.
    """
    from prefect import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    deadline = time.monotonic() + timeout_s
    with get_client(sync_client=True) as api:
        while True:
            tasks = api.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))
            if all(t.state is not None and t.state.is_final() for t in tasks) or time.monotonic() > deadline:
                return {t.name: t.state.name for t in tasks}
            time.sleep(0.5)


def test_one_spsa_iteration_on_two_dask_workers_then_from_cache(prefect_harness, cluster, adlershof_file,
                                                                supply_case, tmp_path):
    from flows.supply import calibrate_supply
    from tasks.runners import evaluation_task_runner

    routes, observed = supply_case
    supply = calibrate_supply.with_options(
        task_runner=evaluation_task_runner("dask", dask_address=cluster.scheduler_address),
        result_storage=tmp_path / "cache")
    # one iteration's fan-out; the final candidates' re-runs are the supply flow test's
    config = SupplyConfig(parameters=["speed_factor"], max_iter=1, tol=0.0, c=0.15, gain_replications=1,
                          replications=1, verify_replications=0)
    for folder in ("first", "again"):  # a profile is written only into a folder that exists
        (tmp_path / folder).mkdir()
    client = distributed.Client(cluster.scheduler_address)
    try:
        with distributed.get_task_stream(client) as stream, profiled(tmp_path / "first"):
            state = supply(adlershof_file, [routes], observed, config, SimulationConfig(), seed=11,
                           return_state=True)
        first = state.result()
        ran_on = {record["worker"] for record in stream.data}
    finally:
        client.close()
    (iteration,) = first.history
    assert first.nfev == 2 and iteration.loss_plus[0] > 0 and iteration.loss_minus[0] > 0
    assert len(ran_on) == 2, f"both evaluations ran on one Dask worker: {stream.data}"
    states = _evaluation_states(state.state_details.flow_run_id)
    assert states == {"evaluate-k0-plus0": "Completed", "evaluate-k0-minus0": "Completed"}
    # The workers ran the evaluations' hooks where no profile listens; the flow's side records them.
    runs = {r["run"]: r for r in _profile_runs(tmp_path / "first") if r["stage"] == "evaluate_theta"}
    assert set(runs) == {"evaluate-k0-plus0", "evaluate-k0-minus0"}
    for run in runs.values():
        assert run["state"] == "Completed" and run["sumo_runs"] == 1 and run["sumo_cpu_s"] > 0
        assert 0 < run["sumo_wall_s"] <= run["wall_s"] and run["sumo_peak_rss_mb"] > 10

    with profiled(tmp_path / "again"):
        again = supply(adlershof_file, [routes], observed, config, SimulationConfig(), seed=11, return_state=True)
    cached = {r["run"]: r for r in _profile_runs(tmp_path / "again") if r["stage"] == "evaluate_theta"}
    assert {(r["state"], r["sumo_runs"]) for r in cached.values()} == {("Cached", 0)} and len(cached) == 2
    assert _evaluation_states(again.state_details.flow_run_id) == {
        "evaluate-k0-plus0": "Cached", "evaluate-k0-minus0": "Cached"}
    second = again.result()
    assert second.x.tolist() == first.x.tolist() and second.fun == first.fun


def _profile_runs(folder) -> list[dict]:
    return json.loads((folder / "profile.json").read_text())["runs"]


def test_threads_are_the_default_and_dask_needs_an_address():
    from prefect.task_runners import ThreadPoolTaskRunner

    from calibration._errors import ConfigError
    from tasks.runners import evaluation_task_runner

    runner = evaluation_task_runner(workers=3)
    assert isinstance(runner, ThreadPoolTaskRunner) and runner._max_workers == 3
    with pytest.raises(ConfigError, match="dask_address"):
        evaluation_task_runner("dask")
    with pytest.raises(ConfigError, match="unknown task_runner"):
        evaluation_task_runner("processes")  # type: ignore[arg-type]
