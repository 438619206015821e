"""Run states a stopped or crashed attempt leaves behind, closed so that no stage shows "Running" forever.

A flow-run process killed mid-run (``make stop``, a machine going down) cannot report
its task runs' end: they stay ``Running`` on the server. A retry creates new task runs,
so the old ones would stay beside them for good. These helpers move them to a final
state with a message saying why.
"""

from __future__ import annotations

import datetime as dt
from uuid import UUID

from prefect import get_client, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.client.schemas.filters import (
    FlowRunFilter,
    FlowRunFilterId,
    FlowRunFilterParentFlowRunId,
    TaskRunFilter,
    TaskRunFilterState,
    TaskRunFilterStateType,
)
from prefect.client.schemas.objects import State, StateType, TaskRun
from prefect.runtime import flow_run

PAGE = 200  # the API's largest page
# States a run that nobody is running any more can be left in.
UNFINISHED = {StateType.RUNNING, StateType.PENDING, StateType.SCHEDULED, StateType.PAUSED, StateType.CANCELLING}


def close_unfinished(flow_run_id: UUID, *, state_type: StateType, message: str,
                     before: dt.datetime | None = None) -> list[str]:
    """Set the unfinished task runs and child flow runs of a flow run, at any depth, to ``state_type``.

    ``before``: only runs created before this moment (the current attempt's own runs are
    left alone). Returns the names of the runs closed.
    """
    closed: list[str] = []
    with get_client(sync_client=True) as client:
        ids, frontier = [flow_run_id], [flow_run_id]
        while frontier:
            children = [c for c in client.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
                if before is None or (c.created is not None and c.created < before)]
            for child in children:
                if child.state is not None and child.state.type in UNFINISHED:
                    client.set_flow_run_state(child.id, State(type=state_type, message=message), force=True)
                    closed.append(child.name)
            frontier = [c.id for c in children]
            ids += frontier
        unfinished: list[TaskRun] = []
        page: list[TaskRun] | None = None
        while page is None or len(page) == PAGE:
            page = client.read_task_runs(
                flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)),
                task_run_filter=TaskRunFilter(state=TaskRunFilterState(type=TaskRunFilterStateType(
                    any_=sorted(UNFINISHED)))), limit=PAGE, offset=len(unfinished))
            unfinished += page
        for task_run in unfinished:
            if before is None or (task_run.created is not None and task_run.created < before):
                client.set_task_run_state(task_run.id, State(type=state_type, message=message), force=True)
                closed.append(task_run.name)
    return closed


@task(cache_policy=NO_CACHE)
def close_earlier_attempts() -> list[str]:
    """Mark what an earlier, interrupted attempt of this flow run left running as Crashed; return its names."""
    if flow_run.get_run_count() <= 1 or flow_run.get_id() is None:
        return []
    with get_client(sync_client=True) as client:
        state = client.read_flow_run(UUID(flow_run.get_id())).state
    assert state is not None, "the running flow run has a state"
    this_attempt = state.timestamp
    closed = close_unfinished(UUID(flow_run.get_id()), state_type=StateType.CRASHED, before=this_attempt,
                              message="the attempt that ran this was interrupted; the flow run was retried")
    if closed:
        get_run_logger().info("attempt %d: %d run(s) an interrupted attempt left unfinished marked Crashed: %s",
                              flow_run.get_run_count(), len(closed), ", ".join(sorted(closed)))
    return closed
