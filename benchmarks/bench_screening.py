"""The parameter screening on a twin's own estimated demand: effects, seed noise, what it keeps, its cost.

Runs the demand stages of ``trajcal calibrate`` (taken from the cache when a run already
made them), then the screening exactly as the calibration flow runs it before SPSA
(``flows.supply.screen_supply``: SPSA's evaluation task and loss, the runs side by side on
``simulation.workers`` threads), with the configuration's supply section replaced by the
defaults (``supply.parameters`` unset: the screening chooses) and ``--method``.

    .venv/bin/python benchmarks/bench_screening.py --config demo/twin/config.yaml
    .venv/bin/python benchmarks/bench_screening.py --config demo/twin/config.yaml --method morris

Writes (merges into) ``benchmarks/results/screening.json`` under the method's name.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from prefect import flow

from calibration.config import RunConfig, load_config
from calibration.screening import ScreeningResult
from flows.demand import demand_stages
from flows.supply import screen_supply
from tasks import inputs, supply
from tasks.caching import storage_from_setting
from tasks.runners import evaluation_task_runner

RESULTS = Path(__file__).parent / "results" / "screening.json"


@flow(name="bench-screening", log_prints=True)
def screening_run(config: RunConfig) -> tuple[ScreeningResult, float]:
    """Return the screening of the calibration flow on ``config``'s city, and its wall time (s)."""
    out = Path(config.output_dir)
    net_file = inputs.write_network(inputs.build_network(config.network), out / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips = inputs.load_trips(config.trips, network)
    counts = inputs.load_counts(config.counts, network)
    demand = demand_stages(config, net_file, network, trips, counts)
    slow_ids = demand.cleaned.slow["trip_id"].tolist() if demand.cleaned.slow is not None else []
    observed = supply.write_observed_task(demand.weekday, demand.counted.trips, out / "supply", slow_ids)
    supply_config, measured = supply.plan_supply(config.supply, demand.speeds)
    start = time.perf_counter()
    result = screen_supply.with_options(
        result_storage=storage_from_setting(config.cache_dir, config.result_storage_block),
        task_runner=evaluation_task_runner(config.simulation.task_runner, workers=config.simulation.workers),
    )(demand.files.network, [demand.files.demand["routes"]], observed, supply_config, config.simulation, config.seed,
      fixed=measured, intervals_s=config.intervals_s, score_slow=config.cleaning.score_slow_trips)
    wall_time_s = time.perf_counter() - start
    supply.apply_screening(supply_config, result, out / "supply")
    return result, wall_time_s


@flow(name="bench-screening-outer", log_prints=True)
def screening_bench(config: RunConfig) -> tuple[ScreeningResult, float]:
    """Run `screening_run` with the configuration's result storage, as ``trajcal calibrate`` does."""
    storage = storage_from_setting(config.cache_dir, config.result_storage_block)
    return screening_run.with_options(result_storage=storage)(config)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--method", choices=["oat", "morris"], default="oat")
    parser.add_argument("--trajectories", type=int, default=4)
    parser.add_argument("--output", type=Path, default=None, help="output_dir (default: the config's)")
    args = parser.parse_args()
    screening = {"method": args.method, "trajectories": args.trajectories}
    overrides = {"supply": {"screening": screening}}
    if args.output is not None:
        overrides["output_dir"] = str(args.output.resolve())
    config = load_config(args.config, overrides)
    result, wall_time_s = screening_bench(config)
    table = result.report()
    print(table.to_string(index=False, float_format=lambda v: f"{v:,.1f}"))
    print(f"{result.message} {result.nfev} SUMO runs in {wall_time_s:.0f} s; kept: {', '.join(result.kept)}")
    document = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    document[args.method] = {
        "config": str(args.config), "sumo_runs": result.nfev, "wall_time_s": round(wall_time_s, 1),
        "workers": config.simulation.workers, "noise_s2": result.noise_s2, "threshold_s2": result.threshold_s2,
        "keep_ratio": result.keep_ratio, "base_loss_s2": result.base_loss_s2, "kept": list(result.kept),
        "dropped": list(result.dropped), "fallback": result.fallback,
        "noise_losses_s2": [float(result.losses[i]) for i in result.design.noise_rows],
        "max_run_s": max((float(i.get("eval_s", 0.0)) for i in result.info), default=None),
        "gridlocked_runs": int(sum(float(i.get("gridlocked", 0.0)) for i in result.info)),
        "parameters": table.to_dict(orient="records"),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(document, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
