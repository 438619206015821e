"""What a run's stages cost: wall time and peak memory of each, its SUMO processes included.

Two measurements, both exact where they can be and sampled where they cannot:

* a SUMO process's own CPU time comes from the kernel when the process is reaped
  (``os.wait4`` on its process id, in ``calibration.simulation``), so two SUMO runs side by
  side each get their own figure; ``getrusage(RUSAGE_CHILDREN)`` would sum all children
  reaped so far and give the largest peak of any of them. Its peak resident memory is the
  kernel's high-water mark of the SUMO program itself (``VmHWM``, polled while it runs):
  wait4's ``ru_maxrss`` also counts the copy of trajcal's pages a forked child starts with.
* this process's resident memory while a stage runs is sampled (``RssSampler``, every
  0.1 s by default); a stage shorter than the period is measured at its ends only.

``record_child`` passes each finished SUMO run's figures to whoever listens
(``add_child_listener``): the orchestration attributes them to the stage that ran them.
No orchestration is imported here.
"""

from __future__ import annotations

import bisect
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

MB = 2**20


@dataclass(frozen=True)
class ChildUsage:
    """One finished child process (a SUMO run): what it cost, from the kernel's accounting.

    Attributes
    ----------
    program
        The program's file name (``sumo``).
    wall_s
        From start to reaped, s.
    cpu_s
        User + system CPU time, s.
    peak_rss_mb
        The program's peak resident set, MiB (``VmHWM``, polled; NaN if never read).
    returncode
        Exit code, negative for a signal.
    """

    program: str
    wall_s: float
    cpu_s: float
    peak_rss_mb: float
    returncode: int


_listeners: list[Callable[[ChildUsage], None]] = []
_listeners_lock = threading.Lock()


def add_child_listener(listener: Callable[[ChildUsage], None]) -> Callable[[], None]:
    """Call ``listener`` with every finished child's usage from now on; return the function that stops it.

    The listener is called in the thread that waited for the child (the one that started it).
    """
    with _listeners_lock:
        _listeners.append(listener)

    def remove() -> None:
        with _listeners_lock:
            if listener in _listeners:
                _listeners.remove(listener)

    return remove


@contextmanager
def children_of_this_thread() -> Iterator[list[ChildUsage]]:
    """Collect the usage of every child this thread waits for inside the block.

    A task run on another process (a Dask worker) hands these back with its result, so the
    run's profile can charge them to it.
    """
    thread = threading.get_ident()
    found: list[ChildUsage] = []

    def listener(usage: ChildUsage) -> None:
        if threading.get_ident() == thread:  # the other workers' runs are theirs
            found.append(usage)

    remove = add_child_listener(listener)
    try:
        yield found
    finally:
        remove()


def record_child(usage: ChildUsage) -> None:
    """Pass a finished child's usage to every listener (none: nothing happens)."""
    with _listeners_lock:
        listeners = list(_listeners)
    for listener in listeners:
        listener(usage)


def current_rss_mb() -> float:
    """Return this process's resident set now, MiB (NaN where /proc is missing)."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            resident_pages = int(fh.read().split()[1])
    except OSError:
        return float("nan")
    return resident_pages * os.sysconf("SC_PAGE_SIZE") / MB


def own_peak_rss_mb() -> float:
    """Return this process's own peak resident set since its program started, MiB.

    ``VmHWM`` of ``/proc/self/status``: a process started by fork then exec (a spawned worker,
    SUMO) gets a fresh high-water mark at exec, while ``getrusage``'s ``ru_maxrss`` keeps the
    forked copy of its parent's pages. Falls back on ``ru_maxrss`` where /proc is missing.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class RssSampler:
    """Sample this process's resident memory in a background thread; answer the peak over a time window.

    Times are ``time.time()`` seconds, the clock Prefect's task-run timestamps use.
    Use as a context manager, or ``start()`` / ``stop()``.
    """

    def __init__(self, period_s: float = 0.1) -> None:
        self.period_s = period_s
        self._times: list[float] = []
        self._rss_mb: list[float] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> RssSampler:
        """Start sampling (one sample at once); return self."""
        self._sample()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sampling (one last sample)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._sample()

    def __enter__(self) -> RssSampler:
        """Start sampling."""
        return self.start()

    def __exit__(self, *exc: object) -> None:
        """Stop sampling."""
        self.stop()

    def _sample(self) -> None:
        with self._lock:
            self._times.append(time.time())
            self._rss_mb.append(current_rss_mb())

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def peak_between(self, begin: float, end: float) -> float:
        """Return the largest sample from ``begin`` to ``end`` (or the nearest one before, for a short window)."""
        with self._lock:
            lo = bisect.bisect_left(self._times, begin)
            hi = bisect.bisect_right(self._times, end)
            window = self._rss_mb[max(lo - 1, 0):hi]  # the sample just before covers a window between two
            return max(window) if window else float("nan")

    @property
    def peak_mb(self) -> float:
        """Return the largest sample so far."""
        with self._lock:
            return max(self._rss_mb, default=float("nan"))


@dataclass(frozen=True)
class StageRecord:
    """One run of one stage (a task run): its wall time, memory and the SUMO runs it made.

    Attributes
    ----------
    stage
        The task's name (``evaluate_theta``); ``run`` the run's own (``evaluate-screen-0-r0``).
    state
        How it ended (``Completed``, ``Cached``, ``Failed``).
    begin_s
        Start, seconds after the run began.
    wall_s
        Start to end, s.
    peak_rss_mb
        This process's peak resident memory while the stage ran, MiB (sampled).
    sumo_runs, sumo_wall_s, sumo_cpu_s
        Its SUMO processes: how many, their wall and CPU time, s.
    sumo_peak_rss_mb
        The largest peak resident memory of one of its SUMO processes, MiB (0: none ran).
    """

    stage: str
    run: str
    state: str
    begin_s: float
    wall_s: float
    peak_rss_mb: float
    sumo_runs: int = 0
    sumo_wall_s: float = 0.0
    sumo_cpu_s: float = 0.0
    sumo_peak_rss_mb: float = 0.0


def stage_record(stage: str, run: str, state: str, *, begin: float, end: float, origin: float,
                 sampler: RssSampler | None, children: Iterable[ChildUsage] = ()) -> StageRecord:
    """Return the record of one stage run from its start and end (``time.time()``) and its SUMO runs.

    ``sampler`` None: the stage ran in another process, whose memory this one did not sample (0).
    """
    sumo = list(children)
    return StageRecord(
        stage=stage, run=run, state=state, begin_s=begin - origin, wall_s=max(end - begin, 0.0),
        peak_rss_mb=sampler.peak_between(begin, end) if sampler is not None else 0.0, sumo_runs=len(sumo),
        sumo_wall_s=sum(c.wall_s for c in sumo), sumo_cpu_s=sum(c.cpu_s for c in sumo),
        sumo_peak_rss_mb=max((c.peak_rss_mb for c in sumo), default=0.0),
    )


def profile_summary(records: Iterable[StageRecord], *, wall_s: float, peak_rss_mb: float,
                    extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Return the profile of a run: per stage (all its runs together) and per run, ready for JSON.

    Per stage: ``runs``, ``wall_s`` (their sum; runs side by side overlap), ``wall_s_max``,
    ``peak_rss_mb`` (this process), the SUMO runs' count, wall and CPU time and largest peak.
    ``stages_s`` maps each stage to its summed wall time; stages are ordered by first start.
    """
    runs = sorted(records, key=lambda r: r.begin_s)
    stages: dict[str, dict[str, Any]] = {}
    for r in runs:
        s = stages.setdefault(r.stage, {"runs": 0, "wall_s": 0.0, "wall_s_max": 0.0, "peak_rss_mb": 0.0,
                                        "sumo_runs": 0, "sumo_wall_s": 0.0, "sumo_cpu_s": 0.0,
                                        "sumo_peak_rss_mb": 0.0, "states": {}})
        s["runs"] += 1
        s["wall_s"] += r.wall_s
        s["wall_s_max"] = max(s["wall_s_max"], r.wall_s)
        s["peak_rss_mb"] = max(s["peak_rss_mb"], r.peak_rss_mb)
        s["sumo_runs"] += r.sumo_runs
        s["sumo_wall_s"] += r.sumo_wall_s
        s["sumo_cpu_s"] += r.sumo_cpu_s
        s["sumo_peak_rss_mb"] = max(s["sumo_peak_rss_mb"], r.sumo_peak_rss_mb)
        s["states"][r.state] = s["states"].get(r.state, 0) + 1
    return {
        "wall_s": wall_s,
        "peak_rss_mb": peak_rss_mb,
        "sumo_peak_rss_mb": max((r.sumo_peak_rss_mb for r in runs), default=0.0),
        "sumo_runs": sum(r.sumo_runs for r in runs),
        "stages_s": {name: s["wall_s"] for name, s in stages.items()},
        "stages": stages,
        "runs": [asdict(r) for r in runs],
        **dict(extra or {}),
    }


def profile_table(profile: Mapping[str, Any], *, top: int | None = None) -> str:
    """Return the profile's stages as a Markdown table, the costliest first (``top``: that many)."""
    stages = sorted(profile["stages"].items(), key=lambda kv: -kv[1]["wall_s"])[:top]
    lines = ["| stage | runs | wall s | max s | peak MB (trajcal) | SUMO runs | SUMO CPU s | SUMO peak MB |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {name} | {s['runs']} | {s['wall_s']:.1f} | {s['wall_s_max']:.1f} | {s['peak_rss_mb']:.0f} | "
              f"{s['sumo_runs']} | {s['sumo_cpu_s']:.1f} | {s['sumo_peak_rss_mb']:.0f} |"
              for name, s in stages]
    return "\n".join(lines)
