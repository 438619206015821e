"""Cache keys built from file contents, configuration and code version.

Prefect's default policy includes the run id (a new run recomputes everything) and
hashes a ``Path`` by its string (a changed file returns a stale result). Here every
``Path`` among a task's inputs — also inside configuration models, lists and dicts —
is replaced by the SHA-256 of its contents, and the key carries the version of
trajcal's code, so an unchanged step hits the cache across separate runs and a
changed input or a changed algorithm misses it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext
from prefect.utilities.hashing import hash_objects
from pydantic import BaseModel
from scipy import sparse

import calibration

_PACKAGES = ("calibration", "tasks")
_digests: dict[tuple[str, int, int], str] = {}


def file_digest(path: Path) -> str:
    """Return the SHA-256 of a file's contents (of every file, by relative name, for a folder)."""
    path = Path(path)
    if path.is_dir():
        h = hashlib.sha256()
        for child in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(child.relative_to(path)).encode())
            h.update(file_digest(child).encode())
        return h.hexdigest()
    stat = path.stat()
    # Memoised by (path, size, mtime): a file is hashed once per process, not per task.
    memo_key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if memo_key not in _digests:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _digests[memo_key] = h.hexdigest()
    return _digests[memo_key]


@lru_cache(maxsize=1)
def code_version() -> str:
    """Return a digest of trajcal's version and the source of its numeric core and tasks."""
    h = hashlib.sha256(calibration.__version__.encode())
    root = Path(calibration.__file__).resolve().parent.parent
    for package in _PACKAGES:
        for source in sorted((root / package).rglob("*.py")):
            h.update(str(source.relative_to(root)).encode())
            h.update(source.read_bytes())
    return h.hexdigest()


def _digest_array(array: np.ndarray) -> str:
    array = np.ascontiguousarray(array)
    if array.dtype == object:
        return _digest_series(pd.Series(array.ravel()))
    return hashlib.sha256(str(array.dtype).encode() + str(array.shape).encode() + array.tobytes()).hexdigest()


def _cell_text(value: Any) -> str:
    if isinstance(value, (list, tuple, np.ndarray)):
        return "\x1f".join(map(str, value))
    return repr(value)


def _digest_series(series: pd.Series) -> str:
    values = series.to_numpy()
    if values.dtype == object and len(values) and all(isinstance(v, (list, tuple, np.ndarray)) for v in values[:100]):
        # list columns (edges, exit times): digest the flattened values and the lengths,
        # not a string per cell — 20x faster on a city's half-million trips
        lengths = np.fromiter((len(v) for v in values), dtype=np.int64, count=len(values))
        flat = np.concatenate([np.asarray(v) for v in values]) if lengths.sum() else np.empty(0)
        if flat.dtype == object or flat.dtype.kind in "US":
            flat = pd.util.hash_pandas_object(pd.Series(flat.astype(str)), index=False).to_numpy()
        return _digest_array(lengths) + _digest_array(flat) + "list"
    if values.dtype == object:
        values = pd.util.hash_pandas_object(series.map(_cell_text), index=False).to_numpy()
    return _digest_array(np.asarray(values)) + str(series.dtype)


def _digest_frame(frame: pd.DataFrame) -> str:
    h = hashlib.sha256()
    h.update(repr(list(frame.columns)).encode())
    h.update(_digest_series(frame.index.to_series()).encode())
    for column in frame.columns:
        h.update(_digest_series(frame[column]).encode())
    return h.hexdigest()


def stable_value(value: Any) -> Any:
    """Return ``value`` in a form whose hash depends on its contents only (recursively).

    Paths become the digest of the file's contents; DataFrames, arrays, sparse matrices
    and dataclasses (results of upstream tasks) become digests of their values, so that
    a step fed an unchanged upstream result keys the same in every process.
    """
    if isinstance(value, Path):
        if value.exists():
            return ("file", file_digest(value))
        return ("missing-file", str(value))
    if isinstance(value, BaseModel):
        return (type(value).__name__, stable_value(value.model_dump()))
    if isinstance(value, pd.DataFrame):
        return ("frame", _digest_frame(value))
    if isinstance(value, pd.Series):
        return ("series", _digest_series(value), _digest_series(value.index.to_series()))
    if isinstance(value, np.ndarray):
        return ("array", _digest_array(value))
    if sparse.issparse(value):
        m = value.tocsr()
        return ("sparse", m.shape, _digest_array(m.data), _digest_array(m.indices), _digest_array(m.indptr))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: stable_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return (type(value).__name__, fields)
    if isinstance(value, dict):
        return {str(k): stable_value(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [stable_value(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted(map(str, value))
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class ContentInputs(CachePolicy):
    """Cache key = task name + inputs (files by contents) + trajcal's code version.

    ``exclude`` names inputs that must not change the key (e.g. an output folder).
    """

    exclude: list[str] = field(default_factory=list)

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        keyed = {k: stable_value(v) for k, v in (inputs or {}).items() if k not in self.exclude}
        return hash_objects(
            {"task": task_ctx.task.name, "inputs": keyed, "code": code_version()},
            raise_on_failure=True,
        )


CONTENT_INPUTS = ContentInputs()


def storage_from_setting(cache_dir: Path, block: str | None = None) -> Path | str:
    """Return the Prefect storage block ``block`` (or TRAJCAL_RESULT_STORAGE), else the folder ``cache_dir``.

    A block name (``"s3-bucket/city-cache"``) lets a team keep results in any Prefect
    storage block; unset, results and cache records stay in a local folder (Prefect
    takes a ``Path`` as a local file system).
    """
    block = block or os.environ.get("TRAJCAL_RESULT_STORAGE")
    if block:
        return block
    cache_dir = Path(cache_dir).resolve()
    cache_dir.mkdir(parents=True, exist_ok=True)
    return cache_dir
