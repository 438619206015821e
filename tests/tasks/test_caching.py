"""Cache keys follow file contents and code version, across separate flow runs."""

from __future__ import annotations

import asyncio
import time

import pandas as pd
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


def _task_states(parent_flow_run_id, expect: int = 1, timeout_s: float = 30.0) -> dict[str, str]:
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
        settled = len(states) >= expect and all(s in ("Completed", "Cached", "Failed") for s in states.values())
        if settled or time.monotonic() > deadline:
            return states
        time.sleep(0.5)


@pytest.mark.sumo
def test_unchanged_inputs_hit_the_cache_changed_file_misses(prefect_harness, tmp_path, small_twin_config):
    """Three separate flow runs on the small twin: fresh, unchanged (all cached), one file changed."""
    from flows.demand import estimate_demand

    inputs = tmp_path / "input"
    trips = pd.read_parquet(small_twin_config.trips)
    io.write_trips(inputs / "trips.parquet", trips)
    config = small_twin_config.model_copy(update={"trips": inputs / "trips.parquet",
                                                   "output_dir": tmp_path / "run1"})
    flow = estimate_demand.with_options(result_storage=tmp_path / "cache")

    first = flow(config, return_state=True)
    assert first.is_completed()
    states1 = _task_states(first.state_details.flow_run_id, expect=16)
    assert states1["load_trips"] == "Completed" and states1["build_path_set"] == "Completed"

    # A second, separate run with another output folder and the same inputs: every cached step hits,
    # and the uncached writers still fill the new folder.
    second = flow(config.model_copy(update={"output_dir": tmp_path / "run2"}), return_state=True)
    states2 = _task_states(second.state_details.flow_run_id, expect=len(states1))
    cached = [name for name, state in states2.items() if state == "Cached"]
    computed = sorted(name for name, state in states2.items() if state != "Cached")
    assert computed == sorted(n for n in states2 if n.startswith("write_")), states2
    assert {"build_network", "load_trips", "clean_trips", "fit_zones", "build_path_set",
            "build_interval_systems", "build_demand"} <= set(cached)
    assert (tmp_path / "run2" / "demand" / "demand.rou.xml").exists()

    # The same path with new contents must miss from there on; untouched inputs still hit.
    io.write_trips(inputs / "trips.parquet", trips.iloc[: len(trips) - 40])
    third = flow(config.model_copy(update={"output_dir": tmp_path / "run3"}), return_state=True)
    states3 = _task_states(third.state_details.flow_run_id, expect=len(states1))
    assert states3["load_trips"] == "Completed" and states3["build_path_set"] == "Completed"
    assert states3["build_network"] == "Cached" and states3["load_counts"] == "Cached"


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


def test_string_and_date_columns_are_keyed_by_value_however_stored():
    import datetime as dt

    import pyarrow as pa

    ids = pd.Series(["d0_v1", "d0_v2", None, "d1_v10"], dtype="string[pyarrow]")
    chunked = pd.Series(pd.arrays.ArrowStringArray(pa.chunked_array([["x", "d0_v1"], ["d0_v2", None, "d1_v10"]])))
    assert stable_value(ids) == stable_value(ids.copy())
    assert stable_value(chunked.iloc[1:].reset_index(drop=True)) == stable_value(ids)  # sliced, two chunks
    assert stable_value(ids.fillna("")) != stable_value(ids)  # a missing id is not an empty one
    assert stable_value(ids.str.replace("v10", "v11")) != stable_value(ids)
    assert stable_value(pd.Series(["ab", "c"], dtype="string[pyarrow]")) != stable_value(
        pd.Series(["a", "bc"], dtype="string[pyarrow]"))  # same bytes, other boundaries

    days = pd.Series([dt.date(2024, 3, 4), dt.date(2024, 3, 5)], dtype=object)
    assert stable_value(days) == stable_value(days.copy())
    assert stable_value(days) != stable_value(pd.Series([dt.date(2024, 3, 4), dt.date(2024, 3, 6)], dtype=object))


def test_compact_results_round_trip_trip_tables_exactly(tmp_path, trips_frame):
    """Results holding Arrow-backed trip tables persist smaller and come back equal, dtypes and all."""
    from prefect.results import ResultRecord, ResultRecordMetadata
    from prefect.serializers import PickleSerializer

    from calibration.cleaning import CleaningResult
    from tasks.caching import COMPACT_PICKLE

    trips = io.read_trips(io.write_trips(tmp_path / "trips.parquet", pd.concat([trips_frame] * 20).assign(
        trip_id=[f"t{i}" for i in range(20 * len(trips_frame))])))
    result = CleaningResult(trips=trips.iloc[3:], dropped=pd.DataFrame({"trip_id": ["t0"], "reason": ["too_slow"],
                                                                        "detail": ["x"]}))

    def record(serializer):
        return ResultRecord(result=result, metadata=ResultRecordMetadata(serializer=serializer, storage_key="k"))

    blob = record(COMPACT_PICKLE).serialize()
    back = ResultRecord.deserialize(blob).result
    pd.testing.assert_frame_equal(back.trips, result.trips)
    pd.testing.assert_frame_equal(back.dropped, result.dropped)
    assert isinstance(back.trips["edges"].dtype, pd.ArrowDtype)
    assert len(blob) < len(record(PickleSerializer()).serialize())


def test_object_columns_of_string_lists_are_keyed_by_value():
    import numpy as np

    lists = pd.Series([["e1", "e2"], [], ["e3"]], dtype=object)
    arrays = pd.Series([np.array(v, dtype=object) for v in lists], dtype=object)
    assert stable_value(lists) == stable_value(arrays)  # a demand's edges, as built or as read back
    assert stable_value(pd.Series([["ab", "c"], []], dtype=object)) != stable_value(
        pd.Series([["a", "bc"], []], dtype=object))  # same characters, other boundaries
    assert stable_value(pd.Series([[], ["e1"]], dtype=object)) != stable_value(pd.Series([["e1"], []], dtype=object))
    changed = lists.copy()
    changed.iloc[2] = ["e3", "e4"]
    assert stable_value(changed) != stable_value(lists)
    numbers = pd.Series([[1.0, 2.0], [3.0]], dtype=object)  # exit times: the general path
    assert stable_value(numbers) != stable_value(pd.Series([[1.0], [2.0, 3.0]], dtype=object))
