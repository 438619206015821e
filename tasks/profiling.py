"""The run's profile: every task run's wall time and peak memory, its SUMO runs included, in ``profile.json``.

``profiled(out_dir)`` wraps the stages of one run. Inside it, every trajcal task carries
a Prefect state hook (on Completed and on Failed) that records the task run's start and
end from Prefect's own timestamps; a sampler thread records this process's
resident memory, and each SUMO process's own peak RSS (``VmHWM``) and CPU time (``os.wait4``,
see ``calibration.profiling``) is charged to the task run that started it. At the end of the
block ``profile.json`` (and ``profile.md``, the same as a table) lands in ``out_dir``.

Evaluations that run on a Dask cluster run the hooks there, where no profile is active.
``record_remote`` records them from the flow's side once their results are in, from the
start, end and SUMO runs each evaluation hands back with its result. The
memory of such a record is its SUMO run's; the worker process's own is the cluster's to show.
"""

from __future__ import annotations

import datetime as dt
import importlib
import logging
import pkgutil
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from uuid import UUID

from prefect import Task, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect.client.schemas.objects import State, TaskRun
from prefect.context import FlowRunContext, TaskRunContext
from prefect.futures import PrefectConcurrentFuture, PrefectFuture

from calibration import io, profiling

PROFILE_FILE = "profile.json"
PROFILE_TABLE_FILE = "profile.md"


class _RunProfile:
    """The records of one profiled run (task runs and the SUMO runs they made)."""

    def __init__(self) -> None:
        self.origin = time.time()
        self.sampler = profiling.RssSampler()
        self.records: list[profiling.StageRecord] = []
        self.children: dict[UUID | None, list[profiling.ChildUsage]] = {}
        self.lock = threading.Lock()

    def add_child(self, usage: profiling.ChildUsage) -> None:
        context = TaskRunContext.get()  # the thread that waited for SUMO runs the task
        key = context.task_run.id if context is not None else None
        with self.lock:
            self.children.setdefault(key, []).append(usage)

    def add_task_run(self, task: Task, task_run: TaskRun, state: State) -> None:
        end = (task_run.end_time or state.timestamp).timestamp()
        begin = task_run.start_time.timestamp() if task_run.start_time is not None else end
        with self.lock:
            children = self.children.pop(task_run.id, [])
            self.records.append(profiling.stage_record(
                task.name, task_run.name, state.name or state.type.value, begin=begin, end=end,
                origin=self.origin, sampler=self.sampler, children=children))

    def add_remote_run(self, stage: str, run: str, state: str, *, begin: float, end: float,
                       children: list[profiling.ChildUsage]) -> None:
        with self.lock:
            self.records.append(profiling.stage_record(stage, run, state, begin=begin, end=end, origin=self.origin,
                                                       sampler=None, children=children))

    def summary(self) -> dict[str, Any]:
        with self.lock:
            records = list(self.records)
            outside = self.children.get(None, [])
        return profiling.profile_summary(
            records, wall_s=time.time() - self.origin, peak_rss_mb=self.sampler.peak_mb,
            extra={
                "started": dt.datetime.fromtimestamp(self.origin, dt.UTC).isoformat(timespec="seconds"),
                "process_peak_rss_mb": profiling.own_peak_rss_mb(),
                "sumo_runs_outside_tasks": len(outside),
                "memory": f"peak_rss_mb: this process, sampled every {self.sampler.period_s:g} s; "
                          "sumo_peak_rss_mb: each SUMO program's own peak (VmHWM, polled); CPU from os.wait4",
            })


_active: _RunProfile | None = None
_active_lock = threading.Lock()


def _record_final(task: Task, task_run: TaskRun, state: State) -> None:
    """Prefect hook on Completed/Failed: record the task run in the active profile (none: nothing)."""
    profile = _active
    if profile is not None:
        profile.add_task_run(task, task_run, state)


def record_remote(futures: Sequence[PrefectFuture], *, stage: str, submitted_at: float) -> list[Any]:
    """Return the futures' results, and record in the active profile those that ran on another process.

    A thread pool's task runs ran here and their hooks recorded them; a Dask worker's did not.
    Each result's ``info["ran"]`` says when its body ran (``time.time()``), under which run name,
    and its SUMO runs. One that began before ``submitted_at`` came from the cache: recorded as
    ``Cached``, without SUMO runs. (Prefect's API would know too, but a worker's final states
    reach it as events, often after the results.)
    """
    results = [f.result() for f in futures]
    profile = _active
    if profile is None:
        return results
    for future, result in zip(futures, results, strict=True):
        ran = getattr(result, "info", {}).get("ran")
        if isinstance(future, PrefectConcurrentFuture) or ran is None:
            continue
        if ran["began"] < submitted_at:
            profile.add_remote_run(stage, ran["run"], "Cached", begin=submitted_at, end=submitted_at, children=[])
        else:
            profile.add_remote_run(stage, ran["run"], "Completed", begin=ran["began"], end=ran["ended"],
                                   children=[profiling.ChildUsage(**u) for u in ran["sumo"]])
    return results


class _HookLogFilter(logging.Filter):
    """Drop the two log lines Prefect writes for each call of the profile's hook (one per task run)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return "_record_final" not in message


# Installed on import, not per profile: a task pickled to a Dask worker carries the hook there,
# and the worker imports this module to run it.
logging.getLogger("prefect.task_runs").addFilter(_HookLogFilter())


def trajcal_tasks() -> list[Task]:
    """Return every task defined in the ``tasks`` package."""
    import tasks

    found: dict[int, Task] = {}
    for module in pkgutil.iter_modules(tasks.__path__):
        for value in vars(importlib.import_module(f"tasks.{module.name}")).values():
            if isinstance(value, Task):
                found[id(value)] = value
    return list(found.values())


class ProfileHandle:
    """Where the profile of a ``profiled`` block goes: set ``out_dir`` once the run folder is known."""

    def __init__(self, out_dir: Path | None = None) -> None:
        self.out_dir = out_dir

    def write_to(self, out_dir: Path) -> None:
        """Write the profile into ``out_dir`` when the block ends."""
        self.out_dir = Path(out_dir)


@contextmanager
def profiled(out_dir: Path | None = None) -> Iterator[ProfileHandle]:
    """Profile every trajcal task run inside the block; write ``profile.json`` and ``profile.md`` to ``out_dir``.

    ``out_dir`` may be given later, inside the block (``handle.write_to``), e.g. once a run's
    overrides are applied. Written when the block ends, also when it fails (where a failed run
    spent its time), but only into a folder the run has created: a run stopped by bad input
    writes nothing. One profile at a time per process; an inner ``profiled`` block leaves the
    outer one recording and writes nothing itself.
    """
    global _active
    handle = ProfileHandle(None if out_dir is None else Path(out_dir))
    with _active_lock:
        if _active is not None:  # e.g. the weekly flow calling the calibration flow's body
            outer = True
        else:
            outer, _active = False, _RunProfile()
    if outer:
        yield handle
        return
    profile = _active
    assert profile is not None
    hooked = [t for t in trajcal_tasks() if _record_final not in t.on_completion_hooks]
    for t in hooked:
        t.on_completion_hooks.append(_record_final)
        t.on_failure_hooks.append(_record_final)
    stop_listening = profiling.add_child_listener(profile.add_child)
    profile.sampler.start()
    try:
        yield handle
    finally:
        profile.sampler.stop()
        stop_listening()
        for t in hooked:
            t.on_completion_hooks.remove(_record_final)
            t.on_failure_hooks.remove(_record_final)
        with _active_lock:
            _active = None
        if handle.out_dir is not None and handle.out_dir.is_dir():
            _write(profile.summary(), handle.out_dir)


def _write(summary: dict[str, Any], out_dir: Path) -> None:
    """Write the profile and its table; say in the run's log and on its page where the time went."""
    table = profiling.profile_table(summary)
    io.write_json(out_dir / PROFILE_FILE, summary)
    io.write_text(out_dir / PROFILE_TABLE_FILE, f"# Where the run's time went\n\n{table}\n")
    if FlowRunContext.get() is None:
        return
    costliest = sorted(summary["stages"].items(), key=lambda kv: -kv[1]["wall_s"])[:3]
    get_run_logger().info(
        "profile: %.0f s, peak RSS %.0f MB here, %.0f MB in one SUMO run; costliest %s; %s",
        summary["wall_s"], summary["peak_rss_mb"], summary["sumo_peak_rss_mb"],
        ", ".join(f"{name} {s['wall_s']:.0f} s over {s['runs']} run(s)" for name, s in costliest),
        out_dir / PROFILE_FILE)
    create_markdown_artifact(key="run-profile", markdown=f"## Where the run's time went\n\n{table}",
                             description="wall time and peak memory of every stage (profile.json)")
