"""Whether the probes and the counts tell one story: the implied penetration rate.

On a counted link, the probe trips that entered it in a count window, per observed
day, divided by the count is the share of its vehicles the probes are — the
penetration rate the counts imply there. Against the configured ``penetration_rate``
a link 10 × off is a count in the wrong unit (per hour against per window, a week
against a day), the count of another edge, or a probe sample that misses that road;
an interval far from the others is a count or probe feed with a gap. These are not
errors (the method can run), but a modeller wants to hear of them before a run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

# A link or interval is named when its implied rate is this many times off (either way).
OFF_FACTOR = 3.0
# ... and only when the configured rate expects this many probe entries there in all days
# (or this many were seen): below it, a few probes more or less are sampling noise.
MIN_EXPECTED_ENTRIES = 10.0


@dataclass(frozen=True)
class PenetrationCheck:
    """The probes' implied penetration rate per counted link and per interval.

    Attributes
    ----------
    links
        Per counted link ``edge_id``, ``count`` (vehicles per day in its windows),
        ``probe_entries`` (per day), ``implied_rate``, ``configured_rate``, ``ratio``
        (implied ÷ configured), ``flagged``.
    intervals
        The same per time-of-day interval (``label``), over every counted link.
    warnings
        One sentence per flagged link or interval.
    """

    links: pd.DataFrame
    intervals: pd.DataFrame
    warnings: list[str] = field(default_factory=list)


def probe_entries(trips: pd.DataFrame, edge_ids: set[str]) -> pd.DataFrame:
    """Return ``edge_id``, ``entry_s``, ``date`` of every probe entry into one of ``edge_ids``.

    A trip enters its first edge at ``depart_s`` and each later edge when it left the one
    before (``exit_times_s``); without exit times every entry is taken at ``depart_s``.
    """
    edges = pa.chunked_array(trips["edges"].array.__arrow_array__()) if isinstance(
        trips["edges"].dtype, pd.ArrowDtype) else pa.chunked_array([pa.array(list(trips["edges"]))])
    n_edges = pc.list_value_length(edges).to_numpy().astype(np.int64)
    flat = pc.list_flatten(edges)
    row_of = np.repeat(np.arange(len(trips)), n_edges)
    depart = trips["depart_s"].to_numpy(dtype=float)
    entry = depart[row_of].copy()
    if "exit_times_s" in trips.columns:
        exits_col = trips["exit_times_s"]
        exits = (pa.chunked_array(exits_col.array.__arrow_array__()) if isinstance(exits_col.dtype, pd.ArrowDtype)
                 else pa.chunked_array([pa.array(list(exits_col))]))
        exit_s = pc.list_flatten(exits).to_numpy(zero_copy_only=False).astype(float)
        # the first edge of each trip keeps depart_s; every other edge is entered at the previous exit
        first = np.zeros(len(row_of), dtype=bool)
        starts = np.concatenate([[0], np.cumsum(n_edges)[:-1]])[n_edges > 0]
        first[starts] = True
        entry[~first] = exit_s[np.flatnonzero(~first) - 1]
    keep = pc.is_in(flat, value_set=pa.array(sorted(edge_ids), pa.string())).to_numpy(zero_copy_only=False)
    return pd.DataFrame({
        "edge_id": flat.filter(pa.array(keep)).to_numpy(zero_copy_only=False),
        "entry_s": entry[keep],
        "date": trips["date"].to_numpy()[row_of[keep]],
    })


def check_penetration(trips: pd.DataFrame, counts: pd.DataFrame, rates: list[float],
                      intervals_s: list[tuple[float, float]]) -> PenetrationCheck:
    """Return the implied penetration rate of the probes on each counted link and interval."""
    n_days = max(int(trips["date"].nunique()), 1)
    counts = counts.reset_index(drop=True)
    ends = np.array([end for _, end in intervals_s])
    mid_s = (counts["begin_s"].to_numpy() + counts["end_s"].to_numpy()) / 2
    interval_of = np.minimum(np.searchsorted(ends, mid_s, side="right"), len(intervals_s) - 1)
    rate = np.asarray(rates, dtype=float)[interval_of]
    entries = probe_entries(trips, set(counts["edge_id"]))
    # The probe entries of each count window: per edge, the windows sorted by begin.
    seen = np.zeros(len(counts))
    for edge_id, rows in counts.groupby("edge_id").groups.items():
        times = np.sort(entries.loc[entries["edge_id"] == edge_id, "entry_s"].to_numpy())
        window = counts.loc[rows]
        seen[np.asarray(rows)] = (np.searchsorted(times, window["end_s"].to_numpy(), side="left")
                                  - np.searchsorted(times, window["begin_s"].to_numpy(), side="left"))
    frame = pd.DataFrame({"edge_id": counts["edge_id"], "interval": interval_of, "count": counts["count"],
                          "expected": counts["count"] * rate, "probe_entries": seen / n_days})
    links = _rates(frame.groupby("edge_id", sort=True), n_days)
    by_interval = _rates(frame.groupby("interval", sort=True), n_days)
    by_interval.insert(0, "label", [_label(intervals_s[i]) for i in by_interval.index])
    # An interval is far from the rest when its ratio is far from the median of the others'.
    enough = by_interval["flagged_eligible"]
    typical = float(by_interval.loc[enough, "ratio"].median()) if enough.any() else float("nan")
    by_interval["relative_to_rest"] = by_interval["ratio"] / typical
    by_interval["flagged"] = enough & ~by_interval["relative_to_rest"].between(1 / OFF_FACTOR, OFF_FACTOR)
    warnings = [
        f"counted link {edge_id}: the probes are {row.implied_rate:.2%} of its count "
        f"({row.probe_entries:.1f} probe entries per day against {row['count']:.0f} counted vehicles), "
        f"{_times(row.ratio)} the configured penetration_rate ({row.configured_rate:.2%}); check its "
        f"count's unit and window, and its edge_id"
        for edge_id, row in links[links["flagged"]].iterrows()
    ]
    warnings += [
        f"interval {row.label}: the probes are {row.implied_rate:.2%} of the counts on counted links, "
        f"{_times(row.relative_to_rest)} the other intervals' (configured {row.configured_rate:.2%}); "
        f"check the counts and probes of that time of day, or give penetration_rate per interval"
        for _, row in by_interval[by_interval["flagged"]].iterrows()
    ]
    return PenetrationCheck(links=links.drop(columns="flagged_eligible").reset_index(),
                            intervals=by_interval.drop(columns="flagged_eligible").reset_index(drop=True),
                            warnings=warnings)


def _rates(groups, n_days: int) -> pd.DataFrame:
    """Return count, probe entries, implied and configured rate and their ratio per group."""
    table = groups[["count", "expected", "probe_entries"]].sum()
    table["implied_rate"] = table["probe_entries"] / table["count"].where(table["count"] > 0)
    table["configured_rate"] = table["expected"] / table["count"].where(table["count"] > 0)
    table["ratio"] = table["implied_rate"] / table["configured_rate"]
    # In all observed days, enough probe entries expected or seen to read the ratio.
    table["flagged_eligible"] = ((np.maximum(table["expected"], table["probe_entries"]) * n_days
                                  >= MIN_EXPECTED_ENTRIES) & table["ratio"].notna())
    table["flagged"] = table["flagged_eligible"] & ~table["ratio"].between(1 / OFF_FACTOR, OFF_FACTOR)
    return table.drop(columns="expected")


def _times(ratio: float) -> str:
    if ratio >= 1:
        return f"{ratio:.1f} × more than"
    return f"{1 / ratio:.1f} × less than" if ratio > 0 else "none against"


def _label(interval: tuple[float, float]) -> str:
    begin, end = (int(round(t / 3600)) for t in interval)
    return f"{begin:02d}:00-{end:02d}:00"
