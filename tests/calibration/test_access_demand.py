"""The access correction: which gaps, how many vehicles move, which strength is kept (known answers)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration.access_demand import (
    choose_strengths,
    correct_access_demand,
    focus_windows,
    hourly_intervals,
    mean_waits,
    shift_access_departures,
    wait_gaps,
)

INTERVAL = (3600.0, 7200.0)


def _compared(rows: list[tuple[str, int, float, float]]) -> pd.DataFrame:
    """compare_access_waits-like rows: edge, probes, the probes' mean wait, the model's (NaN: none left there)."""
    return pd.DataFrame({"scenario": "Calibrated", "edge_id": [r[0] for r in rows], "interval": 1,
                         "begin_s": INTERVAL[0], "end_s": INTERVAL[1], "probes": [r[1] for r in rows], "days": 10,
                         "days_over": 5, "probe_mean_wait_s": [r[2] for r in rows],
                         "mean_wait_s": [r[3] for r in rows]})


def test_a_gap_must_pass_the_noise_of_the_probes_days_and_of_the_models_seeds():
    compared = _compared([("a", 400, 300.0, 200.0), ("b", 400, 300.0, 200.0), ("c", 400, 300.0, 200.0)])
    # a: days' means spread 158 s → 50 s standard error over 10 days; b: 95 s (30 s) and the
    # model's 40 s over its seeds → 2 × 50 s; c: 63 s (20 s) alone → a minute still
    compared["daily_sd_wait_s"] = [50.0 * np.sqrt(10), 30.0 * np.sqrt(10), 20.0 * np.sqrt(10)]
    compared["se_wait_s"] = [0.0, 40.0, 0.0]
    gaps = wait_gaps(compared)
    assert gaps["edge_id"].tolist() == ["c"]  # a and b: 100 s is no more than twice their noise
    assert gaps["noise_s"].tolist() == [60.0]
    assert wait_gaps(compared.assign(probe_mean_wait_s=301.0))["edge_id"].tolist() == ["a", "b", "c"]
    assert wait_gaps(compared.assign(probe_mean_wait_s=301.0))["noise_s"].tolist() == pytest.approx(
        [100.0, 100.0, 60.0])


def test_the_window_is_the_hours_the_probes_queued_in_and_its_own_sampling_error():
    gaps = wait_gaps(_compared([("a", 400, 300.0, 100.0), ("b", 400, 300.0, 100.0)]))
    hourly = pd.DataFrame({"edge_id": ["a", "a", "a", "b"], "begin_s": [0.0, 3600.0, 5400.0, 3600.0],
                           "end_s": [3600.0, 5400.0, 7200.0, 7200.0], "probes": [50, 100, 150, 400],
                           "mean_wait_s": [500.0, 400.0, 10.0, 20.0]})
    # a: of its half hours inside the interval (3,600-7,200 s) the first queued, with 100 probes
    # (the one before the interval does not count); b: none queued, the whole interval
    focused = focus_windows(gaps, hourly)
    assert focused[["window_begin_s", "window_end_s", "window_probes"]].values.tolist() == [
        [3600.0, 5400.0, 100], [3600.0, 7200.0, 400]]
    assert focused["sampling_se"].tolist() == pytest.approx([0.1, 0.05])
    assert hourly_intervals([(0.0, 7 * 3600.0), (7 * 3600.0, 22.5 * 3600.0)])[-1] == (22 * 3600.0, 23 * 3600.0)
    assert len(hourly_intervals([(0.0, 7 * 3600.0), (7 * 3600.0, 24 * 3600.0)])) == 24


def test_only_the_window_moves():
    vehicles = _vehicles()
    gaps = wait_gaps(_compared([("a", 400, 300.0, 100.0)])).assign(
        window_begin_s=INTERVAL[0], window_end_s=INTERVAL[0] + 900.0, sampling_se=0.1)  # the first 100 at a
    shifted = shift_access_departures(vehicles, gaps, 2.0, seed=0)
    copies = shifted[shifted["vehicle_id"].str.contains("_a")]
    assert len(copies) == 20 and copies["depart_s"].between(INTERVAL[0], INTERVAL[0] + 900.0, inclusive="left").all()


def _vehicles(n_at_a: int = 400, n_probes_at_a: int = 30) -> pd.DataFrame:
    """Vehicles departing from a (in the interval and before it) and from b, some of them probes."""
    rows = [(f"v{i}", INTERVAL[0] + 9.0 * i, ["a", "x"], False) for i in range(n_at_a)]
    rows += [(f"probe_{i}", INTERVAL[0] + 100.0 * i, ["a", "y"], True) for i in range(n_probes_at_a)]
    rows += [(f"early{i}", 100.0 + i, ["a"], False) for i in range(50)]
    rows += [(f"b{i}", INTERVAL[0] + 20.0 * i, ["b"], False) for i in range(100)]
    frame = pd.DataFrame(rows, columns=["vehicle_id", "depart_s", "edges", "is_probe"])
    return frame.sort_values("depart_s", kind="stable").reset_index(drop=True)


def test_gaps_are_a_minute_or_more_either_way_with_the_counts_sampling_error():
    compared = _compared([("a", 400, 300.0, 100.0), ("b", 900, 20.0, 150.0), ("c", 100, 70.0, 30.0),
                          ("d", 100, 90.0, float("nan"))])
    gaps = wait_gaps(compared)
    assert gaps["edge_id"].tolist() == ["a", "b", "d"]  # c: 40 s apart
    assert gaps["direction"].tolist() == [1, -1, 1]
    assert gaps["sampling_se"].tolist() == pytest.approx([1 / 20, 1 / 30, 1 / 10])
    assert gaps.loc[2, "mean_wait_s"] == 0.0  # no vehicle left d: no wait
    assert wait_gaps(compared, over_s=250.0)["edge_id"].tolist() == []


def test_raising_copies_that_many_of_the_edges_own_departures_and_never_a_probe():
    vehicles = _vehicles()
    gaps = wait_gaps(_compared([("a", 400, 300.0, 100.0)]))  # se 1/20
    shifted = shift_access_departures(vehicles, gaps, 2.0, seed=1)
    copies = shifted[shifted["vehicle_id"].str.contains("_a")]
    assert len(copies) == round(2.0 * 0.05 * 400) == 40  # of the 400 in the interval, probes and earlier ones apart
    assert copies["vehicle_id"].str.startswith("v").all() and copies["vehicle_id"].is_unique
    assert copies["depart_s"].between(*INTERVAL, inclusive="left").all()
    original = vehicles.set_index("vehicle_id")["depart_s"]
    moved = copies["depart_s"].to_numpy() - original[copies["vehicle_id"].str.split("_a").str[0]].to_numpy()
    assert np.abs(moved).max() <= 60.0
    assert copies["edges"].map(list).eq(pd.Series([["a", "x"]] * len(copies), index=copies.index)).all()
    assert shifted["depart_s"].is_monotonic_increasing and len(shifted) == len(vehicles) + 40
    assert shift_access_departures(vehicles, gaps, 0.0).equals(vehicles)


def test_lowering_leaves_out_that_many_and_each_gap_moves_alike_whatever_the_others_do():
    vehicles = _vehicles()
    both = wait_gaps(_compared([("a", 400, 300.0, 100.0), ("b", 100, 10.0, 200.0)]))  # b: lower, se 1/10
    shifted = shift_access_departures(vehicles, both, [1.0, 2.0], seed=3)
    at_b = shifted["edges"].map(lambda e: e[0] == "b")
    assert at_b.sum() == 100 - round(2.0 * 0.1 * 100) == 80
    assert shifted["is_probe"].sum() == vehicles["is_probe"].sum()
    alone = shift_access_departures(vehicles, both.iloc[[0]], 1.0, seed=3)
    copies = set(shifted.loc[shifted["vehicle_id"].str.contains("_a"), "vehicle_id"])
    assert copies == set(alone.loc[alone["vehicle_id"].str.contains("_a"), "vehicle_id"]) and len(copies) == 20


def test_the_strength_nearest_the_probes_wait_is_kept_the_smaller_on_a_tie():
    gaps = wait_gaps(_compared([("a", 400, 300.0, 100.0), ("b", 100, 10.0, 200.0)]))

    def table(a: float, b: float) -> pd.DataFrame:
        return pd.DataFrame({"edge_id": ["a", "b"], "interval": 1, "vehicles": 100, "mean_wait_s": [a, b],
                             "p90_wait_s": 0.0, "wait_h": 0.0})

    # a: 100 → 200/260 (two seeds, 230) → 280; b: 200 → 10 → 10 (tie between 1 and 2)
    waits = {0.0: [table(100.0, 200.0)], 1.0: [table(200.0, 10.0), table(260.0, 10.0)],
             2.0: [table(280.0, 10.0)]}
    assert choose_strengths(gaps, waits).tolist() == [2.0, 1.0]
    assert mean_waits(waits[1.0]).set_index("edge_id")["mean_wait_s"].tolist() == [230.0, 10.0]


def test_correction_runs_every_strength_at_once_and_keeps_each_gaps_nearest():
    # a stand-in for SUMO: the wait at a grows by 4 s per vehicle departing there beyond 400, b never queues
    vehicles = _vehicles()
    probes = pd.DataFrame({"edge_id": ["a", "b"], "interval": 1, "begin_s": INTERVAL[0], "end_s": INTERVAL[1],
                           "probes": [400, 100], "days": 10, "days_over": [10, 0], "mean_wait_s": [250.0, 5.0],
                           "p90_wait_s": 0.0, "probe_wait_h": 1.0})

    def waits_of(frame: pd.DataFrame, seed: int) -> pd.DataFrame:
        first = frame["edges"].str[0]
        inside = frame["depart_s"].between(*INTERVAL, inclusive="left")
        at_a = int(((first == "a") & inside).sum())
        return pd.DataFrame({"edge_id": ["a", "b"], "interval": 1, "vehicles": [at_a, 100],
                             "mean_wait_s": [10.0 + 4.0 * max(at_a - 400, 0) + seed, 5.0], "p90_wait_s": 0.0,
                             "wait_h": 0.0})

    calls = []

    def run_waits(batch):
        calls.append(len(batch))
        return [waits_of(frame, seed) for frame, seed in batch]

    base = [waits_of(vehicles, s) for s in (0, 1)]  # 430 at a (30 probes): 130.5 s against the probes' 250
    result = correct_access_demand(vehicles, probes, run_waits, seeds=[0, 1], base_waits=base, seed=0)
    assert calls == [4]  # strengths 1 and 2, two seeds each, one batch
    (gap,) = result.gaps.itertuples()  # b: the model waits as the probes do
    # +20 vehicles (1 se of 400): 210.5 s, 39.5 s off the probes; +40: 290.5 s, 40.5 s off
    assert (gap.edge_id, gap.direction, gap.strength, gap.moved) == ("a", 1, 1.0, 20)
    assert result.gaps[["wait_s_0", "wait_s_1", "wait_s_2"]].iloc[0].tolist() == [130.5, 210.5, 290.5]
    assert result.moved and len(result.vehicles) == len(vehicles) + 20
    further = correct_access_demand(vehicles, probes.assign(mean_wait_s=[300.0, 5.0]), run_waits, seeds=[0, 1],
                                    base_waits=base, seed=0)
    assert further.gaps["strength"].tolist() == [2.0] and further.gaps["moved"].tolist() == [40]
    # within a minute of the probes: no gap, no SUMO run
    calls.clear()
    level = correct_access_demand(vehicles, probes.assign(mean_wait_s=[180.0, 5.0]), run_waits, seeds=[0, 1],
                                  base_waits=base)
    assert not level.moved and level.vehicles is vehicles and calls == []
