"""SPSA supply calibration on the twin: speed of an iteration, and how far it closes the MSE gap.

Two parts, both on one twin city's *true* demand (a simulated day's route file), so that
the supply stage is judged on its own:

1. Speed, measured side by side in one run: a few SPSA iterations with the ± runs
   side by side (Prefect, 2 threads) and the same iterations one after the other
   (Prefect, 1 thread), and the same parallel iterations without Prefect
   (concurrent.futures) to isolate Prefect's own overhead per iteration.
2. Convergence: from SUMO's defaults, ``--iterations`` SPSA iterations; the MSE at the
   start, at the end, and the floor (true demand, true parameters, another seed).

    .venv/bin/python benchmarks/bench_spsa.py --twin demo/twin --iterations 25

Writes ``benchmarks/results/spsa.json``.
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
from calibration.supply import SupplyProblem, evaluate_parameters, observed_travel_times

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
    stamps: list[float] = []
    flow = calibrate_supply.with_options(result_storage=cache, task_runner=ThreadPoolTaskRunner(max_workers=workers))
    config = SupplyConfig(parameters=list(problem.names), max_iter=iterations, tol=0.0)
    start = time.perf_counter()
    result = flow(net, [routes], observed_file, config, SimulationConfig(), seed=seed)
    total = time.perf_counter() - start
    return result, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--twin", type=Path, required=True, help="a twin built by `trajcal twin`")
    parser.add_argument("--day", type=int, default=0)
    parser.add_argument("--speed-iterations", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=25)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/spsa.json"))
    args = parser.parse_args()

    net, routes, observed, true_params = twin_case(args.twin, args.day)
    work = Path(tempfile.mkdtemp(prefix="bench-spsa-"))
    observed_file = io.write_table(work / "observed.parquet", observed)
    problem = SupplyProblem(tuple(NAMES))
    case = (net, routes, observed_file)

    # --- 1. speed: parallel vs sequential, with and without Prefect -------------------
    from prefect import flow

    @flow
    def warm_up() -> None:
        """Start Prefect's ephemeral server before anything is timed."""

    warm_up()
    k = args.speed_iterations
    seconds = {}
    evaluations = {}
    for label, workers in (("parallel", 2), ("sequential", 1)):
        t0 = time.perf_counter()
        result, _ = run_prefect(problem, case, workers=workers, iterations=k, cache=work / f"cache-{label}",
                                seed=args.seed)
        seconds[label] = time.perf_counter() - t0
        evaluations[label] = result
    # the same iterations without Prefect: a thread pool of two, each starting SUMO
    pool = ThreadPoolExecutor(max_workers=2)

    def raw_batch(points):
        futures = [pool.submit(evaluate_parameters, problem.values(u), net_file=net, route_files=[routes],
                               observed=observed, seed=args.seed) for u in points]
        return [f.result() for f in futures]

    iter_raw, iter_prefect = [], []
    last = [time.perf_counter()]

    def stamp(store):
        def callback(record):
            now = time.perf_counter()
            store.append(now - last[0])
            last[0] = now
        return callback

    last[0] = time.perf_counter()
    same = {"log_loss": SupplyConfig().log_loss, "max_step": SupplyConfig().max_step}  # as the flow's
    raw = spsa_minimize(raw_batch, problem.x0, names=problem.names, max_iter=k, tol=0.0, seed=args.seed,
                        callback=stamp(iter_raw), **same)
    slower = [max(i["eval_s"] for i in r.info) for r in raw.history]
    # Prefect per-iteration wall times, from a fresh parallel run with a timing callback
    from prefect.task_runners import ThreadPoolTaskRunner

    from calibration.config import SimulationConfig
    from tasks.supply import batch_evaluator

    @flow(task_runner=ThreadPoolTaskRunner(max_workers=2), result_storage=work / "cache-timed")
    def timed():
        batch = batch_evaluator(problem, net_file=net, route_files=[routes], observed_file=observed_file,
                                seed=args.seed, simulation=SimulationConfig())
        last[0] = time.perf_counter()
        return spsa_minimize(batch, problem.x0, names=problem.names, max_iter=k, tol=0.0, seed=args.seed,
                             callback=stamp(iter_prefect), **same)

    prefect_result = timed()
    slower_prefect = [max(i["eval_s"] for i in r.info) for r in prefect_result.history]

    # --- 2. convergence from SUMO's defaults, and the floor ------------------------------
    # Start, end and floor are all judged with a seed the calibration never saw, so that
    # the end cannot look good by fitting the calibration seed's noise.
    judge = args.seed + 100
    start = evaluate_parameters(param_space.defaults(NAMES), net_file=net, route_files=[routes],
                                observed=observed, seed=judge)
    floor = evaluate_parameters(true_params, net_file=net, route_files=[routes], observed=observed,
                                seed=judge)
    t0 = time.perf_counter()
    calibrated, _ = run_prefect(problem, case, workers=2, iterations=args.iterations,
                                cache=work / "cache-converge", seed=args.seed)
    converge_s = time.perf_counter() - t0
    end_values = problem.values(calibrated.x)
    end = evaluate_parameters(end_values, net_file=net, route_files=[routes], observed=observed, seed=judge)
    end_in_sample = evaluate_parameters(end_values, net_file=net, route_files=[routes], observed=observed,
                                        seed=args.seed)
    history = calibrated.history_frame()
    history.to_csv(args.output.with_name("spsa_history.csv"), index=False)

    def unit(values):
        return dict(zip(NAMES, param_space.to_unit(values, NAMES).round(3).tolist(), strict=True))

    figures = {
        "iteration_over_slower_eval": statistics.median(
            t / s for t, s in zip(iter_prefect, slower_prefect, strict=True)),
        "parallel_speedup": seconds["sequential"] / seconds["parallel"],
        "prefect_overhead_s": statistics.median(iter_prefect) - statistics.median(iter_raw),
        "iteration_median_s": statistics.median(iter_prefect),
        "iteration_raw_median_s": statistics.median(iter_raw),
        "slower_eval_median_s": statistics.median(slower_prefect),
        "raw_iteration_over_slower_eval": statistics.median(t / s for t, s in zip(iter_raw, slower, strict=True)),
        "speed_runs_s": seconds,
        "mse_start": start.loss,
        "mse_end": end.loss,
        "mse_floor": floor.loss,
        "mse_end_calibration_seed": end_in_sample.loss,
        "judge_seed": judge,
        "gap_closed": (start.loss - end.loss) / (start.loss - floor.loss) if start.loss > floor.loss else None,
        "iterations": calibrated.nit,
        "converge_wall_s": converge_s,
        "theta_start_unit": unit(param_space.defaults(NAMES)),
        "theta_end_unit": unit(end_values),
        "theta_true_unit": unit({n: true_params[n] for n in NAMES}),
        "twin": str(args.twin),
        "loss_history": history["loss"].round(1).tolist(),
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    io.write_json(args.output, figures)
    print(json.dumps(figures, indent=2))
    pool.shutdown()


if __name__ == "__main__":
    main()
