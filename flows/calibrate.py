"""The city calibration flow: the recipe, one task call per stage."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow

from calibration import baselines
from calibration.access_demand import hourly_intervals
from calibration.config import RunConfig
from flows.access import correct_access
from flows.demand import demand_stages
from flows.matching import matched_trips_file
from flows.supply import calibrate_supply, screen_supply
from tasks import evaluation, inputs, run_folder, run_states, supply
from tasks.caching import results_in, storage_from_setting
from tasks.profiling import profiled
from tasks.run_folder import RunManifest, RunOutputs
from tasks.runners import evaluation_task_runner, evaluations_on


@flow(name="trajcal-calibrate", log_prints=True)
def calibrate(config: RunConfig, overrides: dict[str, Any] | None = None) -> RunManifest:
    """Calibrate a city's SUMO meso model from its probe trajectories and link counts.

    ``overrides`` changes a few settings of ``config`` and keeps the rest, e.g.
    ``{"penetration_rate": 0.15}`` or ``{"supply": {"max_iter": 5}}``.
    """
    # Every task's wall time and peak memory go to the run's profile.json.
    with profiled() as profile:
        run_states.close_earlier_attempts()
        if overrides:
            config = run_folder.apply_overrides(config, overrides)
        profile.write_to(Path(config.output_dir))
        # Results and cache records go where the configuration says, for this run and the next.
        with results_in(storage_from_setting(config.cache_dir, config.result_storage_block)):
            return calibration_stages(config)


def calibration_stages(config: RunConfig) -> RunManifest:
    """Run the demand stages, the parameter screening, then SPSA on the supply parameters; return what was written.

    The stages run inside the calling flow.
    """
    out = Path(config.output_dir)
    # Every check before the first write (the command line has made them; a deployment's run has not).
    penetration = inputs.check_inputs(config)
    run_folder.start_run(config)
    net_gz = inputs.build_network(config.network)
    net_file = inputs.write_network(net_gz, out / "network" / "network.net.xml")
    network = inputs.load_network(net_file)
    trips_file = matched_trips_file(config, net_file)  # raw GPS is matched first
    trips = inputs.load_trips(trips_file, network)
    counts = inputs.load_counts(config.counts, network)
    demand = demand_stages(config, net_file, network, trips, counts)
    sim_net, routes = demand.files.network, demand.files.demand["routes"]
    # Every tagged trip is scored, the ones below the speed rule (the queues) flagged.
    slow_ids = demand.cleaned.slow["trip_id"].tolist() if demand.cleaned.slow is not None else []
    observed = supply.write_observed_task(demand.weekday, demand.counted.trips, out / "supply", slow_ids)
    # each further draw of the weekday is scored on its own day's tagged probes
    draws = [([routes_j], supply.write_observed_task(weekday_j, demand.counted.trips,
                                                     out / "supply" / "draws" / f"draw{j}", slow_ids))
             for j, (weekday_j, routes_j) in enumerate(zip(demand.draws, demand.files.route_draws(), strict=True), 1)]
    # every probe day's trip times per interval: the typical weekday (supply.interval_targets)
    targets = supply.write_interval_targets(demand.counted.trips, config.intervals_s,
                                            out / "supply" / "interval_targets.csv", slow_ids,
                                            config.cleaning.score_slow_trips,
                                            reference_date=demand.weekday.reference_date)
    # where the probes waited to get on, every probe day: the queues at the network's edge
    access_edges = network.edges[["length_m", "speed_limit_mps"]]
    waits = supply.probe_access_waits(demand.counted.trips, access_edges, config.intervals_s)
    access_waits_csv = supply.write_access_waits(waits, config.intervals_s, out / "supply" / "access_waits.csv")
    supply_config, measured = supply.plan_supply(config.supply, demand.speeds)
    access = supply.access_loss_targets(waits, access_edges)  # the loss takes them when μ > 0
    screening = None
    screening_files: dict[str, Path] = {}
    if supply_config.screened:
        # Which parameters SPSA calibrates, chosen on this city's demand (supply.screening).
        with evaluations_on(_evaluation_runner(config)):
            screening = screen_supply.fn(sim_net, [routes], observed, supply_config, config.simulation, config.seed,
                                         fixed=measured, intervals_s=config.intervals_s,
                                         score_slow=config.cleaning.score_slow_trips, targets=targets,
                                         access=access)
        supply_config, screening_files = supply.apply_screening(supply_config, screening, out / "supply")
    # SPSA's evaluations on the runner the configuration names, as task runs of this flow.
    with evaluations_on(_evaluation_runner(config)):
        spsa = calibrate_supply.fn(sim_net, [routes], observed, supply_config, config.simulation, config.seed,
                                   fixed=measured, intervals_s=config.intervals_s,
                                   score_slow=config.cleaning.score_slow_trips, draws=draws, targets=targets,
                                   access=access)
    supply_files = {**screening_files, **supply.write_supply(spsa, out / "supply", measured),
                    "interval_targets_csv": out / "supply" / "interval_targets.csv",
                    "access_waits_csv": access_waits_csv}
    # Stage 10: the calibrated model beside the paper's two baselines (and the floors, for a twin's truth_dir).
    upsampled = evaluation.build_baseline_demand(demand.counted.trips, config.intervals_s,
                                                 demand.penetration_rates, demand.weekday.reference_date,
                                                 config.seed)
    baseline_files = evaluation.write_baseline_demand(upsampled, out / "baselines")
    cases = evaluation.plan_scenarios(sim_net, demand.files.demand, baseline_files, spsa, observed,
                                      config.seed, measured)
    access_files: dict[str, Path] = {}
    correction = None
    if config.access_demand.enabled:
        # where the calibrated model's waits to get on miss the probes', its departures there move
        # within the probes' sampling error (calibration.access_demand)
        hourly = supply.probe_access_waits(demand.counted.trips, access_edges, hourly_intervals(config.intervals_s),
                                           min_probes=1)
        cases[baselines.CALIBRATED], correction = correct_access(
            cases[baselines.CALIBRATED], demand.weekday.vehicles, demand.weekday.reference_date, waits, hourly,
            access_edges, counts, config.intervals_s, config.simulation, config.access_demand,
            out / "demand" / "access")
        access_files = {"access_correction_csv": out / "demand" / "access" / "access_correction.csv"}
        if correction.moved:
            access_files["routes_access"] = cases[baselines.CALIBRATED].route_file
    floor = evaluation.plan_floor(config.truth_dir, net_file, observed, out / "evaluation")
    fits = evaluation.evaluate_scenarios({**cases, **floor}, counts=counts, intervals_s=config.intervals_s,
                                         simulation=config.simulation, access_edges=access_edges)
    fits, floor_by_day = evaluation.select_typical_day_floor(fits)
    # each edge's time in every probe day's trips: where the model's time goes (calibration.edge_times)
    edge_times = evaluation.probe_edge_times(demand.counted.trips, network.edges.index, config.intervals_s)
    evaluation_files = evaluation.write_evaluation(fits, out / "evaluation", out / "metrics.json", floor_by_day,
                                                   network, waits, config.intervals_s, edge_times)
    scenario_cfg = evaluation.write_scenario_task(out / "scenario", sim_net, cases[baselines.CALIBRATED].route_file,
                                                  cases[baselines.CALIBRATED].parameters,
                                                  demand.files.zones["taz"], config.seed, config.simulation)
    report_file = evaluation.write_report_task(out / "report.html", fits, spsa, config, network,
                                               demand.files.zones["geoparquet"], demand.path_set,
                                               demand.counted.trips, demand.first_main_system, measured,
                                               screening, penetration=penetration, targets=targets,
                                               access_waits=waits,
                                               access_correction=correction.gaps if correction else None,
                                               probe_edge_times=edge_times,
                                               match_quality_file=(Path(trips_file).with_name("match_quality.parquet")
                                                                   if trips_file != Path(config.trips) else None))
    evaluation.publish_artifacts(fits, report_file, scenario_cfg)
    return run_folder.finish_run(config, network, trips, counts, RunOutputs(
        network=sim_net, zones=demand.files.zones, demand={**demand.files.demand, **access_files}, supply=supply_files,
        evaluation=evaluation_files, scenario=scenario_cfg, report=report_file,
    ))


def _evaluation_runner(config: RunConfig):
    """Return the task runner of SUMO evaluations the configuration names (threads, or a Dask cluster)."""
    return evaluation_task_runner(config.simulation.task_runner, workers=config.simulation.workers,
                                  dask_address=config.simulation.dask_address)
