"""The supply flow with real SUMO.

SPSA moves θ toward the truth, evaluations run side by side, a killed SUMO fails only its own
evaluation, and a re-run replays finished iterations from cache.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from calibration import io
from calibration.config import SimulationConfig, SupplyConfig
from calibration.simulation import run_simulation

pytestmark = pytest.mark.sumo

TRUE = {"speed_factor": 0.8}
REROUTE = {"rerouting_probability": 1.0, "rerouting_period": 60.0}


@pytest.fixture()
def supply_case(adlershof_file, route_file_factory, tmp_path):
    """A demand, and observed travel times of 40 tagged vehicles simulated with the true θ."""
    routes = route_file_factory(500, seed=5, horizon_s=8 * 3600)
    truth = run_simulation(adlershof_file, [routes], parameters=TRUE, seed=11, record_routes=False)
    # tagged trips must depart in the main window (from 7:00)
    done = truth.trips[truth.trips["arrived"] & (truth.trips["depart_s"] >= 7 * 3600)]
    probes = done.sample(40, random_state=0)
    observed = pd.DataFrame({"vehicle_id": probes["vehicle_id"], "depart_s": probes["depart_s"],
                             "arrival_s": probes["arrival_s"]})
    from calibration.supply import observed_travel_times

    obs = observed_travel_times(observed)
    obs_file = io.write_table(tmp_path / "observed.parquet", obs)
    return routes, obs_file


def _supply_flow(tmp_path):
    from flows.supply import calibrate_supply

    return calibrate_supply.with_options(result_storage=tmp_path / "cache")


def test_spsa_on_sumo_moves_speed_factor_toward_truth(prefect_harness, adlershof_file, supply_case, tmp_path):
    routes, obs_file = supply_case
    config = SupplyConfig(parameters=["speed_factor"], max_iter=4, tol=0.0, c=0.15, gain_replications=1,
                          replications=1)
    result = _supply_flow(tmp_path)(adlershof_file, [routes], obs_file, config, SimulationConfig(), seed=11)
    frame = result.history_frame()
    assert len(frame) == 4 and result.nfev == 8
    start_u = 0.5  # speed_factor 1.0 in [0.7, 1.3]
    true_u = (0.8 - 0.7) / 0.6
    assert abs(result.x[0] - true_u) < abs(start_u - true_u) - 0.1, frame
    assert frame["loss"].iloc[-1] < frame["loss"].iloc[0]
    # the answer is the candidate that re-simulated best on fresh seeds (2 runs each)
    assert result.chosen in result.verification
    assert set(result.verification) <= {"final iterate", "best point", "best iterate", "second-half average"}
    assert result.verification[result.chosen] == min(result.verification.values())
    assert abs(result.calibrated[0] - true_u) < abs(start_u - true_u), frame


def _sumo_pids(route_file: Path) -> list[int]:
    """Return the pids of the SUMO processes running this route file (and no one else's)."""
    # Read /proc rather than `pgrep -f` through a shell: the shell's own command line
    # matches the pattern, and it counted as a second SUMO.
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if argv and argv[0].endswith(b"bin/sumo") and str(route_file).encode() in b" ".join(argv):
            pids.append(int(proc.name))
    return sorted(pids)


def test_killed_sumo_fails_only_its_evaluation_and_the_retry_succeeds(
        prefect_harness, adlershof_file, route_file_factory, supply_case, tmp_path):
    from prefect import flow
    from prefect.task_runners import ThreadPoolTaskRunner

    from calibration.simulation import sumo_version
    from tasks.supply import evaluate_theta

    # a heavier demand with rerouting, so that both runs are still going when one is killed
    # (it jams: without the teleport limit, which would stop it within a second)
    routes = route_file_factory(8000, seed=9, horizon_s=9 * 3600, name="heavy")
    _, obs_file = supply_case
    killed: list[int] = []

    def kill_one():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            pids = _sumo_pids(routes)
            if len(pids) == 2:
                time.sleep(0.5)
                # under load one run may have ended meanwhile: kill only a pair still running
                if _sumo_pids(routes) == pids:
                    try:
                        os.kill(pids[0], 9)
                    except ProcessLookupError:
                        continue
                    killed.append(pids[0])
                    return
            time.sleep(0.05)

    @flow(task_runner=ThreadPoolTaskRunner(max_workers=2), result_storage=tmp_path / "cache")
    def pair():
        version = sumo_version()
        futures = [evaluate_theta.submit({"speed_factor": v, **REROUTE}, adlershof_file, [routes], obs_file, 1,
                                         SimulationConfig(max_teleports=None), version, label=f"sf{v}")
                   for v in (0.9, 1.1)]
        return [f.state for f in futures] and [f.result() for f in futures]

    threading.Thread(target=kill_one, daemon=True).start()
    results = pair()
    assert killed, "the test never saw two SUMO runs side by side"
    assert len(results) == 2 and all(r.loss > 0 for r in results)
    # the unaffected run and the retried one give what a clean run gives
    from calibration.supply import evaluate_parameters

    clean = evaluate_parameters({"speed_factor": 0.9, **REROUTE}, net_file=adlershof_file, route_files=[routes],
                                observed=pd.read_parquet(obs_file), seed=1, max_teleports=None)
    assert results[0].loss == clean.loss


def test_distribution_term_from_sumo_runs_is_smaller_at_the_truth(adlershof_file, supply_case):
    from calibration.supply import LossTerms, evaluate_parameters

    routes, obs_file = supply_case
    observed = pd.read_parquet(obs_file)
    hours = [(h * 3600.0, (h + 1) * 3600.0) for h in range(7, 9)]
    # the distribution term alone (the interval-mean term, on by default, is tested in test_evaluation)
    terms = LossTerms.from_config(SupplyConfig(distribution_weight=2.0, interval_mean_weight=0.0), hours,
                                  score_slow=True)
    assert terms.distribution_weight == 2.0 and terms.intervals_s == tuple(hours)
    config = SupplyConfig(distribution_weight=2.0)
    assert LossTerms.from_config(config, None, score_slow=True).distribution_weight == 0.0
    runs = {factor: evaluate_parameters({"speed_factor": factor}, net_file=adlershof_file, route_files=[routes],
                                        observed=observed, seed=3, window_s=(7 * 3600.0, 9 * 3600.0), terms=terms)
            for factor in (0.8, 1.3)}
    truth, fast = runs[0.8].info, runs[1.3].info
    assert 0 < truth["distribution_s2"] < fast["distribution_s2"]
    for info in (truth, fast):
        assert info["loss_s2"] == pytest.approx(info["mse_s2"] + 2.0 * info["distribution_s2"])


def test_access_term_from_sumo_runs_is_zero_on_the_runs_own_waits(adlershof_file, supply_case):
    from calibration.access_waits import access_targets, model_access_waits
    from calibration.network import read_network
    from calibration.supply import LossTerms, evaluate_parameters

    routes, obs_file = supply_case
    edges = read_network(adlershof_file).edges
    hours = [(h * 3600.0, (h + 1) * 3600.0) for h in range(8)]
    # the truth's own waits to get on, read as the probes' are: the targets
    truth = run_simulation(adlershof_file, [routes], parameters=TRUE, seed=11, record_routes=True)
    waits = model_access_waits(truth.trips, edges, hours).rename(columns={"vehicles": "probes"})
    waits = waits.assign(begin_s=[hours[k][0] for k in waits["interval"]],
                         end_s=[hours[k][1] for k in waits["interval"]], days=1, daily_sd_wait_s=0.0)
    targets = access_targets(waits, edges, (7 * 3600.0, 8 * 3600.0))
    assert targets and any(t.mean_wait_s > 0 for t in targets)
    terms = LossTerms(access_weight=2.0, access_targets=targets)
    runs = {factor: evaluate_parameters({"speed_factor": factor}, net_file=adlershof_file, route_files=[routes],
                                        observed=pd.read_parquet(obs_file), seed=11, terms=terms,
                                        window_s=(7 * 3600.0, 8 * 3600.0), max_teleports=None)
            for factor in (0.8, 1.3)}
    assert runs[0.8].info["access_wait_s2"] == pytest.approx(0.0, abs=1e-9)  # the same run: the same waits
    assert runs[1.3].info["access_wait_s2"] > 0
    for run in runs.values():
        info = run.info
        assert info["loss_s2"] == pytest.approx(info["mse_s2"] + 2.0 * info["access_wait_s2"])


@pytest.mark.parametrize("seeds", ["shared", "own"])
def test_replications_share_the_iterations_seed_or_have_their_own(prefect_harness, adlershof_file, supply_case,
                                                                  tmp_path, seeds):
    # One parameter: both replications' ± pairs are the same two points, in one order or the other.
    routes, obs_file = supply_case
    config = SupplyConfig(parameters=["speed_factor"], max_iter=1, tol=0.0, c=0.15, replications=2,
                          gain_replications=1, verify_replications=0, replication_seeds=seeds)
    result = _supply_flow(tmp_path)(adlershof_file, [routes], obs_file, config, SimulationConfig(), seed=11)
    (iteration,) = result.history
    first = sorted([iteration.loss_plus[0], iteration.loss_minus[0]])
    second = sorted([iteration.loss_plus[1], iteration.loss_minus[1]])
    if seeds == "shared":  # the same points at the same seed: SUMO gives the same runs
        assert first == second
    else:  # at another seed the same points run differently
        assert first != second


def test_replications_run_the_draws_of_the_weekday_in_turn(prefect_harness, adlershof_file, supply_case,
                                                      route_file_factory, tmp_path):
    # Shared seeds: without draws both pairs are the same runs (the test above); on another draw they differ.
    routes, obs_file = supply_case
    redrawn = route_file_factory(500, seed=6, horizon_s=8 * 3600, name="redrawn")
    config = SupplyConfig(parameters=["speed_factor"], max_iter=1, tol=0.0, c=0.15, replications=2,
                          gain_replications=1, verify_replications=0, replication_seeds="shared")
    flow = _supply_flow(tmp_path)
    pairs = {}
    for name, draws in {"same": [([routes], obs_file)], "other": [([redrawn], obs_file)]}.items():
        (iteration,) = flow(adlershof_file, [routes], obs_file, config, SimulationConfig(), seed=11,
                            draws=draws).history
        pairs[name] = [sorted([iteration.loss_plus[r], iteration.loss_minus[r]]) for r in (0, 1)]
    assert pairs["same"][0] == pairs["same"][1]  # draw 1 is draw 0's file: the same runs
    assert pairs["other"][0] == pairs["same"][0]  # pair 0 runs draw 0 ...
    assert pairs["other"][1] != pairs["other"][0]  # ... pair 1 the other draw
