"""Array helpers for columns of lists (routes, exit times), shared by the stages that read them.

A route column holds one list of SUMO edge ids per trip, either as Python lists or as an
Arrow list column (as :func:`calibration.io.read_trips` gives). The stages work on its
flat form: the items of every row concatenated in row order, and the offsets where each
row starts (row ``r`` is ``flat[offsets[r]:offsets[r + 1]]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import ArrayLike


def arrow_lists(lists: pd.Series) -> pa.ChunkedArray | None:
    """Return the Arrow data of an Arrow-backed list column (as ``io.read_trips`` gives), else None."""
    dtype = lists.dtype
    if isinstance(dtype, pd.ArrowDtype) and (pa.types.is_list(dtype.pyarrow_dtype)
                                             or pa.types.is_large_list(dtype.pyarrow_dtype)):
        return lists.array.__arrow_array__()  # the column's own chunks, no copy
    return None


def flat_values(lists: pd.Series) -> Sequence:
    """Return the items of a column of lists, concatenated in row order."""
    arrow = arrow_lists(lists)
    if arrow is not None:
        # Arrow-backed: one flatten, no Python object per item.
        return pc.list_flatten(arrow).to_numpy(zero_copy_only=False)
    return list(chain.from_iterable(v if is_list(v) else () for v in lists))


def list_offsets(lists: pd.Series) -> np.ndarray:
    """Return where each row's items start in the concatenation; row ``r`` is ``[o[r], o[r + 1])``.

    A missing list counts as empty.
    """
    arrow = arrow_lists(lists)
    if arrow is not None:
        n_items = pc.fill_null(pc.list_value_length(arrow), 0).to_numpy().astype(np.int64)
    else:
        n_items = np.fromiter((len(v) if is_list(v) else 0 for v in lists), dtype=np.int64,
                              count=len(lists))
    offsets = np.zeros(len(lists) + 1, dtype=np.int64)
    np.cumsum(n_items, out=offsets[1:])
    return offsets


def route_codes(routes: pd.Series, edge_ids: pd.Index) -> tuple[np.ndarray, np.ndarray]:
    """Return the position of every route edge in ``edge_ids`` (-1 if unknown) and the offsets.

    The edges of row ``r`` are ``codes[offsets[r]:offsets[r + 1]]``.
    """
    arrow = arrow_lists(routes)
    if arrow is None:
        return index_codes(flat_values(routes), edge_ids), list_offsets(routes)
    # Arrow-backed: dictionary-encode each chunk, so each distinct edge id is looked up once
    # and no Python string is made per item.
    parts = []
    for chunk in pc.list_flatten(arrow).chunks:
        encoded = pc.dictionary_encode(chunk)
        lookup = edge_ids.get_indexer(encoded.dictionary.to_numpy(zero_copy_only=False)).astype(np.int64)
        parts.append(lookup[encoded.indices.to_numpy(zero_copy_only=False)])
    codes = np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)
    return codes, list_offsets(routes)


def first_and_last(routes: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """Return the first and the last item of every row (object arrays); an empty row raises IndexError."""
    arrow = arrow_lists(routes)
    if arrow is not None:
        offsets = list_offsets(routes)
        if not (np.diff(offsets) > 0).all():
            msg = "list index out of range"  # what r[0] says of an empty list
            raise IndexError(msg)
        flat = pc.list_flatten(arrow)
        first = flat.take(pa.array(offsets[:-1])).to_numpy(zero_copy_only=False)
        last = flat.take(pa.array(offsets[1:] - 1)).to_numpy(zero_copy_only=False)
        return first.astype(object), last.astype(object)
    return (np.array([r[0] for r in routes], dtype=object),
            np.array([r[-1] for r in routes], dtype=object))


def as_python_lists(lists: pd.Series) -> np.ndarray:
    """Return a column of lists as an object array of Python lists (for the few rows that leave as vehicles)."""
    if arrow_lists(lists) is None:
        return lists.to_numpy()
    values = lists.tolist()
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):  # item by item: numpy would make a 2-D array of equal-length lists
        out[i] = v
    return out


def index_codes(values: Sequence[str], index: pd.Index) -> np.ndarray:
    """Return the position of each value in ``index``, -1 where it is absent."""
    # Factorising first looks up each distinct value once, not every occurrence.
    local, distinct = pd.factorize(np.asarray(values, dtype=object))
    if not len(local):
        return np.empty(0, dtype=np.int64)
    return index.get_indexer(distinct).astype(np.int64)[local]


def is_list(value: object) -> bool:
    """Return whether ``value`` is one row's list (a list, tuple or array; None and NaN are not)."""
    return isinstance(value, (list, tuple, np.ndarray))


def interval_of(time_s: ArrayLike, intervals_s: Sequence[tuple[float, float]]) -> np.ndarray:
    """Return the index of the interval ``[begin_s, end_s)`` each time falls in, −1 if none (intervals in order)."""
    times = np.asarray(time_s, dtype=float)
    begins = np.array([b for b, _ in intervals_s], dtype=float)
    ends = np.array([e for _, e in intervals_s], dtype=float)
    # The last interval beginning at or before each time; inside it if the time is before its end.
    k = np.searchsorted(begins, times, side="right") - 1
    inside = (k >= 0) & (times < ends[np.clip(k, 0, None)])
    return np.where(inside, k, -1)


def interval_by_end(time_s: ArrayLike, intervals_s: Sequence[tuple[float, float]]) -> np.ndarray:
    """Return the index of the first interval ending after each time; times past the last end go to the last."""
    ends = np.array([e for _, e in intervals_s], dtype=float)
    return np.minimum(np.searchsorted(ends, np.asarray(time_s, float), side="right"), len(ends) - 1)
