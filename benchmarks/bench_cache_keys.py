"""Cache-key digest of a city-size trip table: every column, and the per-cell way it replaced.

Every cached task that takes the trip table (cleaning, zones, paths, G) hashes it for its
key (``tasks.caching.stable_value``). This builds a table the size of the paper's city
(``--trips`` probe trips, 20 weekdays, ``--edges-per-trip`` edges each, Arrow-backed lists
as ``calibration.io.read_trips`` returns them), round-trips it through Parquet, and times,
side by side in one run (median of ``--runs``):

* the digest of the whole table, and of each column;
* for ``trip_id`` and ``date``, the per-cell digest the object columns took before
  (``repr`` of every cell, then pandas' hash), the same way ``tasks.caching`` did it.

Run::

    .venv/bin/python benchmarks/bench_cache_keys.py

Writes ``benchmarks/results/cache_keys.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration import io  # noqa: E402
from tasks.caching import _cell_text, _digest_array, _digest_series, stable_value  # noqa: E402


def trip_table(n_trips: int, edges_per_trip: int, seed: int = 0) -> pd.DataFrame:
    """Return a synthetic probe-trip table with the columns and types of the real ones."""
    rng = np.random.default_rng(seed)
    n_edges = rng.integers(edges_per_trip // 2, 2 * edges_per_trip, n_trips)
    day = rng.integers(0, 20, n_trips)
    vocab = np.array([f"{i}#{j}" for i in range(1500) for j in (0, 1)], dtype=object)
    depart = rng.uniform(0, 86_400, n_trips)
    edges = np.split(vocab[rng.integers(0, len(vocab), n_edges.sum())], np.cumsum(n_edges)[:-1])
    exits = [d + np.cumsum(rng.uniform(5, 30, k)) for d, k in zip(depart, n_edges, strict=True)]
    return pd.DataFrame({
        "trip_id": [f"d{d}_v{i:07d}" for i, d in enumerate(day)],
        "date": [dt.date(2024, 3, 4) + dt.timedelta(days=int(d)) for d in day],
        "depart_s": depart, "arrival_s": [e[-1] for e in exits],
        "edges": [list(e) for e in edges], "exit_times_s": [list(e) for e in exits],
        "origin_lon": rng.uniform(-87, -86, n_trips), "origin_lat": rng.uniform(33, 34, n_trips),
        "destination_lon": rng.uniform(-87, -86, n_trips), "destination_lat": rng.uniform(33, 34, n_trips),
    })


def per_cell(series: pd.Series) -> str:
    """The digest object columns had before: ``repr`` of every cell, then pandas' hash."""
    return _digest_array(pd.util.hash_pandas_object(series.astype(object).map(_cell_text), index=False).to_numpy())


def median_s(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trips", type=int, default=420_000)
    parser.add_argument("--edges-per-trip", type=int, default=22)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "results" / "cache_keys.json")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        path = io.write_trips(Path(tmp) / "trips.parquet", trip_table(args.trips, args.edges_per_trip))
        trips = io.read_trips(path)
    columns = {c: median_s(lambda c=c: _digest_series(trips[c]), args.runs) for c in trips.columns}
    result = {
        "benchmark": "cache_keys",
        "command": "python benchmarks/bench_cache_keys.py " + " ".join(sys.argv[1:]),
        "started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "trips": len(trips), "edge_items": int(trips["edges"].map(len).sum()),
        "dtypes": {c: str(t) for c, t in trips.dtypes.items()},
        "table_s": median_s(lambda: stable_value(trips), args.runs),
        "column_s": columns,
        "per_cell_before_s": {c: median_s(lambda c=c: per_cell(trips[c]), args.runs) for c in ("trip_id", "date")},
    }
    result["speedup"] = {c: result["per_cell_before_s"][c] / columns[c] for c in ("trip_id", "date")}
    args.output.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
