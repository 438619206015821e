"""The task runner SPSA's ± evaluations run on: a thread pool here, or an existing Dask cluster."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

from prefect.context import FlowRunContext
from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner

from calibration._errors import ConfigError

TaskRunnerKind = Literal["threads", "dask"]


def evaluation_task_runner(kind: TaskRunnerKind = "threads", *, workers: int = 2,
                           dask_address: str | None = None) -> TaskRunner:
    """Return the task runner for the SUMO evaluations of one SPSA iteration.

    ``"threads"``: ``workers`` threads, each starting its own SUMO process on this
    machine, so a crashed SUMO fails its own task only (a process pool would break for
    every later task). ``"dask"``: the Dask scheduler at ``dask_address``
    (``tcp://host:8786``) through prefect-dask; its workers need trajcal installed, the
    run's files at the same paths (a shared file system) and a result storage they all
    reach, and one thread each, since each evaluation is one single-threaded SUMO run.
    """
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        if not dask_address:
            msg = "simulation.dask_address is needed with task_runner 'dask' (e.g. tcp://scheduler:8786)."
            raise ConfigError(msg)
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:
            msg = "task_runner 'dask' needs prefect-dask: pip install 'trajcal[dask]'."
            raise ConfigError(msg) from exc
        return DaskTaskRunner(address=dask_address)
    msg = f"unknown task_runner {kind!r}; choose 'threads' or 'dask'."
    raise ConfigError(msg)


@contextmanager
def evaluations_on(runner: TaskRunner) -> Iterator[TaskRunner]:
    """Submit the calling flow's tasks to ``runner`` inside the block (started here, shut down after).

    A flow's ``task_runner`` chosen at run time from the configuration, without a
    subflow: SPSA's evaluations stay on the run page the user opened.
    """
    context = FlowRunContext.get()
    if context is None:
        msg = "evaluations_on is used inside a flow run"
        raise RuntimeError(msg)
    with runner as started, context.model_copy(update={"task_runner": started}):
        yield started
