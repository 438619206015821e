"""The minor-link delay read from off-peak traversals: constructed trips, and SUMO meso runs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.junction_delay import least_absolute_deviations, minor_link_delay, signal_delay
from calibration.simulation import run_simulation

H = 3600.0
LIMIT_MPS = 10.0


def constructed(penalty_s: float, *, speed_factor: float = 0.9, fixed_s: float = 1.0, seed: int = 0,
                n_edges: int = 12, per_group: int = 15) -> tuple[pd.DataFrame, pd.DataFrame, set]:
    """Trips over edges x0.. left by a major turn (to "M") or a minor one (to "m"), off-peak and in the peak.

    An interior traversal takes length / (limit × speed factor) + fixed_s (+ penalty_s when
    left by the minor turn), with a spread of 0.5 s; peak traversals take 30 s more.
    """
    rng = np.random.default_rng(seed)
    lengths = np.linspace(40.0, 150.0, n_edges)
    ids = [f"x{i}" for i in range(n_edges)]
    edges = pd.DataFrame({"length_m": [*lengths, 50.0, 50.0, 50.0, 200.0],
                          "speed_limit_mps": LIMIT_MPS, "signalised": [False] * (n_edges + 3) + [True]},
                         index=pd.Index([*ids, "s", "M", "m", "sig"], name="edge_id"))
    rows = []
    for i, edge in enumerate(ids):
        for turn in ("M", "m"):
            for k in range(per_group):
                for start_s in (23 * H, 8 * H):  # off-peak, then peak (30 s slower, never read)
                    time_s = (lengths[i] / (LIMIT_MPS * speed_factor) + fixed_s + rng.normal(0, 0.5)
                              + (penalty_s if turn == "m" else 0.0) + (30.0 if start_s == 8 * H else 0.0))
                    enter_s = start_s + 60 * k
                    rows.append({"trip_id": f"{edge}{turn}{k}-{start_s:.0f}", "edges": ["s", edge, turn],
                                 "exit_times_s": [enter_s, enter_s + time_s, enter_s + time_s + 5]})
    # a signal approach left by a minor turn with a long red: the signal penalty's, not read
    for k in range(per_group):
        enter_s = 23 * H + 60 * k
        rows.append({"trip_id": f"sig{k}", "edges": ["s", "sig", "m"],
                     "exit_times_s": [enter_s, enter_s + 60.0, enter_s + 65.0]})
    return pd.DataFrame(rows), edges, {(edge, "m") for edge in [*ids, "sig"]}


def test_the_penalty_is_read_apart_from_the_speed_factor_and_a_fixed_time():
    trips, edges, minor = constructed(0.7)
    delay = minor_link_delay(trips, edges, minor)
    assert delay.penalty_s == pytest.approx(0.7, abs=0.15)
    assert delay.pace == pytest.approx(1 / 0.9, rel=0.03)
    assert delay.intercept_s == pytest.approx(1.0, abs=0.3)
    # every edge of the chain read for each kind of turn; edges crossed in under 3 s at
    # their limit (s, M, m: first and last edges anyway) and the signal approach are not
    assert (delay.n_minor, delay.n_major) == (12, 12)
    assert "sig" not in set(delay.groups["edge_id"])
    assert set(delay.groups.columns) == {"edge_id", "minor", "observations", "median_s", "time_at_limit_s",
                                         "residual_s"}
    assert (delay.groups["observations"] == 15).all()
    # no penalty: none read
    assert minor_link_delay(*constructed(0.0)).penalty_s == pytest.approx(0.0, abs=0.15)


def signalised(tls_penalty: float, *, n_turns: int = 8, seed: int = 1) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Off-peak crossings of signal approaches q0.. (100 m at 10 m/s), each with its own wait for the red.

    A crossing takes 100 / (10 × 0.9) + 1 s + a red wait drawn as a random arrival meets it
    (uniform over a 60 s cycle with a red of 6 × (i + 2) s, scaled by ``tls_penalty``).
    """
    rng = np.random.default_rng(seed)
    ids = [f"q{i}" for i in range(n_turns)]
    edges = pd.DataFrame({"length_m": [100.0] * n_turns + [50.0, 50.0], "speed_limit_mps": LIMIT_MPS,
                          "signalised": [True] * n_turns + [False, False]},
                         index=pd.Index([*ids, "s", "out"], name="edge_id"))
    cycle_s, waits, rows = 60.0, {}, []
    for i, edge in enumerate(ids):
        red_s = 6.0 * (i + 2)
        waits[(edge, "out")] = red_s**2 / (2 * cycle_s)
        for k in range(400):
            arrival_s = rng.uniform(0, cycle_s)
            wait_s = max(red_s - arrival_s, 0.0)  # red first in the cycle: its rest
            time_s = 100.0 / (LIMIT_MPS * 0.9) + 1.0 + tls_penalty * wait_s
            enter_s = 23 * H + 20 * k
            rows.append({"trip_id": f"{edge}-{k}", "edges": ["s", edge, "out"],
                         "exit_times_s": [enter_s, enter_s + time_s, enter_s + time_s + 5]})
    return pd.DataFrame(rows), edges, waits


def test_the_signal_penalty_is_the_extra_time_over_the_wait_for_the_red():
    from calibration.junction_delay import MinorLinkDelay

    # the pace and fixed time of the edges off signals, as the minor-link fit reads them
    fit = MinorLinkDelay(penalty_s=0.0, pace=1 / 0.9, intercept_s=1.0, groups=pd.DataFrame())
    for penalty in (0.5, 1.0):
        trips, edges, waits = signalised(penalty)
        delay = signal_delay(trips, edges, waits, fit)
        assert delay.penalty == pytest.approx(penalty, rel=0.1), delay.groups
        assert len(delay.groups) == 8 and (delay.groups["observations"] == 400).all()
    # too few turns read: none; a turn whose red wait is short is not read (waits 1.2, 2.7, 4.8, 7.5 s)
    trips, edges, waits = signalised(0.5, n_turns=4)
    assert np.isnan(signal_delay(trips, edges, waits, fit).penalty)
    assert len(signal_delay(trips, edges, waits, fit).groups) == 4
    assert len(signal_delay(trips, edges, waits, fit, min_red_wait_s=3.0).groups) == 2
    assert signal_delay(trips, edges, waits, fit, min_groups=2).penalty == pytest.approx(0.5, rel=0.1)
    # without the minor-link fit (too few edges off signals) or without signals: none
    unread = MinorLinkDelay(penalty_s=np.nan, pace=np.nan, intercept_s=np.nan, groups=pd.DataFrame())
    assert np.isnan(signal_delay(trips, edges, waits, unread).penalty)
    assert np.isnan(signal_delay(trips, edges, {}, fit).penalty)


def test_too_few_edges_of_a_kind_give_no_penalty():
    trips, edges, minor = constructed(0.7, n_edges=4)
    delay = minor_link_delay(trips, edges, minor)
    assert np.isnan(delay.penalty_s) and np.isnan(delay.groups["residual_s"]).all()
    assert delay.n_minor == 4
    # and too few traversals per edge: none read
    trips, edges, minor = constructed(0.7, per_group=9)
    assert minor_link_delay(trips, edges, minor).groups.empty


def test_bad_options_and_inputs_are_refused():
    trips, edges, minor = constructed(0.7, n_edges=5)
    with pytest.raises(InputError, match="min_observations and min_groups"):
        minor_link_delay(trips, edges, minor, min_observations=0)
    with pytest.raises(InputError, match="exit_times_s"):
        minor_link_delay(trips.drop(columns="exit_times_s"), edges, minor)
    with pytest.raises(InputError, match="speed_limit_mps"):
        minor_link_delay(trips, edges.drop(columns="speed_limit_mps"), minor)


def test_least_absolute_deviations_ignores_an_outlier():
    x = np.arange(10.0)
    y = 2.0 * x + 1.0
    y[3] += 50.0
    coef = least_absolute_deviations(np.column_stack([x, np.ones(10)]), y)
    np.testing.assert_allclose(coef, [2.0, 1.0], atol=1e-8)


def test_read_from_sumo_meso_runs_with_and_without_a_minor_penalty(adlershof_file, adlershof,
                                                                  route_file_factory):
    # the bundled network's turns without priority (yield, right before left) are a share of all
    turns = sum(len(to) for to in adlershof.successors.values())
    assert 0.2 * turns < len(adlershof.minor_turns) < 0.8 * turns
    routes = route_file_factory(1500, seed=4, horizon_s=3600.0)  # 00:00-01:00, off-peak
    read = {}
    for penalty_s in (0.0, 3.0):
        result = run_simulation(adlershof_file, [routes], parameters={"meso_minor_penalty": penalty_s}, seed=2)
        trips = result.trips[result.trips["arrived"]].rename(columns={"vehicle_id": "trip_id"})
        delay = minor_link_delay(trips, adlershof.edges, adlershof.minor_turns)
        assert delay.n_minor >= 20 and delay.n_major >= 20, (delay.n_minor, delay.n_major)
        read[penalty_s] = delay.penalty_s
    assert read[0.0] == pytest.approx(0.0, abs=0.4), read
    assert read[3.0] == pytest.approx(3.0, abs=0.5), read


def test_the_signal_penalty_read_from_sumo_meso_runs(adlershof_file, adlershof, route_file_factory):
    # every signalised turn has SUMO's mean wait for the red; most are a few seconds to half a minute
    waits = pd.Series(adlershof.signal_red_wait_s)
    assert len(waits) > 50 and waits.between(0, 60).all() and waits.median() > 5
    routes = route_file_factory(1500, seed=4, horizon_s=3600.0)
    read = {}
    for penalty in (0.0, 1.0):
        result = run_simulation(adlershof_file, [routes], parameters={"meso_tls_penalty": penalty}, seed=2)
        trips = result.trips[result.trips["arrived"]].rename(columns={"vehicle_id": "trip_id"})
        fit = minor_link_delay(trips, adlershof.edges, adlershof.minor_turns)
        delay = signal_delay(trips, adlershof.edges, adlershof.signal_red_wait_s, fit, min_observations=5)
        assert len(delay.groups) >= 20, delay.groups
        read[penalty] = delay.penalty
    assert read[0.0] == pytest.approx(0.0, abs=0.1), read
    assert read[1.0] == pytest.approx(1.0, abs=0.15), read
