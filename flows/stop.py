"""Stop the runs of a work pool cleanly before its workers and the server go (``make stop``).

A worker that is stopped leaves its flow-run processes running (each in a session of its
own), and a server that is stopped leaves them waiting for it. So the runs are cancelled
first, through Prefect (the worker ends the run's process group and reports
``Cancelled``); whatever is left of a run — SUMO runs in their own sessions, or a run whose
worker is gone — is found by the run's id in the processes' environment and ended; the
run is then put in a final state, and its task runs that were still going are
``Cancelled`` with it.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from uuid import UUID

from prefect import get_client
from prefect.client.schemas.filters import (
    FlowRunFilter,
    FlowRunFilterState,
    FlowRunFilterStateType,
    WorkPoolFilter,
    WorkPoolFilterName,
)
from prefect.client.schemas.objects import FlowRun, State, StateType

from tasks.run_states import close_unfinished

# What a run of the pool can be in while something may still be running it.
ACTIVE = [StateType.RUNNING, StateType.PENDING, StateType.CANCELLING]
MESSAGE = "stopped with the workers and the server (make stop)"


def processes_of(flow_run_id: UUID | str, proc: Path = Path("/proc")) -> list[int]:
    """Return the pids of this user's processes started for a flow run (the run's id is in their environment).

    The worker gives the flow-run process ``PREFECT__FLOW_RUN_ID``; the SUMO runs it starts
    inherit it, in whatever session they run.
    """
    marker = f"PREFECT__FLOW_RUN_ID={flow_run_id}".encode()
    found = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:  # gone, or another user's
            continue
        if marker in environ.split(b"\0"):
            found.append(int(entry.name))
    return found


def _end(pids: list[int], grace_s: float) -> None:
    """SIGTERM the processes, SIGKILL those still there after ``grace_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while pids and time.monotonic() < deadline:
            pids = [p for p in pids if _alive(p)]
            time.sleep(0.2)
        if not pids:
            return


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        # a zombie has ended; only its parent's wait is missing
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (ProcessLookupError, FileNotFoundError, IndexError):
        return False


def _is_final(flow_run: FlowRun) -> bool:
    """Return whether the run is in a final state (a run without a state is not)."""
    return flow_run.state is not None and flow_run.state.is_final()


def stop_runs(pool: str, *, wait_s: float = 30.0, grace_s: float = 5.0) -> list[FlowRun]:
    """Cancel the active flow runs of ``pool``, end what is left of them, and return them in their final state."""
    with get_client(sync_client=True) as client:
        active = client.read_flow_runs(
            work_pool_filter=WorkPoolFilter(name=WorkPoolFilterName(any_=[pool])),
            flow_run_filter=FlowRunFilter(state=FlowRunFilterState(type=FlowRunFilterStateType(any_=ACTIVE))))
        for flow_run in active:
            if flow_run.state is None or flow_run.state.type != StateType.CANCELLING:
                client.set_flow_run_state(flow_run.id, State(type=StateType.CANCELLING, message=MESSAGE))
        # The workers end each run's process group and report Cancelled.
        deadline = time.monotonic() + wait_s
        pending = [f.id for f in active]
        while pending and time.monotonic() < deadline:
            pending = [i for i in pending if not _is_final(client.read_flow_run(i))]
            time.sleep(0.5)
        final = []
        for flow_run in active:
            _end(processes_of(flow_run.id), grace_s)
            if not _is_final(client.read_flow_run(flow_run.id)):  # no worker answered: nothing runs it any more
                client.set_flow_run_state(flow_run.id, State(type=StateType.CANCELLED, message=MESSAGE), force=True)
            close_unfinished(flow_run.id, state_type=StateType.CANCELLED, message=MESSAGE)
            final.append(client.read_flow_run(flow_run.id))
    return final
