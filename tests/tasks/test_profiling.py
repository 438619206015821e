"""profile.json of a real little run: every task run named, its SUMO run charged to it."""

from __future__ import annotations

import json

import pytest
from prefect import flow, task

from calibration.simulation import run_simulation
from tasks.caching import CONTENT_INPUTS
from tasks.profiling import PROFILE_FILE, profiled

pytestmark = pytest.mark.sumo


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def _simulate(net_file, route_file) -> float:
    return run_simulation(net_file, [route_file], record_routes=False).summary["arrived"]


@task
def _add(a: float, b: float) -> float:
    return a + b


def test_profile_names_every_task_run_with_positive_figures(prefect_harness, adlershof_file, route_file_factory,
                                                             tmp_path, monkeypatch):
    import tasks.profiling as profiling_tasks

    # the two test tasks stand in for the tasks package's
    monkeypatch.setattr(profiling_tasks, "trajcal_tasks", lambda: [_simulate, _add])
    routes = route_file_factory(300)

    @flow(result_storage=tmp_path / "cache")
    def little_run(out):
        with profiled(out):
            futures = [_simulate.submit(adlershof_file, routes), _simulate.submit(adlershof_file, routes)]
            return _add(*[f.result() for f in futures])

    out = tmp_path / "run"
    out.mkdir()
    assert little_run(out) > 0
    profile = json.loads((out / PROFILE_FILE).read_text())
    assert set(profile["stages"]) == {"_simulate", "_add"}
    assert profile["stages"]["_simulate"]["runs"] == 2 and profile["stages"]["_add"]["runs"] == 1
    for run in profile["runs"]:
        assert run["wall_s"] > 0 and run["peak_rss_mb"] > 0 and run["begin_s"] >= 0, run
    simulated = [r for r in profile["runs"] if r["stage"] == "_simulate"]
    # the same inputs: one of the two may find the other's result in the cache, or both run
    assert sum(r["sumo_runs"] for r in simulated) >= 1 and profile["sumo_runs_outside_tasks"] == 0
    assert all(r["sumo_peak_rss_mb"] > 20 and r["sumo_cpu_s"] > 0 for r in simulated if r["sumo_runs"])
    assert profile["wall_s"] > 0 and profile["peak_rss_mb"] > 0 and profile["sumo_peak_rss_mb"] > 20
    assert "| _simulate | 2 |" in (out / "profile.md").read_text()
    # the hooks are gone after the block, and a run that makes no folder gets no profile
    assert not _simulate.on_completion_hooks and not _add.on_failure_hooks


def test_no_profile_without_the_run_folder(prefect_harness, tmp_path, monkeypatch):
    import tasks.profiling as profiling_tasks

    monkeypatch.setattr(profiling_tasks, "trajcal_tasks", lambda: [_add])

    @flow
    def refused(out):
        with profiled(out):
            return _add(1.0, 2.0)

    assert refused(tmp_path / "never-made") == 3.0
    assert not (tmp_path / "never-made").exists()
