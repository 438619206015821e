"""Cache keys follow file contents and code version, across separate flow runs."""

from __future__ import annotations

import asyncio
import shutil
import time
from pathlib import Path

import pytest
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

from calibration import io
from calibration.config import RunConfig
from tasks.caching import code_version, file_digest, stable_value


def test_paths_are_keyed_by_content_not_name(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("same")
    b.write_text("same")
    assert stable_value(a) == stable_value(b)
    assert stable_value({"x": [a]}) == stable_value({"x": [b]})
    b.write_text("changed")
    assert stable_value(a) != stable_value(b)
    assert file_digest(tmp_path) != ""
    assert len(code_version()) == 64


def test_config_paths_inside_models_are_keyed_by_content(tmp_path):
    (tmp_path / "t.parquet").write_text("one")
    config = RunConfig(trips=tmp_path / "t.parquet", counts=tmp_path / "c", network=tmp_path / "n")
    before = stable_value(config)
    (tmp_path / "t.parquet").write_text("two")
    assert stable_value(config) != before


def _task_states(parent_flow_run_id, timeout_s: float = 30.0) -> dict[str, str]:
    """Return task name → state name of every task run in the flow run and its subflows.

    Task-run states reach the API through Prefect's event pipeline, a moment after the
    flow returns: poll until every task run has one.
    """

    async def read():
        async with get_client() as client:
            subflows = await client.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[parent_flow_run_id])))
            ids = [parent_flow_run_id] + [f.id for f in subflows]
            states = {}
            for flow_run_id in ids:
                for tr in await client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": [flow_run_id]})):
                    states[tr.name.rsplit("-", 1)[0]] = tr.state.name if tr.state else None
            return states

    deadline = time.monotonic() + timeout_s
    while True:
        states = asyncio.run(read())
        settled = states and all(s in ("Completed", "Cached", "Failed") for s in states.values())
        if settled or time.monotonic() > deadline:
            return states
        time.sleep(0.5)


@pytest.mark.sumo
def test_unchanged_inputs_hit_the_cache_changed_file_misses(
        prefect_harness, tmp_path, adlershof_file, trips_frame, counts_frame):
    from flows.calibrate import calibrate

    inputs = tmp_path / "input"
    shutil.copy(adlershof_file, tmp_path / "net.net.xml")
    io.write_trips(inputs / "trips.parquet", trips_frame)
    io.write_counts(inputs / "counts.parquet", counts_frame)
    config = RunConfig(trips=inputs / "trips.parquet", counts=inputs / "counts.parquet",
                       network=tmp_path / "net.net.xml", output_dir=tmp_path / "run1",
                       result_storage=tmp_path / "cache")

    first = calibrate(config, return_state=True)
    assert first.is_completed()
    states1 = _task_states(first.state_details.flow_run_id)
    assert states1["load_trips"] == "Completed"

    # A second, separate run with another output folder and the same inputs: every cached step hits.
    second = calibrate(config.model_copy(update={"output_dir": tmp_path / "run2"}), return_state=True)
    states2 = _task_states(second.state_details.flow_run_id)
    for name in ("build_network", "load_network", "load_trips", "load_counts"):
        assert states2[name] == "Cached", (name, states2)
    assert (tmp_path / "run2" / "network" / "network.net.xml").exists()

    # The same path with new contents must miss; untouched inputs still hit.
    io.write_trips(inputs / "trips.parquet", trips_frame.iloc[:20])
    third = calibrate(config.model_copy(update={"output_dir": tmp_path / "run3"}), return_state=True)
    states3 = _task_states(third.state_details.flow_run_id)
    assert states3["load_trips"] == "Completed"
    assert states3["build_network"] == "Cached"
    assert third.result()["trips"]["observed"] == 20


def test_upstream_results_are_keyed_by_value():
    import dataclasses

    import numpy as np
    import pandas as pd
    from scipy import sparse

    @dataclasses.dataclass(frozen=True)
    class Result:
        table: pd.DataFrame
        matrix: object

    def make():
        table = pd.DataFrame({"trip_id": ["a", "b"], "edges": [["e1", "e2"], ["e3"]], "x": [1.0, 2.0]})
        return Result(table, sparse.csr_matrix(np.eye(2)))

    assert stable_value(make()) == stable_value(make())
    changed = make()
    changed.table.loc[1, "edges"] = ["e3", "e4"]
    assert stable_value(changed) != stable_value(make())
