"""SPSA supply calibration on the twin: speed of an iteration, and how far it closes the MSE gap.

Two parts, both on one twin city's *true* demand (a simulated day's route file), so that
the supply stage is judged on its own:

1. Speed, measured side by side in one run: a few SPSA iterations with the ± runs
   side by side (Prefect, 2 threads) and the same iterations one after the other
   (Prefect, 1 thread), and the same parallel iterations without Prefect
   (concurrent.futures) to isolate Prefect's own overhead per iteration.
2. Convergence: from SUMO's defaults, ``--iterations`` SPSA iterations; the MSE at the
   start, at the end, and the floor (true demand, true parameters), all three on a seed
   the calibration never saw; and each parameter's sensitivity (the truth with only
   that parameter at its default).

    .venv/bin/python benchmarks/bench_spsa.py --twin demo/twin --iterations 25
    .venv/bin/python benchmarks/bench_spsa.py --twin demo/twin --parts speed --speed-iterations 6

Speed figures mean something only on a quiet machine. Writes (merges into)
``benchmarks/results/spsa.json`` and the convergence history ``spsa_history.csv``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd

from calibration import io
from calibration import parameters as param_space
from calibration.config import SupplyConfig
from calibration.spsa import spsa_minimize
from calibration.supply import SupplyProblem, evaluate_parameters, history_table, observed_travel_times

NAMES = ["meso_tauff", "meso_taufj", "meso_taujf", "meso_taujj", "meso_tls_penalty", "speed_factor", "min_gap"]


def twin_case(twin: Path, day: int) -> tuple[Path, Path, pd.DataFrame, dict]:
    """Return the network, the day's true route file, its probes' observed times, the true θ."""
    truth = pd.read_parquet(twin / "truth" / "trips.parquet")
    probes = truth[(truth["day"] == day) & truth["is_probe"] & truth["arrived"] & (truth["abnormal"] == "")]
    observed = observed_travel_times(probes)
    params = json.loads((twin / "truth" / "parameters.json").read_text())["true_parameters"]
    net = next((twin / "input").glob("network.net.xml*"))
    return net, twin / "truth" / "routes" / f"day{day}.rou.xml", observed, params


def run_prefect(problem, case, *, workers: int, iterations: int, cache: Path, seed: int):
    from prefect.task_runners import ThreadPoolTaskRunner

    from calibration.config import SimulationConfig
    from flows.supply import calibrate_supply

    net, routes, observed_file = case
    flow = calibrate_supply.with_options(result_storage=cache, task_runner=ThreadPoolTaskRunner(max_workers=workers))
    config = SupplyConfig(parameters=list(problem.names), max_iter=iterations, tol=0.0)
    start = time.perf_counter()
    from calibration.assignment import DEFAULT_INTERVALS_S

    # The run's default intervals, so that the loss is the flow's (interval-mean term included).
    result = flow(net, [routes], observed_file, config, SimulationConfig(), seed=seed,
                  intervals_s=list(DEFAULT_INTERVALS_S))
    total = time.perf_counter() - start
    return result, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--twin", type=Path, required=True, help="a twin built by `trajcal twin`")
    parser.add_argument("--day", type=int, default=0)
    parser.add_argument("--speed-iterations", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=25)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--parts", nargs="+", choices=["speed", "convergence"], default=["speed", "convergence"],
                        help="run only some parts; the others' figures are kept from --output")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/spsa.json"))
    args = parser.parse_args()

    net, routes, observed, true_params = twin_case(args.twin, args.day)
    work = Path(tempfile.mkdtemp(prefix="bench-spsa-"))
    observed_file = io.write_table(work / "observed.parquet", observed)
    problem = SupplyProblem(tuple(NAMES))
    case = (net, routes, observed_file)

    from prefect import flow

    @flow
    def warm_up() -> None:
        """Start Prefect's ephemeral server before anything is timed."""

    warm_up()
    figures = json.loads(args.output.read_text()) if args.output.exists() else {}
    if "speed" in args.parts:
        figures.update(speed(args, problem, case, observed, work))
    if "convergence" in args.parts:
        figures.update(convergence(args, problem, case, observed, true_params, work))
    figures["twin"] = str(args.twin)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    io.write_json(args.output, figures)
    print(json.dumps(figures, indent=2))


def speed(args, problem, case, observed, work) -> dict:
    """The same SPSA iterations three ways, one after another in one run.

    Prefect with the ± runs side by side (2 threads), Prefect one after the other
    (1 thread), and side by side without Prefect (a raw thread pool), each iteration
    timed by a callback. The Prefect runs use the flow's own task and progress artifact.
    """
    from prefect import flow
    from prefect.task_runners import ThreadPoolTaskRunner

    from calibration.config import SimulationConfig
    from tasks.supply import batch_evaluator, progress_reporter

    net, routes, observed_file = case
    k = args.speed_iterations
    same = {"log_loss": SupplyConfig().log_loss, "max_step": SupplyConfig().max_step,
            "gain_replications": SupplyConfig().gain_replications}  # as the flow's
    last = [0.0]

    def stamp(store, report=None):
        def callback(record):
            if report is not None:
                report(record)
            now = time.perf_counter()
            store.append(now - last[0])
            last[0] = now
        return callback

    def prefect_run(workers: int):
        times: list[float] = []

        @flow(task_runner=ThreadPoolTaskRunner(max_workers=workers), result_storage=work / f"cache-{workers}")
        def timed():
            batch = batch_evaluator(problem, net_file=net, route_files=[routes], observed_file=observed_file,
                                    seed=args.seed, simulation=SimulationConfig())
            report = progress_reporter(k, problem.names)
            last[0] = time.perf_counter()
            return spsa_minimize(batch, problem.x0, names=problem.names, max_iter=k, tol=0.0, seed=args.seed,
                                 callback=stamp(times, report), **same)

        t0 = time.perf_counter()
        result = timed()
        return result, times, time.perf_counter() - t0

    parallel, iter_parallel, parallel_s = prefect_run(2)
    sequential, iter_sequential, sequential_s = prefect_run(1)
    with ThreadPoolExecutor(max_workers=2) as pool:
        def raw_batch(points):
            futures = [pool.submit(evaluate_parameters, problem.values(u), net_file=net, route_files=[routes],
                                   observed=observed, seed=args.seed) for u in points]
            return [f.result() for f in futures]

        iter_raw: list[float] = []
        last[0] = time.perf_counter()
        raw = spsa_minimize(raw_batch, problem.x0, names=problem.names, max_iter=k, tol=0.0, seed=args.seed,
                            callback=stamp(iter_raw), **same)
    # Iteration 0 evaluates 2 × gain_replications points to size the gain: the per-iteration
    # figures are over the ordinary iterations 1..k-1 (two evaluations each).
    def ordinary(values):
        return values[1:]

    slower = ordinary([max(i["eval_s"] for i in r.info) for r in parallel.history])
    slower_raw = ordinary([max(i["eval_s"] for i in r.info) for r in raw.history])
    iter_parallel, iter_sequential, iter_raw = map(ordinary, (iter_parallel, iter_sequential, iter_raw))
    return {
        "iteration_over_slower_eval": statistics.median(t / s for t, s in zip(iter_parallel, slower, strict=True)),
        "parallel_speedup": statistics.median(iter_sequential) / statistics.median(iter_parallel),
        "prefect_overhead_s": statistics.median(iter_parallel) - statistics.median(iter_raw),
        "iteration_median_s": statistics.median(iter_parallel),
        "iteration_sequential_median_s": statistics.median(iter_sequential),
        "iteration_raw_median_s": statistics.median(iter_raw),
        "slower_eval_median_s": statistics.median(slower),
        "raw_iteration_over_slower_eval": statistics.median(
            t / s for t, s in zip(iter_raw, slower_raw, strict=True)),
        "parallel_speedup_whole_run": sequential_s / parallel_s,
        "speed_runs_s": {"parallel": parallel_s, "sequential": sequential_s},
        "speed_iterations": k,
    }


def convergence(args, problem, case, observed, true_params, work) -> dict:
    """From SUMO's defaults, ``--iterations`` SPSA iterations; start, end and floor on an unseen seed."""
    net, routes, _ = case
    # Start, end and floor are all judged with a seed the calibration never saw, so that
    # the end cannot look good by fitting the calibration seed's noise.
    judge = args.seed + 100

    def mse(values, seed=judge):
        return evaluate_parameters(values, net_file=net, route_files=[routes], observed=observed, seed=seed).loss

    start, floor = mse(param_space.defaults(NAMES)), mse(true_params)
    # How much the loss cares about each parameter: the truth with that one at its default.
    defaults = param_space.defaults(NAMES)
    with ThreadPoolExecutor(max_workers=2) as pool:
        one_off = dict(zip(NAMES, pool.map(lambda n: mse({**true_params, n: defaults[n]}), NAMES), strict=True))
    t0 = time.perf_counter()
    calibrated, _ = run_prefect(problem, case, workers=2, iterations=args.iterations,
                                cache=work / "cache-converge", seed=args.seed)
    converge_s = time.perf_counter() - t0
    end_values = problem.values(calibrated.calibrated)
    end, end_in_sample = mse(end_values), mse(end_values, args.seed)
    history = history_table(calibrated)
    history.to_csv(args.output.with_name("spsa_history.csv"), index=False)

    def unit(values):
        return dict(zip(NAMES, param_space.to_unit(values, NAMES).round(3).tolist(), strict=True))

    theta0, theta_end = unit(param_space.defaults(NAMES)), unit(end_values)
    truth = unit({n: true_params[n] for n in NAMES})
    return {
        "mse_start": start,
        "mse_end": end,
        "mse_floor": floor,
        "mse_end_calibration_seed": end_in_sample,
        "judge_seed": judge,
        "gap_closed": (start - end) / (start - floor) if start > floor else None,
        "iterations": calibrated.nit,
        "evaluations": calibrated.nfev,
        "converge_wall_s": converge_s,
        "theta_start_unit": theta0,
        "theta_end_unit": theta_end,
        "theta_true_unit": truth,
        "distance_to_truth_unit": {n: [round(abs(theta0[n] - truth[n]), 3), round(abs(theta_end[n] - truth[n]), 3)]
                                   for n in NAMES},
        "sensitivity_mse_with_default": {n: round(v, 1) for n, v in one_off.items()},
        "loss_history": history["loss"].round(1).tolist(),
    }


if __name__ == "__main__":
    main()
