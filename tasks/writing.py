"""Tasks that write files: taken from the cache only while the files they wrote are still there, unchanged.

A cache hit returns a task's result, not its side effects: a writer cached on its inputs
alone would leave a deleted route file deleted, or an edited report edited. So each run
of a writer leaves a receipt beside its outputs (``.trajcal-written/<task>.json``: the
cache key and the SHA-256 of every file it wrote), and the next call reads the cache
only when the receipt holds that key and every file still has its digest. Otherwise
the writer runs again and replaces its cache record (Prefect's ``refresh_cache``).

The key is the task's inputs by content, as `tasks.caching.ContentInputs`, except its
output locations (``out_dir``, ``out_file``, …) and any folder, which count by their
path: what they hold after the first run must not change the key of the second.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect import Task
from prefect.cache_policies import NO_CACHE, CachePolicy
from prefect.context import TaskRunContext
from prefect.exceptions import MissingContextError
from prefect.logging import get_run_logger
from prefect.utilities.callables import get_call_parameters
from prefect.utilities.hashing import hash_objects
from pydantic import BaseModel

from calibration.io import atomic_path
from tasks.caching import code_version, file_digest, stable_value

RECEIPTS = ".trajcal-written"


@dataclass
class _GivenKey(CachePolicy):
    """The cache key the writer computed before the call (computed once, not again by Prefect)."""

    key: str = ""

    def compute_key(self, task_ctx: TaskRunContext, inputs: dict[str, Any], flow_parameters: dict[str, Any],
                    **kwargs: Any) -> str | None:
        """Return the given key."""
        return self.key


def _folders_by_path(value: Any) -> Any:
    """Return ``value`` with every folder ``Path`` in it (configurations included) as its path.

    A run's configuration names the run folder, and a folder counts by its contents
    elsewhere: the report and manifest written into it would change the report writer's key.
    """
    if isinstance(value, Path):
        return ("folder", str(value)) if value.is_dir() else value
    if isinstance(value, BaseModel):
        return (type(value).__name__, _folders_by_path(value.model_dump()))
    if isinstance(value, Mapping):
        return {k: _folders_by_path(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_folders_by_path(v) for v in value]
    return value


def output_key(task_name: str, parameters: Mapping[str, Any], outputs: Sequence[str],
               unkeyed: Sequence[str] = ()) -> str:
    """Return the cache key of a writer: its inputs by content (folders by path), its output locations by path.

    ``unkeyed`` names fields of dataclass inputs (``"screening.wall_time_s"``) left out of the key.
    """
    parameters = dict(parameters)
    for dotted in unkeyed:
        name, attribute = dotted.split(".", 1)
        if dataclasses.is_dataclass(parameters.get(name)):
            parameters[name] = dataclasses.replace(parameters[name], **{attribute: None})
    keyed = {name: ("output", str(value)) if name in outputs else stable_value(_folders_by_path(value))
             for name, value in parameters.items()}
    key = hash_objects({"task": task_name, "inputs": keyed, "code": code_version()}, raise_on_failure=True)
    assert key is not None  # raise_on_failure: a failed hash raises instead
    return key


def _paths_in(value: Any) -> Iterator[Path]:
    if isinstance(value, Path):
        yield value
    elif isinstance(value, Mapping):
        for item in value.values():
            yield from _paths_in(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from _paths_in(item)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from _paths_in(getattr(value, f.name))


def _snapshot(locations: Sequence[Path]) -> dict[Path, tuple[int, int]]:
    """Return (size, mtime) of every file in the output locations (folders searched through)."""
    found: dict[Path, tuple[int, int]] = {}
    for location in locations:
        files = (p for p in location.rglob("*") if RECEIPTS not in p.parts) if location.is_dir() else [location]
        for path in files:
            if path.is_file():
                stat = path.stat()
                found[path.resolve()] = (stat.st_size, stat.st_mtime_ns)
    return found


def receipt_problem(receipt: Path, key: str) -> str | None:
    """Return why ``receipt`` does not vouch for the outputs of a run with ``key``, or None when it does."""
    try:
        record = json.loads(receipt.read_text())
        if record["key"] != key:
            return "its inputs or trajcal's code changed since the last run"
        for name, digest in record["files"].items():
            if not Path(name).is_file():
                return f"{name} is gone"
            if file_digest(Path(name)) != digest:
                return f"{name} changed since it was written"
    except FileNotFoundError:
        return "it has not run on these outputs before"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"its receipt {receipt} is unreadable ({exc})"
    return None


def write_receipt(receipt: Path, key: str, files: Sequence[Path]) -> None:
    """Record ``key`` and the digest of each of ``files`` in ``receipt`` (written whole or not at all)."""
    record = {"key": key, "files": {str(p): file_digest(p) for p in sorted(set(files)) if p.is_file()}}
    with atomic_path(receipt) as tmp:
        tmp.write_text(json.dumps(record, indent=1) + "\n")


class WriterTask(Task):
    """A Prefect task that writes files, cached while the files it wrote last time are unchanged.

    ``outputs`` names the parameters that say where it writes: a ``…_dir`` parameter is a
    folder (every file in it that the run creates or changes counts as written), any
    other a file. The first names where the receipt goes.
    """

    def __init__(self, fn: Callable, outputs: Sequence[str], unkeyed: Sequence[str] = (), **options: Any) -> None:
        # Called any other way (``.submit``, ``.map``) a writer always runs: only __call__ checks the receipt.
        super().__init__(fn=fn, **{"cache_policy": NO_CACHE, **options})
        self.outputs = tuple(outputs)
        self.unkeyed = tuple(unkeyed)

    def receipt_path(self, parameters: Mapping[str, Any]) -> Path:
        """Return where the receipt of a call with ``parameters`` goes."""
        first = self.outputs[0]
        location = Path(parameters[first])
        if first.endswith("_dir"):
            return location / RECEIPTS / f"{self.name}.json"
        return location.parent / RECEIPTS / f"{self.name}.{location.name}.json"

    def locations(self, parameters: Mapping[str, Any]) -> list[Path]:
        """Return the output locations a call with ``parameters`` writes into."""
        return [Path(parameters[name]) for name in self.outputs if parameters.get(name) is not None]

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Run the writer, or take its result from the cache when its outputs are as it left them."""
        parameters = get_call_parameters(self.fn, args, kwargs)
        key = output_key(self.name, parameters, self.outputs, self.unkeyed)
        receipt = self.receipt_path(parameters)
        problem = receipt_problem(receipt, key)
        before = _snapshot(self.locations(parameters))
        run = self.with_options(cache_policy=_GivenKey(key=key), persist_result=True,
                                refresh_cache=problem is not None)
        state = run(*args, return_state=True, **kwargs)
        result = state.result()
        if state.name != "Cached":
            # Why a resumed run wrote again, in the run's log: a changed input, an edited output, a lost record.
            _log_rerun(self.name, problem or f"its cache record {key} is not in the result storage")
            after = _snapshot(self.locations(parameters))
            written = [p for p, stat in after.items() if before.get(p) != stat]
            write_receipt(receipt, key, written + [p.resolve() for p in _paths_in(result)])
        return result


def _log_rerun(name: str, why: str) -> None:
    try:
        logger = get_run_logger()
    except MissingContextError:  # called outside a flow (a notebook): nothing to say it to
        return
    logger.info("%s writes its outputs: %s", name, why)


def writer(*, outputs: Sequence[str] = ("out_dir",), unkeyed: Sequence[str] = (),
           **options: Any) -> Callable[[Callable], WriterTask]:
    """Decorate a function that writes files as a `WriterTask`.

    ``outputs``: its output location parameters; ``unkeyed``: input fields that do not
    change what it writes in a way that matters (see `output_key`).
    """
    def decorate(fn: Callable) -> WriterTask:
        return WriterTask(fn, outputs, unkeyed, **options)

    return decorate
