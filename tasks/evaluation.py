"""Tasks of stage 10: the scenarios' SUMO runs and fits, the report, the scenario folder, artifacts.

Each scenario run is cached under its inputs' contents, θ, the seed and the SUMO
version; the writers are not cached (cheap, and a run into a new folder must find
its files). The baselines and the floor run side by side with the calibrated
scenario, each a SUMO process of its own; a baseline that fails is left out of the
comparison with a warning, the calibrated scenario failing fails the run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from prefect import get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE

from calibration import baselines, io, report, scenario, supply
from calibration import parameters as param_space
from calibration.access_waits import compare_access_waits
from calibration.assignment import IntervalSystem
from calibration.config import RunConfig, SimulationConfig, dump_config
from calibration.demand import Demand, write_route_file
from calibration.edge_times import compare_edge_times, edge_times
from calibration.evaluation import ScenarioFit, comparison_table, interval_label, metrics_document
from calibration.network import Network, read_network
from calibration.paths import PathSet
from calibration.plausibility import PenetrationCheck
from calibration.screening import ScreeningResult
from calibration.simulation import sumo_version
from calibration.spsa import SPSAResult
from tasks.caching import CONTENT_INPUTS, ContentInputs
from tasks.writing import writer


@dataclass(frozen=True)
class ScenarioCase:
    """One scenario to simulate: its network, demand, parameters, and what it is scored against.

    ``vehicles_file`` is the demand's vehicle table (Parquet); None reads the vehicles
    from the route file. ``observed_file`` holds O_k keyed by the route file's vehicle ids.
    """

    net_file: Path
    route_file: Path
    vehicles_file: Path | None
    parameters: dict
    observed_file: Path
    seed: int
    additional_files: tuple[Path, ...] = field(default_factory=tuple)
    microscopic: bool = False  # SUMO micro: a floor of a twin whose truth was micro


@task(cache_policy=CONTENT_INPUTS, persist_result=True)
def build_baseline_demand(trips: pd.DataFrame, intervals_s: list[tuple[float, float]],
                          penetration_rates: list[float], reference_date: object, seed: int) -> Demand:
    """Return the baselines' demand: the probes uniformly up-sampled, the method's reference day tagged."""
    demand = baselines.upsampled_demand(trips, penetration_rates=penetration_rates, intervals_s=intervals_s,
                                        reference_date=reference_date, seed=seed)
    get_run_logger().info("up-sampled demand: %d vehicles, %d tagged probe trips",
                          len(demand.vehicles), int(demand.vehicles["is_probe"].sum()))
    return demand


@writer()
def write_baseline_demand(demand: Demand, out_dir: Path) -> dict[str, Path]:
    """Write the up-sampled demand's route file and vehicle table."""
    return {
        "routes": write_route_file(demand, out_dir / "upsampled.rou.xml"),
        "vehicles": io.write_table(out_dir / "upsampled_vehicles.parquet", demand.vehicles),
    }


@task(cache_policy=NO_CACHE)
def plan_scenarios(net_file: Path, demand_files: Mapping[str, Path], baseline_files: Mapping[str, Path],
                   spsa: SPSAResult, observed_file: Path, seed: int,
                   fixed: Mapping[str, param_space.ParameterValue] | None = None) -> dict[str, ScenarioCase]:
    """Return the calibrated scenario and the paper's two baselines, all on the network SPSA used."""
    calibrated = supply.calibrated_values(spsa, fixed)
    raised = baselines.raised_capacity_parameters()
    net_file = Path(net_file)
    return {
        baselines.BASELINE_1: ScenarioCase(net_file, Path(baseline_files["routes"]),
                                           Path(baseline_files["vehicles"]), raised, Path(observed_file), seed),
        baselines.BASELINE_2: ScenarioCase(net_file, Path(baseline_files["routes"]),
                                           Path(baseline_files["vehicles"]), calibrated, Path(observed_file), seed),
        baselines.CALIBRATED: ScenarioCase(net_file, Path(demand_files["routes"]), Path(demand_files["vehicles"]),
                                           calibrated, Path(observed_file), seed),
    }


@task(cache_policy=NO_CACHE)
def plan_floor(truth_dir: Path | None, net_file: Path, observed_file: Path, out_dir: Path) -> dict[str, ScenarioCase]:
    """Return the floors when the configuration names a twin city's truth (``truth_dir``), else nothing.

    The floor re-simulates the reference day's true demand; the typical-day floor runs
    once per other twin day (``Floor (typical day) d<day>``), of which
    `select_typical_day_floor` keeps the median. ``net_file`` is the city's own network
    (the truth was simulated on it, not on the speed-patched one). Only here does a run
    import the twin package, and only for a twin: a real city's run never does.
    """
    if truth_dir is None:
        return {}
    from twincity import floor as twin_floor

    out_dir = Path(out_dir)
    case = twin_floor.floor_case(Path(truth_dir), pd.read_parquet(observed_file))
    observed = io.write_table(out_dir / "floor_observed_travel_times.parquet", case.observed)
    get_run_logger().info("floor: twin day %d, true parameters, seed %d%s", case.day, case.seed,
                          ", SUMO micro as the truth" if case.microscopic else "")
    cases = {baselines.FLOOR: ScenarioCase(Path(net_file), case.route_file, None, case.parameters, observed,
                                           case.seed, microscopic=case.microscopic)}
    for day, routes in twin_floor.typical_day_route_files(Path(truth_dir), case, out_dir).items():
        cases[f"{baselines.TYPICAL_DAY_FLOOR} d{day}"] = ScenarioCase(
            Path(net_file), routes, None, case.parameters, observed, case.seed, microscopic=case.microscopic)
    return cases


@task(cache_policy=NO_CACHE)
def select_typical_day_floor(fits: Mapping[str, ScenarioFit]) -> tuple[dict[str, ScenarioFit], dict[str, float]]:
    """Return ``fits`` with the per-day typical-day floors replaced by their median one, and each day's MSE."""
    prefix = f"{baselines.TYPICAL_DAY_FLOOR} d"
    per_day = {name: fit for name, fit in fits.items() if name.startswith(prefix)}
    kept = {name: fit for name, fit in fits.items() if name not in per_day}
    if not per_day:
        return kept, {}
    floor, mses = baselines.typical_day_floor(per_day)
    kept[baselines.TYPICAL_DAY_FLOOR] = floor
    by_day = {name.removeprefix(prefix): mse for name, mse in mses.items()}
    get_run_logger().info("typical-day floor: median of %d other days, MSE %.0f s² (days: %s)", len(by_day),
                          floor.mse_s2, ", ".join(f"{day} {mse:.0f}" for day, mse in by_day.items()))
    return kept, by_day


# The name only labels the run: the access correction's run of the calibrated model at its
# seed is the evaluation's, from the cache.
@task(cache_policy=ContentInputs(exclude=["name"]), persist_result=True, retries=1, retry_delay_seconds=2,
      task_run_name="simulate-{name}", tags=["sumo"])
def simulate_scenario(name: str, case: ScenarioCase, counts: pd.DataFrame,
                      intervals_s: list[tuple[float, float]], simulation: SimulationConfig,
                      sumo: str, access_edges: pd.DataFrame | None = None) -> ScenarioFit:
    """Return the fit of one scenario's full-weekday SUMO meso run (cached under its inputs and SUMO).

    ``access_edges``: the city network's lengths and limits, to read where the vehicles
    waited to get on as the probes' waits were read.
    """
    vehicles = pd.read_parquet(case.vehicles_file) if case.vehicles_file is not None else None
    # A gridlocked scenario stops at max_teleports as SPSA's runs do: near capacity a floor
    # re-simulated on another seed can jam, and would otherwise run until timeout_s, twice.
    fit, sim = baselines.simulate_and_evaluate(
        case.net_file, case.route_file, case.parameters, observed=pd.read_parquet(case.observed_file),
        counts=counts, vehicles=vehicles, intervals_s=intervals_s,
        edge_length_m=read_network(case.net_file).edges["length_m"], seed=case.seed,
        additional_files=case.additional_files, timeout_s=simulation.timeout_s,
        time_to_teleport_s=simulation.time_to_teleport_s, microscopic=case.microscopic,
        max_teleports=simulation.max_teleports, access_edges=access_edges,
    )
    logger = get_run_logger()
    if sim.summary.get("gridlocked"):
        logger.warning("%s gridlocked: SUMO stopped it after %d teleports (simulation.max_teleports); its trips "
                       "not arrived by then count as not completed", name, simulation.max_teleports or 0)
    logger.info("%s: throughput %.1f%%, MSE %.0f s², MAPE %.1f%%, GEH<5 %.0f%%", name,
                100 * fit.throughput, fit.mse_s2, 100 * fit.mape, 100 * fit.geh_share_below_5)
    return fit


def evaluate_scenarios(cases: Mapping[str, ScenarioCase], *, counts: pd.DataFrame,
                       intervals_s: Sequence[tuple[float, float]], simulation: SimulationConfig,
                       required: Sequence[str] = (baselines.CALIBRATED,),
                       access_edges: pd.DataFrame | None = None) -> dict[str, ScenarioFit]:
    """Return the fit of every scenario, ``simulation.workers`` SUMO runs at a time.

    Called inside a flow. With ``access_edges`` (``length_m``, ``speed_limit_mps``) each fit
    carries where its vehicles waited to get on. A scenario not in ``required`` whose run fails is left out
    with a warning (a baseline that gridlocks past the timeout says something, but must
    not cost the calibration); a required one failing raises.
    """
    version = sumo_version()
    names = list(cases)
    fits: dict[str, ScenarioFit] = {}
    logger = get_run_logger()
    for start in range(0, len(names), simulation.workers):
        wave = names[start:start + simulation.workers]
        futures = {n: simulate_scenario.submit(n, cases[n], counts, list(intervals_s), simulation, version,
                                                     access_edges)
                   for n in wave}
        for name, future in futures.items():
            state = future.wait() or future.state
            if state.is_completed():
                fits[name] = future.result()
            elif name in required:
                future.result()  # raises the run's error
            else:
                logger.warning("scenario %s failed and is left out of the comparison: %s", name, state.message)
    return {n: fits[n] for n in names if n in fits}


@task(cache_policy=NO_CACHE)  # about a second over every probe day's trips
def probe_edge_times(trips: pd.DataFrame, edge_ids: pd.Index,
                     intervals_s: Sequence[tuple[float, float]]) -> pd.DataFrame:
    """Return every probe day's time on each edge, per interval (`calibration.edge_times.edge_times`)."""
    return edge_times(trips, edge_ids, intervals_s)


@writer(outputs=("out_dir", "metrics_file"))
def write_evaluation(fits: Mapping[str, ScenarioFit], out_dir: Path, metrics_file: Path | None = None,
                     floor_by_day: Mapping[str, float] | None = None,
                     network: Network | None = None, probe_access_waits: pd.DataFrame | None = None,
                     intervals_s: Sequence[tuple[float, float]] = (),
                     probe_edge_times: pd.DataFrame | None = None) -> dict[str, Path]:
    """Write the evaluation's files; return their paths by name.

    The comparison table (CSV, Parquet), the by-interval figures, each scenario's trips and
    edge errors, metrics.json, and (with ``network``) the calibrated model's edge errors as GeoJSON.
    With ``probe_access_waits`` (and ``intervals_s``, to label them) where the probes waited
    to get on beside each scenario's vehicles (CSV), and with ``network`` too the calibrated
    model's as GeoJSON lines. With ``probe_edge_times`` each edge's time in the probes beside
    each scenario's (CSV; the calibrated model's as GeoJSON lines with ``network``).
    """
    out_dir = Path(out_dir)
    written = {}
    labels = [interval_label(b, e) for b, e in intervals_s]
    if probe_edge_times is not None:
        compared = compare_edge_times(probe_edge_times, {n: fit.edge_times for n, fit in fits.items()
                                                         if len(fit.edge_times)})
        compared = compared.assign(interval=[labels[k] for k in compared["interval"]]) if labels else compared
        written["edge_times_csv"] = io.write_text(out_dir / "edge_times.csv", compared.round(2).to_csv(index=False))
        calibrated = compared[compared["scenario"] == baselines.CALIBRATED]
        _log_edge_times(calibrated)
        if network is not None and len(calibrated):
            written["edge_times_geojson"] = io.write_edge_lines(
                calibrated.drop(columns="scenario"), network.edges["shape_lonlat"], out_dir / "edge_times.geojson")
    if probe_access_waits is not None:
        compared = compare_access_waits(probe_access_waits, {n: fit.access_waits for n, fit in fits.items()
                                                             if len(fit.access_waits)})
        compared = compared.assign(interval=[labels[k] for k in compared["interval"]]) if labels else compared
        written["access_waits_csv"] = io.write_text(out_dir / "access_waits.csv",
                                                    compared.round(1).to_csv(index=False))
        calibrated = compared[compared["scenario"] == baselines.CALIBRATED]
        if network is not None and len(calibrated):
            written["access_waits_geojson"] = io.write_edge_lines(
                calibrated.drop(columns="scenario"), network.edges["shape_lonlat"], out_dir / "access_waits.geojson")
    if metrics_file is not None:
        extra = {"typical_day_floor_mse_by_day": dict(floor_by_day)} if floor_by_day else {}
        written["metrics"] = io.write_json(Path(metrics_file), metrics_document(fits, **extra))
    table = comparison_table(fits)
    by_interval = pd.concat([fit.by_interval.assign(scenario=n) for n, fit in fits.items()], ignore_index=True)
    trips = pd.concat([fit.trips.assign(scenario=n) for n, fit in fits.items()], ignore_index=True)
    counts = pd.concat([fit.counts.assign(scenario=n) for n, fit in fits.items()], ignore_index=True)
    edges = pd.concat([fit.edges.assign(scenario=n) for n, fit in fits.items()], ignore_index=True)
    if network is not None and baselines.CALIBRATED in fits:
        written["edge_errors_geojson"] = io.write_edge_lines(
            fits[baselines.CALIBRATED].edges, network.edges["shape_lonlat"], out_dir / "edge_errors.geojson")
    return {
        **written,
        "edge_errors": io.write_table(out_dir / "edge_errors.parquet", edges),
        "comparison": io.write_table(out_dir / "comparison.parquet", table),
        "comparison_csv": io.write_text(out_dir / "comparison.csv", table.to_csv(index=False)),
        "by_interval": io.write_table(out_dir / "by_interval.parquet", by_interval),
        "trips": io.write_table(out_dir / "tagged_trips.parquet", trips),
        "counts": io.write_table(out_dir / "link_counts.parquet", counts),
    }


def _log_edge_times(calibrated: pd.DataFrame, top: int = 3) -> None:
    """Log how many edge-intervals the calibrated model is off the probes on, and the largest (by vehicle-hours)."""
    if not len(calibrated):
        return
    off = calibrated[calibrated["off"]]
    get_run_logger().info(
        "edge times: the calibrated model is off the probes (beyond 10 s and their day-to-day noise) on %d of %d "
        "edge-intervals%s", len(off), len(calibrated),
        ("; largest " + "; ".join(f"{r.edge_id} {r.interval} {r.probe_mean_time_s:.0f} s in the probes, "
                                  f"{r.mean_time_s:.0f} s in the model" for r in off.head(top).itertuples()))
        if len(off) else "")


@writer()
def write_scenario_task(out_dir: Path, net_file: Path, route_file: Path, parameters: dict,
                        taz_file: Path | None, seed: int, simulation: SimulationConfig) -> Path:
    """Write the calibrated model as a SUMO scenario folder; return its ``scenario.sumocfg``."""
    config = scenario.write_scenario(Path(out_dir), Path(net_file), Path(route_file), parameters,
                                     taz_file=Path(taz_file) if taz_file else None, seed=seed,
                                     time_to_teleport_s=simulation.time_to_teleport_s)
    io.write_json(Path(out_dir) / "parameters.json", {
        name: {"value": value, "sumo": param_space.PARAMETER_SPACE[name].sumo,
               "unit": param_space.PARAMETER_SPACE[name].unit}
        for name, value in parameters.items()
    })
    get_run_logger().info("scenario folder: sumo -c %s", config)
    return config


# The screening's wall time is that of the run it came from: a re-run that takes the screening from
# the cache keeps the report of the run that did the work.
@writer(outputs=("out_file",), unkeyed=("screening.wall_time_s",))
def write_report_task(out_file: Path, fits: Mapping[str, ScenarioFit], spsa: SPSAResult | None,
                      config: RunConfig, network: Network | None = None, zones_file: Path | None = None,
                      path_set: PathSet | None = None, trips: pd.DataFrame | None = None,
                      system: IntervalSystem | None = None, measured: Mapping | None = None,
                      screening: ScreeningResult | None = None,
                      penetration: PenetrationCheck | None = None,
                      match_quality_file: Path | None = None,
                      targets: Sequence[supply.IntervalTarget] = (),
                      access_waits: pd.DataFrame | None = None,
                      access_correction: pd.DataFrame | None = None,
                      probe_edge_times: pd.DataFrame | None = None) -> Path:
    """Write the one-file HTML report of the run; return its path.

    ``measured``: parameters fixed by measurement; ``targets``: every probe day's trip times per
    interval; ``access_waits``: where every probe day's probes waited to get on;
    ``access_correction``: the access correction's gaps; ``probe_edge_times``: every probe
    day's time on each edge.
    """
    zones = None
    if zones_file is not None and Path(zones_file).exists():
        import geopandas

        zones = geopandas.read_parquet(zones_file)
    path = report.write_report(
        Path(out_file), fits, spsa=spsa, config_yaml=dump_config(config), zones=zones, network=network,
        path_set=path_set, trips=trips, system=system, title=f"trajcal calibration report: {config.city}",
        fixed_parameters=measured, screening=screening, penetration=penetration,
        match_quality=pd.read_parquet(match_quality_file) if match_quality_file is not None else None,
        targets=targets, access_waits=access_waits, access_correction=access_correction,
        edge_times=probe_edge_times)
    get_run_logger().info("report: %s", path)
    return path


@task(cache_policy=NO_CACHE)
def publish_artifacts(fits: Mapping[str, ScenarioFit], report_file: Path | None = None,
                      scenario_config: Path | None = None) -> None:
    """Publish the comparison table and the key figures as Prefect artifacts (shown in the UI)."""
    table = report.format_comparison(report.artifact_table(comparison_table(fits)))
    create_table_artifact(table=table.to_dict(orient="records"), key="scenario-comparison",
                          description="Throughput and travel-time fit of the calibrated model and the baselines")
    create_markdown_artifact(markdown=report.result_markdown(fits, report_file, scenario_config),
                             key="calibration-summary", description="Key figures of the calibration run")
