"""Demand at the access edges whose queues the calibrated model does not reproduce, within the probes' sampling error.

Near capacity a few per cent of an access edge's demand decide whether it queues: on the
twins one access edge queued on four or eight days of ten, and the method's demand there,
read from 700-1,300 probe departures, was 2-10 % off the truth's by the probes' chance
alone (docs/benchmarks.md, "One access queue and the probes' sample"). Its one weekday then
queues where the probes did not wait, or not where they did, and no global supply
parameter can move one queue. The probes' own waits (`calibration.access_waits`) say which
way: where the calibrated model's mean wait to get on differs from the probes' (every
probe day's) by more than a minute and by more than twice the noise of both means
(`wait_gaps`), that edge's departures in the hours its probes queued (`focus_windows`)
move by a multiple of the sampling error of the count they were read from, 1/√n for n
probe departures, up or down; SUMO runs at the calibrated θ choose the multiple
(`correct_access_demand`). Probe vehicles are never moved.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from calibration._validate import require_columns
from calibration.access_waits import compare_access_waits
from calibration.units import HOUR_S

__all__ = ["AccessCorrection", "choose_strengths", "correct_access_demand", "focus_windows", "hourly_intervals",
           "mean_waits", "shift_access_departures", "wait_gaps"]

GAP_COLUMNS = ["edge_id", "interval", "begin_s", "end_s", "probes", "days", "days_over", "probe_mean_wait_s",
               "mean_wait_s", "direction", "noise_s", "sampling_se"]


def wait_gaps(compared: pd.DataFrame, *, over_s: float = 60.0) -> pd.DataFrame:
    """Return the access edges and intervals where a model's mean wait to get on is clearly off the probes'.

    Parameters
    ----------
    compared
        One scenario's rows of `calibration.access_waits.compare_access_waits`.
    over_s
        The smallest gap that counts, s: a wait to get on shorter than that is no queue.
        A gap must also pass twice the standard error of the difference: the probes' mean
        is over a few days of a queue that comes and goes (``daily_sd_wait_s`` / √days:
        40-70 s at the twins' main access queue) and the model's over a few SUMO seeds
        (``se_wait_s``, when the table has it).

    Returns
    -------
    DataFrame
        Its rows with a gap, ``direction`` +1 where the model waits too little (its
        departures there go up) and −1 where too long, ``noise_s`` (the gap it had to pass)
        and ``sampling_se``, the relative standard error 1/√n of the n probe departures the
        demand there was read from.
    """
    require_columns(compared, ("edge_id", "interval", "probes", "days", "probe_mean_wait_s", "mean_wait_s"),
                    "compared access waits")
    model_s = compared["mean_wait_s"].fillna(0.0)
    gap_s = compared["probe_mean_wait_s"] - model_s
    days = compared["days"].clip(lower=1).to_numpy(float)
    probe_se = (compared["daily_sd_wait_s"].fillna(0.0).to_numpy(float) / np.sqrt(days)
                if "daily_sd_wait_s" in compared.columns else np.zeros(len(compared)))
    model_se = (compared["se_wait_s"].fillna(0.0).to_numpy(float) if "se_wait_s" in compared.columns
                else np.zeros(len(compared)))
    noise_s = pd.Series(np.maximum(over_s, 2.0 * np.hypot(probe_se, model_se)), index=compared.index)
    rows = compared[(gap_s.abs() > noise_s) & (compared["probes"] > 0)].copy()
    rows["mean_wait_s"] = model_s[rows.index]
    rows["direction"] = np.sign(gap_s[rows.index]).astype(int)
    rows["noise_s"] = noise_s[rows.index]
    rows["sampling_se"] = 1.0 / np.sqrt(rows["probes"].to_numpy(float))
    return rows[GAP_COLUMNS].reset_index(drop=True)


def hourly_intervals(intervals_s: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Return the whole hours that cover ``intervals_s``, for `focus_windows`' probe table."""
    first = int(np.floor(intervals_s[0][0] / HOUR_S))
    last = int(np.ceil(intervals_s[-1][1] / HOUR_S))
    return [(h * HOUR_S, (h + 1) * HOUR_S) for h in range(first, last)]


def focus_windows(gaps: pd.DataFrame, probes_hourly: pd.DataFrame, *, over_s: float = 60.0) -> pd.DataFrame:
    """Return the gaps, each with the hours of its interval in which the probes queued there.

    A queue to get on lasts an hour or two of a four-hour interval: on the jam twin the
    probes' mean wait at its PM access queue was 62, 702 and 677 s at 16, 17 and 18 h and
    under 10 s at 15 h. Departures moved over the whole interval thin out where they
    matter; the window is the span from the first to the last hour whose probes waited over
    ``over_s`` on average, the whole interval where none did. ``sampling_se`` is then over the
    probe departures in the window (fewer: a larger share may move, in fewer hours).

    Parameters
    ----------
    gaps
        `wait_gaps`' rows.
    probes_hourly
        `calibration.access_waits.access_waits` of the probe trips over hourly intervals.
    """
    windows = []
    for gap in gaps.itertuples(index=False):
        hours = probes_hourly[(probes_hourly["edge_id"] == gap.edge_id) & (probes_hourly["begin_s"] >= gap.begin_s)
                              & (probes_hourly["end_s"] <= gap.end_s)]
        queued = hours[hours["mean_wait_s"] > over_s]
        if len(queued):
            begin_s, end_s = float(queued["begin_s"].min()), float(queued["end_s"].max())
            n = int(hours.loc[(hours["begin_s"] >= begin_s) & (hours["end_s"] <= end_s), "probes"].sum())
        else:
            begin_s, end_s, n = float(gap.begin_s), float(gap.end_s), int(gap.probes)
        windows.append((begin_s, end_s, n))
    frame = pd.DataFrame(windows, columns=["window_begin_s", "window_end_s", "window_probes"], index=gaps.index)
    focused = pd.concat([gaps, frame], axis=1)
    focused["sampling_se"] = 1.0 / np.sqrt(focused["window_probes"].clip(lower=1).to_numpy(float))
    return focused


def shift_access_departures(vehicles: pd.DataFrame, gaps: pd.DataFrame, strength: float | Sequence[float], *,
                            seed: int = 0, jitter_s: float = 60.0) -> pd.DataFrame:
    """Return the weekday's vehicles with each gap's access departures moved by ``strength`` sampling errors.

    At each gap (`wait_gaps`) the vehicles other than probes departing from its edge in its
    window (`focus_windows`; without one, its interval) are counted, n;
    ``round(strength × sampling_se × n)`` of them are copied (the model waits too little) or
    left out (too long). A copy drives its original's route,
    ``jitter_s`` either way of its departure (within the window), id ``<original>_a<k>``.
    Which vehicles is drawn from ``seed`` and the gap alone, so a gap moves the same way
    whatever the other gaps do. The result is sorted by departure, as a route file is.

    Parameters
    ----------
    vehicles
        The demand's vehicles: ``vehicle_id``, ``depart_s``, ``edges``, ``is_probe``
        (`calibration.demand.Demand.vehicles`).
    gaps
        `wait_gaps`' rows to act on.
    strength
        Sampling errors to move by: one for every gap, or one per gap (0 leaves it).
    """
    require_columns(vehicles, ("vehicle_id", "depart_s", "edges", "is_probe"), "vehicles")
    strengths = np.broadcast_to(np.asarray(strength, dtype=float), (len(gaps),))
    first = vehicles["edges"].map(lambda e: e[0] if len(e) else None).to_numpy()
    depart_s = vehicles["depart_s"].to_numpy(float)
    movable = ~vehicles["is_probe"].to_numpy(bool)
    dropped = np.zeros(len(vehicles), dtype=bool)
    copies = []
    windows = (gaps[["window_begin_s", "window_end_s"]] if "window_begin_s" in gaps.columns
               else gaps[["begin_s", "end_s"]]).to_numpy(float)
    for gap, times, (begin_s, end_s) in zip(gaps.itertuples(index=False), strengths, windows, strict=True):
        at = np.flatnonzero(movable & (first == gap.edge_id) & (depart_s >= begin_s) & (depart_s < end_s))
        k = int(round(times * gap.sampling_se * len(at)))
        if k <= 0 or not len(at):
            continue
        rng = np.random.default_rng([seed, zlib.crc32(str(gap.edge_id).encode()), int(gap.interval)])
        if gap.direction < 0:
            dropped[rng.choice(at, size=min(k, len(at)), replace=False)] = True
            continue
        picked = rng.choice(at, size=k, replace=k > len(at))
        copy = vehicles.iloc[picked].copy()
        moved_s = copy["depart_s"].to_numpy(float) + rng.uniform(-jitter_s, jitter_s, k)
        copy["depart_s"] = np.clip(moved_s, begin_s, np.nextafter(end_s, begin_s))
        copy["vehicle_id"] = [f"{vid}_a{j}" for j, vid in enumerate(copy["vehicle_id"])]
        copies.append(copy)
    shifted = pd.concat([vehicles[~dropped], *copies], ignore_index=True)
    return shifted.sort_values("depart_s", kind="stable").reset_index(drop=True)


def choose_strengths(gaps: pd.DataFrame, waits_by_strength: Mapping[float, Sequence[pd.DataFrame]]) -> np.ndarray:
    """Return, per gap, the strength whose runs' mean wait to get on comes nearest the probes'.

    Parameters
    ----------
    gaps
        `wait_gaps`' rows.
    waits_by_strength
        Strength → the `calibration.access_waits.model_access_waits` tables of its SUMO runs
        (one per seed; their mean wait is read), strength 0 the unmoved demand's. Where two
        strengths come as near, the smaller is kept.
    """
    strengths = sorted(waits_by_strength)
    distance = np.full((len(gaps), len(strengths)), np.inf)
    for j, strength in enumerate(strengths):
        distance[:, j] = np.abs(_mean_wait_at(gaps, waits_by_strength[strength])
                                - gaps["probe_mean_wait_s"].to_numpy(float))
    return np.asarray(strengths, dtype=float)[np.argmin(distance, axis=1)] if len(gaps) else np.zeros(0)


# One batch of SUMO runs: (vehicles, seed) each → its model_access_waits table.
WaitRuns = Callable[[Sequence[tuple[pd.DataFrame, int]]], Sequence[pd.DataFrame]]


@dataclass(frozen=True)
class AccessCorrection:
    """The weekday's demand after the access correction, and what it did.

    Attributes
    ----------
    vehicles
        The corrected demand's vehicles (the input's where nothing moved).
    gaps
        `wait_gaps`' rows with ``strength`` (sampling errors chosen, 0: left), ``moved``
        (vehicles added, negative: left out) and ``wait_s_<strength>`` (the mean wait of
        each strength's runs).
    strengths
        The strengths tried, 0 first.
    """

    vehicles: pd.DataFrame
    gaps: pd.DataFrame
    strengths: tuple[float, ...]

    @property
    def moved(self) -> bool:
        """Whether any departure moved."""
        return bool(len(self.gaps)) and bool((self.gaps["moved"] != 0).any())


def correct_access_demand(vehicles: pd.DataFrame, probes: pd.DataFrame, run_waits: WaitRuns, *,
                          seeds: Sequence[int], base_waits: Sequence[pd.DataFrame],
                          strengths: Sequence[float] = (1.0, 2.0), over_s: float = 60.0,
                          probes_hourly: pd.DataFrame | None = None, seed: int = 0) -> AccessCorrection:
    """Return the demand with each gap's departures moved by the strength that brings its wait nearest the probes'.

    The gaps are where the unmoved demand's runs (``base_waits``, their mean) wait a minute
    or more longer or shorter than the probes (`wait_gaps`). Every strength is tried on all
    gaps at once, one SUMO run per seed (``run_waits``, one batch); each gap then keeps its
    own nearest strength, 0 (the unmoved runs, at the same ``seeds``) included. The gaps sit
    at different access edges, so one gap's choice changes little of another's; the
    evaluation's run of the result is the check.

    Parameters
    ----------
    vehicles
        As for `shift_access_departures`.
    probes
        Where every probe day's probes waited to get on (`calibration.access_waits.access_waits`).
    run_waits
        Runs SUMO on each (vehicles, seed) at the calibrated θ and returns each run's
        `calibration.access_waits.model_access_waits` table.
    seeds, base_waits
        The seeds of the runs and the unmoved demand's tables at them.
    strengths
        The multiples of the sampling error to try (beside 0).
    over_s
        As for `wait_gaps`.
    probes_hourly
        The probes' waits over hourly intervals: each gap moves only the hours its probes
        queued in (`focus_windows`); None moves the whole interval.
    seed
        Draws which vehicles move (`shift_access_departures`).
    """
    tried = tuple(sorted({0.0, *map(float, strengths)}))
    gaps = wait_gaps(compare_access_waits(probes, {"model": mean_waits(base_waits)}), over_s=over_s)
    if probes_hourly is not None:
        gaps = focus_windows(gaps, probes_hourly, over_s=over_s)
    if not len(gaps):
        return AccessCorrection(vehicles, gaps.assign(strength=[], moved=[]), tried)
    shifted = {s: shift_access_departures(vehicles, gaps, s, seed=seed) for s in tried if s}
    batch = [(shifted[s], k) for s in tried if s for k in seeds]
    tables = list(run_waits(batch))
    waits: dict[float, Sequence[pd.DataFrame]] = {0.0: list(base_waits)}
    for j, s in enumerate(t for t in tried if t):
        waits[s] = tables[j * len(seeds):(j + 1) * len(seeds)]
    chosen = choose_strengths(gaps, waits)
    corrected = shift_access_departures(vehicles, gaps, chosen.tolist(), seed=seed)
    table = gaps.assign(strength=chosen, moved=[_moved(vehicles, corrected, g) for g in gaps.itertuples()])
    for s, runs in waits.items():
        table[f"wait_s_{s:g}"] = _mean_wait_at(gaps, runs)
    return AccessCorrection(corrected, table, tried)


def mean_waits(tables: Sequence[pd.DataFrame]) -> pd.DataFrame:
    """Return several runs' `model_access_waits` tables as one: per edge and interval the runs' mean wait.

    An edge and interval missing from a run (none of its vehicles left there) counts as no
    wait in it. ``se_wait_s`` is the standard error of the mean wait over the runs (0 for one).
    """
    keys = ["edge_id", "interval"]
    frames = [t.set_index(keys)[["vehicles", "mean_wait_s", "p90_wait_s", "wait_h"]] for t in tables]
    index = frames[0].index
    for frame in frames[1:]:
        index = index.union(frame.index)
    stacked = [f.reindex(index).fillna(0.0) for f in frames]
    mean = sum(stacked[1:], stacked[0]) / len(stacked)
    waits = np.column_stack([f["mean_wait_s"].to_numpy(float) for f in stacked])
    mean["se_wait_s"] = (waits.std(axis=1, ddof=1) / np.sqrt(len(stacked)) if len(stacked) > 1
                         else np.zeros(len(mean)))
    return mean.reset_index()


def _mean_wait_at(gaps: pd.DataFrame, tables: Sequence[pd.DataFrame]) -> np.ndarray:
    """Return the runs' mean wait at each gap's edge and interval (no vehicle left there: no wait)."""
    keys = pd.MultiIndex.from_arrays([gaps["edge_id"], gaps["interval"]])
    return np.mean([t.set_index(["edge_id", "interval"])["mean_wait_s"].reindex(keys).fillna(0.0).to_numpy(float)
                    for t in tables], axis=0)


def _moved(before: pd.DataFrame, after: pd.DataFrame, gap) -> int:
    """Return how many vehicles more depart from the gap's edge in its interval after than before."""
    def count(frame: pd.DataFrame) -> int:
        first = frame["edges"].map(lambda e: e[0] if len(e) else None)
        inside = (frame["depart_s"] >= gap.begin_s) & (frame["depart_s"] < gap.end_s)
        return int(((first == gap.edge_id) & inside).sum())
    return count(after) - count(before)
