"""Tasks of the supply stage: one SUMO evaluation of θ, fanned out 2q at a time; the screening before SPSA."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import cast
from uuid import UUID

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from prefect.artifacts import create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture

from calibration import io, profiling, report, supply
from calibration import parameters as param_space
from calibration.access_waits import AccessTarget, access_targets, access_waits
from calibration.config import SimulationConfig, SupplyConfig
from calibration.demand import Demand
from calibration.evaluation import interval_label
from calibration.network_update import SpeedUpdate
from calibration.screening import ScreeningResult, kept_for_queues
from calibration.simulation import sumo_version
from calibration.spsa import Evaluation, SPSAIteration, SPSAResult
from calibration.units import MAIN_WINDOW_S
from tasks.caching import CONTENT_INPUTS
from tasks.profiling import record_remote
from tasks.writing import writer


@task(
    cache_policy=CONTENT_INPUTS, persist_result=True, retries=2, retry_delay_seconds=2,
    task_run_name="evaluate-{label}", tags=["sumo"],
)
def evaluate_theta(
    values: dict, net_file: Path, route_files: list[Path], observed_file: Path, seed: int,
    simulation: SimulationConfig, sumo: str, label: str = "theta",
    terms: supply.LossTerms = supply.MSE_ALONE,
) -> Evaluation:
    """Return L(θ) from one full-weekday SUMO meso run (cached under θ, inputs, seed, SUMO version).

    When and how long it ran, and its SUMO run's usage, ride along in ``info["ran"]``: on a
    Dask worker no profile listens, and the run's profile reads them from there
    (``tasks.profiling.record_remote``).
    """
    observed = pd.read_parquet(observed_file)
    began = time.time()
    with profiling.children_of_this_thread() as children:
        evaluation = supply.evaluate_parameters(
            values, net_file=net_file, route_files=route_files, observed=observed, seed=seed,
            timeout_s=simulation.timeout_s, time_to_teleport_s=simulation.time_to_teleport_s,
            max_teleports=simulation.max_teleports, terms=terms,
        )
    ran = {"run": f"evaluate-{label}", "began": began, "ended": time.time(),
           "sumo": [dataclasses.asdict(c) for c in children]}
    return dataclasses.replace(evaluation, info={**evaluation.info, "ran": ran})


def write_observed(probe_trips: pd.DataFrame, out_file: Path) -> Path:
    """Write the tagged probe trips' observed travel times (O_k) for the evaluations."""
    return io.write_table(out_file, supply.observed_travel_times(probe_trips))


def _submitter(
    problem: supply.SupplyProblem, net_file: Path, route_files: Sequence[Path], observed_file: Path,
    simulation: SimulationConfig, terms: supply.LossTerms, draws: Sequence[tuple[Sequence[Path], Path]] = (),
) -> Callable[..., PrefectFuture]:
    """Return ``submit(u, seed, label, draw=0)``: one `evaluate_theta` run of point u, the rest of its inputs fixed.

    Draw 0 runs ``route_files`` scored on ``observed_file``, draw j ≥ 1 the route files and
    observed file of ``draws[j - 1]`` (modulo their number): the weekday drawn again.
    """
    version = sumo_version()
    runs = [([Path(p) for p in files], Path(observed)) for files, observed in ((route_files, observed_file), *draws)]

    def submit(u: np.ndarray, seed: int, label: str, draw: int = 0) -> PrefectFuture:
        files, observed = runs[draw % len(runs)]
        return evaluate_theta.submit(problem.values(u), Path(net_file), files, observed, seed, simulation, version,
                                     label=label, terms=terms)

    return submit


def batch_evaluator(
    problem: supply.SupplyProblem, *, net_file: Path, route_files: Sequence[Path],
    observed_file: Path, seed: int, simulation: SimulationConfig,
    terms: supply.LossTerms = supply.MSE_ALONE, first_k: int = 0, own_replication_seeds: bool = False,
    draws: Sequence[tuple[Sequence[Path], Path]] = (),
) -> Callable[[list[np.ndarray]], list[Evaluation]]:
    """Return SPSA's batch function: submit all 2q points at once, wait for all of them.

    Iteration k's runs share the SUMO seed ``supply.iteration_seed(seed, k)`` (common
    random numbers within the iteration, a new seed for the next); with
    ``own_replication_seeds`` each ± pair r has its own, ``iteration_seed(seed, k, r)``,
    so that q replications average the gradient over q seeds. ``first_k`` is the first
    iteration this evaluator serves (a resumed run's count). With ``draws`` (the route files
    and observed file of each further draw of the weekday) pair r runs draw
    ``supply.iteration_draw(k, r, n)``.
    """
    submit = _submitter(problem, net_file, route_files, observed_file, simulation, terms, draws)
    n_draws = 1 + len(draws)
    calls = {"k": first_k}

    def evaluate_batch(points: list[np.ndarray]) -> list[Evaluation]:
        k = calls["k"]
        calls["k"] += 1
        submitted_at = time.time()
        # points come as (+, −) pairs, one per replication
        futures = [submit(u, supply.iteration_seed(seed, k, i // 2 if own_replication_seeds else 0),
                          f"k{k}-{'plus' if i % 2 == 0 else 'minus'}{i // 2}",
                          draw=supply.iteration_draw(k, i // 2, n_draws))
                   for i, u in enumerate(points)]
        return record_remote(futures, stage=evaluate_theta.name, submitted_at=submitted_at)

    return evaluate_batch


def verify_candidates(
    problem: supply.SupplyProblem, candidates: dict[str, np.ndarray], *, net_file: Path,
    route_files: Sequence[Path], observed_file: Path, seed: int, simulation: SimulationConfig,
    replications: int, terms: supply.LossTerms = supply.MSE_ALONE,
    draws: Sequence[tuple[Sequence[Path], Path]] = (),
) -> dict[str, list[float]]:
    """Return each candidate's losses over ``replications`` fresh SUMO seeds, all runs submitted at once.

    Replication r of every candidate runs draw r of the weekday (the first, then ``draws``, in turn).
    """
    submit = _submitter(problem, net_file, route_files, observed_file, simulation, terms, draws)
    submitted_at = time.time()
    futures = {name: [submit(u, supply.verification_seed(seed, r), f"verify-{name.replace(' ', '-')}-{r}", draw=r)
                      for r in range(replications)]
               for name, u in candidates.items()}
    results = iter(record_remote([f for runs in futures.values() for f in runs], stage=evaluate_theta.name,
                                 submitted_at=submitted_at))
    losses = {name: [next(results).loss for _ in runs] for name, runs in futures.items()}
    get_run_logger().info("final candidates, mean L over %d fresh seeds: %s", replications, ", ".join(
        f"{name} {np.mean(values):,.0f} s²" for name, values in losses.items()))
    return losses


class SPSAProgress:
    """An SPSA callback: logs each iteration, parameters in their units, and moves a Prefect progress artifact.

    ``finish(result)`` ends the bar at 100 % and says why SPSA stopped: early, when the
    travel-time rule fired, or at ``max_iter``.
    """

    def __init__(self, max_iter: int, names: Sequence[str], *, tol: float | None = None,
                 patience: int | None = None) -> None:
        self.max_iter, self.names, self.tol, self.patience = max_iter, tuple(names), tol, patience
        # called from synchronous code, Prefect's sync_compatible function returns the id itself
        self.artifact_id = cast(UUID, create_progress_artifact(progress=0.0, key="spsa-progress",
                                                               description="SPSA supply calibration"))
        self.logger = get_run_logger()

    def __call__(self, record: SPSAIteration) -> None:
        """Advance the progress bar and log one SPSA iteration."""
        done = min(100.0, 100.0 * (record.k + 1) / self.max_iter)
        update_progress_artifact(self.artifact_id, progress=done)
        theta = param_space.format_values(param_space.from_unit(np.asarray(record.theta_next), self.names))
        self.logger.info(
            "SPSA iteration %d/%d: L+ = %.0f s², L− = %.0f s², step %.3f of a range → %s",
            record.k + 1, self.max_iter, record.loss_plus[0], record.loss_minus[0],
            float(np.max(np.abs(record.step))), theta,
        )
        if record.blocked:
            self.logger.warning("SPSA iteration %d: every run lost over supply.block_ratio × the best iteration "
                                "mean so far (mean %.0f s²); back to the best iterate", record.k + 1, record.loss)

    def finish(self, result: SPSAResult) -> str:
        """Move the bar to 100 %, log why SPSA stopped and return that sentence."""
        reason = supply.stop_reason(result, max_iter=self.max_iter, tol=self.tol, patience=self.patience)
        update_progress_artifact(self.artifact_id, progress=100.0,
                                 description=f"SPSA supply calibration: {reason}")
        self.logger.info("SPSA %s", reason)
        return reason


def progress_reporter(max_iter: int, names: Sequence[str], *, tol: float | None = None,
                      patience: int | None = None) -> SPSAProgress:
    """Return the SPSA callback that logs each iteration and moves the progress artifact."""
    return SPSAProgress(max_iter, names, tol=tol, patience=patience)


@writer()
def write_observed_task(weekday: Demand, trips: pd.DataFrame, out_dir: Path,
                        slow_trip_ids: Sequence[str] = ()) -> Path:
    """Write O_k of the tagged probe trips that replay in the demand (vehicle id → observed time).

    ``trips`` are the trips to score; those in ``slow_trip_ids`` (below cleaning's speed
    rule) are flagged ``slow``, for the paper's rule and its row of the comparison.
    """
    tagged = weekday.vehicles[weekday.vehicles["is_probe"]][["vehicle_id", "trip_id"]]
    probes = tagged.merge(trips[["trip_id", "depart_s", "arrival_s"]], on="trip_id")
    probes["slow"] = probes["trip_id"].isin(set(slow_trip_ids))
    get_run_logger().info("scoring %d tagged probe trips, %d of them below the speed rule (congestion: %s)",
                          len(probes), int(probes["slow"].sum()),
                          "scored" if len(probes) and probes["slow"].any() else "none")
    return write_observed(probes, out_dir / "observed_travel_times.parquet")


@writer(outputs=("out_file",))
def write_interval_targets(trips: pd.DataFrame, intervals_s: Sequence[tuple[float, float]],
                           out_file: Path, slow_trip_ids: Sequence[str] = (),
                           score_slow: bool = True, *, reference_date: object,
                           ) -> tuple[supply.IntervalTarget, ...]:
    """Return every probe day's trip times per interval (the typical weekday) and write them as a table.

    ``trips`` are every day's trips to score; the table beside each interval's mean over
    every day gives ``reference_date``'s (the tagged trips' day, as the run's demand chose
    it), to read how typical it is.
    """
    trips = trips.assign(slow=trips["trip_id"].isin(set(slow_trip_ids)))
    targets = supply.typical_day_targets(trips, intervals_s, score_slow=score_slow)
    reference = trips[trips["date"] == reference_date]
    own = {(t.begin_s, t.end_s): t for t in supply.typical_day_targets(reference, intervals_s, score_slow=score_slow)}
    table = pd.DataFrame([{
        "interval": interval_label(t.begin_s, t.end_s), "begin_s": t.begin_s, "end_s": t.end_s,
        "days": t.n_days, "trips": t.n_trips, "mean_s": round(t.mean_s, 1),
        "median_s": round(float(t.quantile_s(0.5)), 1), "p90_s": round(float(t.quantile_s(0.9)), 1),
        "reference_day_mean_s": round(own[t.begin_s, t.end_s].mean_s, 1) if (t.begin_s, t.end_s) in own else None,
    } for t in targets])
    io.write_text(out_file, table.to_csv(index=False))
    get_run_logger().info("typical weekday from %d probe days: %s", max((t.n_days for t in targets), default=0),
                          ", ".join(f"{r.interval} {r.mean_s:.0f} s (reference day {r.reference_day_mean_s} s)"
                                    for r in table.itertuples()))
    return targets


@task(cache_policy=NO_CACHE)  # a few seconds over every probe day's trips
def probe_access_waits(trips: pd.DataFrame, edges: pd.DataFrame, intervals_s: Sequence[tuple[float, float]],
                       min_probes: int = 20) -> pd.DataFrame:
    """Return where every probe day's probes waited to get on (`calibration.access_waits`)."""
    return access_waits(trips, edges, intervals_s, min_probes=min_probes)


@task(cache_policy=NO_CACHE)  # a pass over the table
def access_loss_targets(waits: pd.DataFrame, edges: pd.DataFrame) -> tuple[AccessTarget, ...]:
    """Return the probes' waits to get on in the main intervals as the targets of SPSA's access term."""
    return access_targets(waits, edges, MAIN_WINDOW_S)


@writer(outputs=("out_file",))
def write_access_waits(table: pd.DataFrame, intervals_s: Sequence[tuple[float, float]], out_file: Path) -> Path:
    """Write the probes' waits to get on (`probe_access_waits`); return the file.

    Logs the three access edges and intervals with the most waiting, and on how many days.
    """
    labels = [interval_label(b, e) for b, e in intervals_s]
    io.write_text(out_file, table.assign(interval=[labels[k] for k in table["interval"]]).round(1).to_csv(index=False))
    if len(table):
        get_run_logger().info("probes waited to get on longest at %s", "; ".join(
            f"{r.edge_id} {labels[r.interval]} {r.mean_wait_s:.0f} s on average (over a minute on {r.days_over} of "
            f"{r.days} days)" for r in table.head(3).itertuples()))
    return Path(out_file)


@task(cache_policy=NO_CACHE)
def plan_supply(config: SupplyConfig, speeds: SpeedUpdate) -> tuple[SupplyConfig, dict]:
    """Return the supply settings SPSA (or the screening before it) runs with and the parameters fixed by measurement.

    With ``config.screened`` the names go to ``config.screening.parameters`` (what is
    screened) and ``parameters`` stays None until the screening has chosen.
    """
    candidates = config.calibrated_names()
    names: Sequence[str] = candidates
    logger = get_run_logger()
    measured: dict[str, float] = {}
    if config.speed_factor_from_probes:
        measured["speed_factor"] = speeds.speed_factor
    if config.speed_dev_from_probes:
        measured["speed_dev"] = speeds.speed_dev
    if config.minor_penalty_from_probes:
        measured["meso_minor_penalty"] = speeds.minor_penalty_s
    if config.tls_penalty_from_probes:
        measured["meso_tls_penalty"] = speeds.tls_penalty
    names, fixed = supply.measured_parameters(names, measured)
    if fixed:
        logger.info("%s measured from the probes' off-peak traversals away from signals; %s %s",
                    ", ".join(f"{name} {value:.3f}" for name, value in fixed.items()),
                    "screened:" if config.screened else "SPSA calibrates", ", ".join(names))
    unmeasured = [name for name in measured if name in candidates and name not in fixed]
    if unmeasured:
        logger.warning("too few unsignalised edges have enough off-peak probe traversals to measure %s; SPSA "
                       "calibrates it (network_update.min_observations sets how many)", " and ".join(unmeasured))
    if config.screened:
        screening = config.screening.model_copy(update={"parameters": list(names)})
        return config.model_copy(update={"screening": screening}), fixed
    return config.model_copy(update={"parameters": list(names)}), fixed


@writer()
def write_supply(result: SPSAResult, out_dir: Path, fixed: dict | None = None) -> dict[str, Path]:
    """Write the SPSA history table and the calibrated parameters (with those fixed by measurement)."""
    history = supply.history_table(result)
    calibrated = supply.calibrated_values(result, fixed)
    return {
        "history": io.write_table(out_dir / "spsa_history.parquet", history),
        "history_csv": io.write_text(out_dir / "spsa_history.csv", history.to_csv(index=False)),
        "parameters": io.write_json(out_dir / "calibrated_parameters.json", {
            "parameters": calibrated, "iterations": result.nit, "evaluations": result.nfev,
            "status": result.message, "best_loss_s2": result.fun,
            "measured": sorted(fixed or {}),
            "chosen": result.chosen, "verification_loss_s2": dict(result.verification),
        }),
    }


# --- the parameter screening before SPSA ------------------------------------------------------

def screening_evaluator(
    problem: supply.SupplyProblem, *, net_file: Path, route_files: Sequence[Path], observed_file: Path,
    seed: int, simulation: SimulationConfig, terms: supply.LossTerms = supply.MSE_ALONE,
) -> Callable[[list[np.ndarray], list[int]], list[Evaluation]]:
    """Return the screening's batch function: every run submitted at once, SPSA's evaluation task and loss.

    Replicate r runs with ``supply.screening_seed(seed, r)``. Each run is an `evaluate_theta`
    (cached under θ, inputs, seed and SUMO version), so a re-run takes the screening from the cache.
    """
    submit = _submitter(problem, net_file, route_files, observed_file, simulation, terms)
    logger = get_run_logger()

    def evaluate_batch(points: list[np.ndarray], replicates: list[int]) -> list[Evaluation]:
        logger.info("parameter screening: %d SUMO runs over %d parameters (%d at a time)", len(points),
                    len(problem.names), simulation.workers)
        submitted_at = time.time()
        futures = [submit(u, supply.screening_seed(seed, r), f"screen-{i}-r{r}")
                   for i, (u, r) in enumerate(zip(points, replicates, strict=True))]
        return record_remote(futures, stage=evaluate_theta.name, submitted_at=submitted_at)

    return evaluate_batch


def screening_keeps(config: SupplyConfig, names: Sequence[str], observed_file: Path) -> tuple[tuple[str, ...], str]:
    """Return the screened parameters kept whatever their effect, and why: the jam headways when the probes queue."""
    share = supply.slow_share(pd.read_parquet(observed_file))
    keep, reason = kept_for_queues(names, share, queue_parameters=config.screening.queue_parameters,
                                   queue_share=config.screening.queue_share)
    if keep:
        get_run_logger().info("parameter screening: %s; %s are kept whatever their effect", reason, ", ".join(keep))
    return keep, reason


@task(cache_policy=NO_CACHE)
def apply_screening(config: SupplyConfig, result: ScreeningResult, out_dir: Path) -> tuple[SupplyConfig, dict]:
    """Return the supply settings with the parameters the screening kept; write its table; publish it."""
    table = result.report()
    files = {
        "screening": io.write_table(out_dir / "screening.parquet", table),
        "screening_csv": io.write_text(out_dir / "screening.csv", table.to_csv(index=False)),
        "screening_json": io.write_json(out_dir / "screening.json", {
            "method": result.method, "kept": list(result.kept), "dropped": list(result.dropped),
            "sumo_runs": result.nfev, "wall_time_s": result.wall_time_s, "noise_s2": result.noise_s2,
            "threshold_s2": result.threshold_s2, "keep_ratio": result.keep_ratio,
            "base_loss_s2": result.base_loss_s2, "fallback": result.fallback, "message": result.message,
            "parameters": table.to_dict(orient="records"),
        }),
    }
    create_table_artifact(table=report.screening_table(result).to_dict(orient="records"), key="parameter-screening",
                          description=f"Parameter screening ({result.method}, {result.nfev} SUMO runs): "
                                      f"{result.message}")
    logger = get_run_logger()
    (logger.warning if result.fallback else logger.info)(
        "parameter screening (%s, %d SUMO runs, %.0f s): %s SPSA calibrates %s; dropped %s", result.method,
        result.nfev, result.wall_time_s, result.message, ", ".join(result.kept), ", ".join(result.dropped) or "none")
    return config.model_copy(update={"parameters": list(result.kept)}), files
