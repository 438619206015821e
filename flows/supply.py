"""The supply flows: the parameter screening, then SPSA over SUMO meso parameters, their runs side by side."""

from __future__ import annotations

from pathlib import Path

from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from calibration.access_waits import AccessTarget
from calibration.config import SimulationConfig, SupplyConfig
from calibration.parameters import DEFAULT_PARAMETERS, SCREENED_BY_DEFAULT, screening_contexts
from calibration.screening import ScreeningResult, screen_parameters
from calibration.spsa import SPSAResult, final_candidates, spsa_minimize, with_verification
from calibration.supply import IntervalTarget, LossTerms, SupplyProblem
from tasks import supply


# Threads, each starting a SUMO process: a crashed SUMO fails its own task only
# (a process pool turns one crash into a broken pool for every later task).
@flow(name="trajcal-supply", log_prints=True, task_runner=ThreadPoolTaskRunner(max_workers=2))
def calibrate_supply(
    net_file: Path, route_files: list[Path], observed_file: Path,
    config: SupplyConfig = SupplyConfig(), simulation: SimulationConfig = SimulationConfig(),
    seed: int = 0, fixed: dict | None = None, resume_from: SPSAResult | None = None,
    intervals_s: list[tuple[float, float]] | None = None, score_slow: bool = True,
    draws: list[tuple[list[Path], Path]] | None = None, targets: tuple[IntervalTarget, ...] = (),
    access: tuple[AccessTarget, ...] = (),
) -> SPSAResult:
    """Return the SPSA result of calibrating ``config.parameters`` against observed trip times.

    ``intervals_s`` are the run's time-of-day intervals, for the loss's interval-mean term;
    ``score_slow`` False leaves the tagged trips below the speed rule out of the loss (the paper's rule).
    ``draws`` are the route files and observed file of each further draw of the weekday
    (``departures.draws``): the ± pairs and the final candidates' runs take the first
    (``route_files``, ``observed_file``) and them in turn. ``targets`` are every probe day's
    trip times per interval, which the interval terms fit with ``config.interval_targets: all_days``;
    ``access`` every probe day's waits to get on, which the access term fits with
    ``config.access_wait_weight`` > 0. With ``config.verify_replications`` > 0 the result's
    ``calibrated`` point is the final candidate that re-simulated best (``calibration.spsa.final_candidates``).
    """
    # The screening is a step of the calibration flow; called alone with none listed, the paper's seven.
    names = config.parameters if config.parameters is not None else DEFAULT_PARAMETERS
    problem = SupplyProblem(tuple(names), initial=config.initial, fixed=fixed or {})
    terms = LossTerms.from_config(config, intervals_s, score_slow, targets, access)
    evaluate_batch = supply.batch_evaluator(
        problem, net_file=net_file, route_files=route_files, observed_file=observed_file,
        seed=seed, simulation=simulation, first_k=len(resume_from.history) if resume_from is not None else 0,
        terms=terms, own_replication_seeds=config.replication_seeds == "own", draws=draws or ())
    progress = supply.progress_reporter(config.max_iter, problem.names, tol=config.tol, patience=config.patience)
    result = spsa_minimize(
        evaluate_batch, problem.x0, names=problem.names, a=config.a, c=config.c, q=config.replications,
        max_iter=config.max_iter, tol=config.tol, patience=config.patience, min_iter=config.min_iter, seed=seed,
        resume_from=resume_from,
        log_loss=config.log_loss, max_step=config.max_step, block_ratio=config.block_ratio,
        max_pair_ratio=config.max_pair_ratio,
        gain_replications=config.gain_replications, callback=progress,
    )
    progress.finish(result)
    if config.verify_replications == 0:
        return result
    # Near capacity the iterates hop across a cliff to the end: re-score the candidates.
    candidates = final_candidates(result)
    losses = supply.verify_candidates(
        problem, candidates, net_file=net_file, route_files=route_files, observed_file=observed_file,
        seed=seed, simulation=simulation, replications=config.verify_replications, terms=terms,
        draws=draws or ())
    return with_verification(result, candidates, losses)


@flow(name="trajcal-screening", log_prints=True, task_runner=ThreadPoolTaskRunner(max_workers=2))
def screen_supply(
    net_file: Path, route_files: list[Path], observed_file: Path,
    config: SupplyConfig = SupplyConfig(), simulation: SimulationConfig = SimulationConfig(),
    seed: int = 0, fixed: dict | None = None, intervals_s: list[tuple[float, float]] | None = None,
    score_slow: bool = True, targets: tuple[IntervalTarget, ...] = (), access: tuple[AccessTarget, ...] = (),
) -> ScreeningResult:
    """Return the screening of ``config.screening.parameters`` (all when None) from SPSA's start point.

    Every run is SPSA's evaluation with SPSA's loss (the same ``intervals_s``, ``score_slow``
    ``targets`` and ``access`` as :func:`calibrate_supply`), all submitted at once; ``fixed`` are the
    parameters fixed by measurement, held at their values. When the probes show queues the
    jam headways are kept whatever their effect (``config.screening.queue_share``).
    """
    screening = config.screening
    names = tuple(screening.parameters or SCREENED_BY_DEFAULT)
    problem = SupplyProblem(names, initial=config.initial, fixed=fixed or {})
    evaluate_batch = supply.screening_evaluator(
        problem, net_file=net_file, route_files=route_files, observed_file=observed_file, seed=seed,
        simulation=simulation, terms=LossTerms.from_config(config, intervals_s, score_slow, targets, access))
    keep, keep_reason = supply.screening_keeps(config, names, observed_file)
    return screen_parameters(
        evaluate_batch, problem.x0, names=names, method=screening.method, step=screening.step,
        trajectories=screening.trajectories, levels=screening.levels,
        noise_replicates=screening.noise_replicates, keep_ratio=screening.keep_ratio,
        contexts=screening_contexts(names, problem.values(problem.x0)), random_state=seed,
        keep=keep, keep_reason=keep_reason)
