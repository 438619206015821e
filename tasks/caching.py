"""Cache keys built from file contents, configuration and code version.

Prefect's default policy includes the run id (a new run recomputes everything) and
hashes a ``Path`` by its string (a changed file returns a stale result). Here every
``Path`` among a task's inputs — also inside configuration models, lists and dicts —
is replaced by the SHA-256 of its contents, and the key carries the version of
trajcal's code, so an unchanged step hits the cache across separate runs and a
changed input or a changed algorithm misses it.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import io
import os
import pickle
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
from prefect._internal.compatibility.async_dispatch import async_dispatch
from prefect.cache_policies import CachePolicy
from prefect.context import FlowRunContext, TaskRunContext
from prefect.filesystems import LocalFileSystem
from prefect.results import resolve_result_storage
from prefect.serializers import Serializer
from prefect.utilities.hashing import hash_objects
from pydantic import BaseModel, Field
from scipy import sparse

import calibration
from calibration._arrays import arrow_lists

# The product's code a cache key carries; flows/ only composes, twincity/ is test data.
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
    """Return a digest of trajcal's version and the source of its numeric core and tasks.

    The twin city (``twincity/``) is test data, not part of the product: an edit to it
    leaves every cached stage of a real city's run valid.
    """
    return source_digest(Path(calibration.__file__).resolve().parent.parent)


def source_digest(root: Path, packages: Sequence[str] = _PACKAGES) -> str:
    """Return the digest of trajcal's version and every ``.py`` file of ``packages`` under ``root``."""
    h = hashlib.sha256(calibration.__version__.encode())
    for package in packages:
        for source in sorted((Path(root) / package).rglob("*.py")):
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


def _digest_arrow_lists(series: pd.Series) -> str | None:
    """Digest an Arrow-backed list column by its lengths and flattened values; None if it is not one."""
    arrow = arrow_lists(series)
    if arrow is None:
        return None
    lengths = pc.fill_null(pc.list_value_length(arrow), -1).to_numpy().astype(np.int64)
    flat = pc.list_flatten(arrow)
    h = hashlib.sha256(_digest_array(lengths).encode())
    if pa.types.is_string(flat.type) or pa.types.is_large_string(flat.type):
        # A few thousand distinct edge ids: hash them once, then an integer code per item;
        # codes are ranks in the sorted vocabulary, so the digest does not depend on chunking.
        encoded = [pc.dictionary_encode(chunk) for chunk in flat.chunks]
        words = [e.dictionary.to_numpy(zero_copy_only=False) for e in encoded]
        vocab = np.unique(np.concatenate(words)) if words else np.empty(0, dtype=object)
        codes = [np.searchsorted(vocab, w).astype(np.int64)[e.indices.to_numpy(zero_copy_only=False)]
                 for w, e in zip(words, encoded, strict=True)]
        h.update(_digest_series(pd.Series(vocab, dtype=object)).encode())
        h.update(_digest_array(np.concatenate(codes) if codes else np.empty(0, dtype=np.int64)).encode())
    else:
        h.update(_digest_array(flat.to_numpy()).encode())
    return h.hexdigest() + "arrow-list"


def _digest_arrow_strings(series: pd.Series) -> str | None:
    """Digest an Arrow-backed string column by its offsets and bytes; None if it is not one.

    Trip ids of a city's half-million trips: a string per cell through Python took 1.6 s of
    a 2.3 s trip-table digest; the buffers take milliseconds. Chunking and slicing do not
    change the digest (one chunk, offsets from zero, only the bytes in use).
    """
    array = getattr(series.array, "_pa_array", None)
    if array is None or not (pa.types.is_string(array.type) or pa.types.is_large_string(array.type)):
        return None
    strings = array.cast(pa.large_string()).combine_chunks()
    _, offset_buffer, data_buffer = strings.buffers()
    offsets = np.zeros(1, dtype=np.int64) if offset_buffer is None else np.frombuffer(
        offset_buffer, dtype=np.int64)[strings.offset:strings.offset + len(strings) + 1]
    h = hashlib.sha256(_digest_array(offsets - offsets[0]).encode())
    if data_buffer is not None:
        h.update(memoryview(data_buffer)[offsets[0]:offsets[-1]])
    if strings.null_count:
        h.update(_digest_array(strings.is_null().to_numpy(zero_copy_only=False)).encode())
    return h.hexdigest() + "arrow-string"


def _string_lists(values: np.ndarray) -> str | None:
    """Digest cells that are lists of strings (a demand's edge ids) as Arrow lists; None if they are not.

    Concatenating 280,000 vehicles' edge lists into one object array and hashing its
    strings took 6-8 s of a cached re-run per demand table; converted to an Arrow list
    array in C and digested by its codes, 0.7 s.
    """
    first = next((v for v in values if len(v)), None)
    if first is None or not isinstance(first[0], str):
        return None
    try:
        arrow = pa.array(values, type=pa.large_list(pa.string()))
    except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed cells: the general path
        return None
    digest = _digest_arrow_lists(pd.Series(pd.arrays.ArrowExtensionArray(arrow)))
    return None if digest is None else digest + "object"


def _digest_series(series: pd.Series) -> str:
    arrow_digest = _digest_arrow_lists(series)
    if arrow_digest is None:
        arrow_digest = _digest_arrow_strings(series)
    if arrow_digest is not None:
        return arrow_digest
    if series.dtype == object and pd.api.types.infer_dtype(series, skipna=False) == "date":
        # datetime.date cells (the trip table's `date`): one vectorised conversion, not repr per cell
        return _digest_array(pd.to_datetime(series).to_numpy().view(np.int64)) + "date"
    values = series.to_numpy()
    if values.dtype == object and len(values) and all(isinstance(v, (list, tuple, np.ndarray)) for v in values[:100]):
        # list columns (edges, exit times): digest the flattened values and the lengths,
        # not a string per cell — 20x faster on a city's half-million trips
        strings = _string_lists(values)
        if strings is not None:
            return strings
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
        """Return the cache key of the task name, its inputs (files by contents) and the code version."""
        keyed = {k: stable_value(v) for k, v in (inputs or {}).items() if k not in self.exclude}
        return hash_objects(
            {"task": task_ctx.task.name, "inputs": keyed, "code": code_version()},
            raise_on_failure=True,
        )


CONTENT_INPUTS = ContentInputs()


# --- compact results for trip tables ----------------------------------------------------------

def _arrow_lists_from_ipc(data: bytes) -> pd.api.extensions.ExtensionArray:
    with pa.ipc.open_stream(data) as reader:
        return pd.arrays.ArrowExtensionArray(reader.read_all().column(0))


class _CompactPickler(cloudpickle.Pickler):
    """cloudpickle, with Arrow-backed list columns (edges, exit times) as zstd-compressed Arrow IPC."""

    def reducer_override(self, obj: Any) -> Any:
        if type(obj) is pd.arrays.ArrowExtensionArray and (pa.types.is_list(obj.dtype.pyarrow_dtype)
                                                           or pa.types.is_large_list(obj.dtype.pyarrow_dtype)):
            table = pa.table({"values": obj.__arrow_array__()})
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, table.schema, options=pa.ipc.IpcWriteOptions(compression="zstd")) as out:
                out.write_table(table)
            return _arrow_lists_from_ipc, (sink.getvalue().to_pybytes(),)
        return super().reducer_override(obj)


class CompactPickleSerializer(Serializer):
    """Prefect's pickle serializer, with Arrow list columns compressed (for results holding trip tables).

    Prefect keeps a persisted result base64-encoded inside a JSON record, so writing one
    holds about four copies of the pickle at once: for a city's ~420,000 trips, ~180 MB
    pickled meant ~950 MB more RSS while each trip table was persisted. The edge ids
    compress about tenfold.
    """

    type: str = Field(default="trajcal-compact-pickle", frozen=True)

    def dumps(self, obj: Any) -> bytes:
        """Return ``obj`` pickled with list columns compressed, base64-encoded."""
        buffer = io.BytesIO()
        _CompactPickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
        return base64.encodebytes(buffer.getbuffer())

    def loads(self, blob: bytes) -> Any:
        """Return the object of a blob written by :meth:`dumps`."""
        return pickle.loads(base64.decodebytes(blob))


COMPACT_PICKLE = CompactPickleSerializer()


class AtomicLocalFileSystem(LocalFileSystem):
    """Prefect's local file system, each record written under a temporary name and renamed.

    Prefect's own writes the record in place: a run killed or a disk filled while it
    writes leaves a truncated or zero-byte record, which a later run reads as a miss
    (or fails on). Here a record is whole or absent, and a full disk is an error naming
    the cache folder.
    """

    _block_type_name = "trajcal atomic local file system"
    _block_type_slug = "trajcal-atomic-local-file-system"

    def _write_atomically(self, path: str, content: bytes) -> str:
        from calibration.io import atomic_path

        target = self._resolve_path(path)
        if target.exists() and not target.is_file():
            msg = f"Path {target} already exists and is not a file."
            raise ValueError(msg)
        with atomic_path(target) as tmp:
            tmp.write_bytes(content)
        return str(target)

    async def awrite_path(self, path: str, content: bytes) -> str:
        """Write a record atomically; return its path."""
        return self._write_atomically(path, content)

    @async_dispatch(awrite_path)
    def write_path(self, path: str, content: bytes) -> str:  # type: ignore[override]  # as Prefect's LocalFileSystem
        """Write a record atomically; return its path."""
        return self._write_atomically(path, content)


def storage_from_setting(cache_dir: Path, block: str | None = None) -> AtomicLocalFileSystem | str:
    """Return the Prefect storage block ``block`` (or TRAJCAL_RESULT_STORAGE), else the folder ``cache_dir``.

    A block name (``"s3-bucket/city-cache"``) lets a team keep results in any Prefect
    storage block; unset, results and cache records stay in a local folder, written
    atomically (``AtomicLocalFileSystem``, saved as a block ``cache-<digest of the folder's path>``).
    """
    block = block or os.environ.get("TRAJCAL_RESULT_STORAGE")
    if block:
        return block
    cache_dir = Path(cache_dir).resolve()
    cache_dir.mkdir(parents=True, exist_ok=True)
    storage = AtomicLocalFileSystem(basepath=str(cache_dir))
    # Prefect takes a block as a flow's result storage only once it is saved on the server;
    # one block per cache folder, named by its path.
    storage.save(f"cache-{hashlib.sha256(str(cache_dir).encode()).hexdigest()[:12]}", overwrite=True)
    return storage


@contextmanager
def results_in(storage: AtomicLocalFileSystem | Path | str) -> Iterator[None]:
    """Store the results and cache records of the calling flow's tasks in ``storage`` from here on.

    What a flow's ``result_storage`` option does, chosen at run time from the run's
    configuration and without a subflow: the tasks stay on the run page the user opened.
    """
    context = FlowRunContext.get()
    if context is None:
        msg = "results_in is used inside a flow run"
        raise RuntimeError(msg)
    # async_dispatch's _sync keyword (run it synchronously inside the flow's event loop) is not in its typing
    resolved = resolve_result_storage(storage, _sync=True)  # type: ignore[call-arg]
    store = context.result_store.model_copy(update={"result_storage": resolved})
    with context.model_copy(update={"result_store": store}):
        yield
