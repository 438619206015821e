"""Demand side on the twin city: the method against uniform up-sampling and SUMO's routeSampler.

Every demand is simulated with the same settings — the twin's *true* supply parameters,
the same network, the same SUMO seed — so that only the demand differs. The network is the
twin's input network by default (then the supply is exactly the truth's); the method's
route file is also simulated on the speed-patched network the demand flow writes, which
shows what the stage-1 speed patch does to the same demand (``method_patched_network``).
``--demand-network patched`` puts all three demands on the patched network instead.
Each is measured against the twin's truth:

* throughput (arrived ÷ loaded), and loaded and arrived vehicles against the true trips a day;
* total trips per time-of-day interval against the truth (realised trips, mean over days);
* GEH < 5 on the counted links, per interval (mean hourly flow of the interval) and per hour;
* GEH < 5 on every link-hour of the main intervals (07-22 h) that carries traffic in the
  truth (mean over the twin's days) or in the simulation;
* each edge's daily flow against the truth: RMSE, MAE and R²;
* for the demands that replay the tagged probe trips, their travel-time errors.

The demands:

* ``method``: the demand flow (``flows.demand.estimate_demand``), its ``demand.rou.xml``;
* ``uniform``: ``calibration.demand.upsample_probes`` of the cleaned probes (the paper's
  baseline demand);
* ``routesampler``: SUMO's ``tools/routeSampler.py`` run once per interval, with the
  interval's probe routes as candidates (weighted by how often they were driven), the hourly
  link counts as an edgeData file and the up-sampled probe total of every hour as
  ``--total-count`` — the same counts and totals the method sees;
* ``truth_replay`` (reference): one true day's route file on the original network with
  another seed — the floor that day-to-day variation and simulation noise leave.

Run::

    .venv/bin/trajcal twin --out demo/twin --preset demo
    .venv/bin/python benchmarks/bench_demand_twin.py --twin demo/twin

Writes ``benchmarks/results/demand_twin.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration import cleaning, io, metrics  # noqa: E402
from calibration._errors import SimulationError  # noqa: E402
from calibration.config import RunConfig  # noqa: E402
from calibration.demand import upsample_probes, write_route_file  # noqa: E402
from calibration.network import read_network  # noqa: E402
from calibration.simulation import SimulationResult, run_simulation, sumo_home, sumo_version  # noqa: E402

HOUR_S = 3600.0
DAY_S = 86_400.0
MAIN = (1, 2, 3, 4)  # 07-10, 10-15, 15-19, 19-22 h: the intervals between warm-up and cool-down
TARGETS = {"total_trips_rel_error": 0.05, "geh_counted_share": 0.95, "geh_all_links_share": 0.85}


# --- the twin ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Twin:
    """What the benchmark reads of a twin: inputs, true parameters and the truth tables."""

    root: Path
    network: Path
    trips: Path
    counts: Path
    parameters: dict[str, Any]
    spec: dict[str, Any]
    truth_trips: pd.DataFrame
    truth_link_flow: pd.DataFrame

    @property
    def n_days(self) -> int:
        return int(self.spec["n_days"])

    @classmethod
    def read(cls, root: Path) -> Twin:
        root = Path(root)
        info = json.loads((root / "truth" / "parameters.json").read_text())
        return cls(
            root=root, network=next((root / "input").glob("network.net.xml*")),
            trips=root / "input" / "trips.parquet", counts=root / "input" / "counts.parquet",
            parameters=info, spec=info["spec"],
            truth_trips=pd.read_parquet(root / "truth" / "trips.parquet"),
            truth_link_flow=pd.read_parquet(root / "truth" / "link_flow.parquet"),
        )

    def mean_link_hour_flows(self) -> pd.DataFrame:
        """Return the true entries per edge and hour of the day, averaged over the days."""
        flows = self.truth_link_flow[self.truth_link_flow["interval"] < 24]
        mean = flows.groupby(["edge_id", "interval"])["entries"].sum() / self.n_days
        return mean.rename("flow").rename_axis(["edge_id", "hour"]).reset_index()

    def trips_per_interval(self, intervals_s: list[tuple[float, float]]) -> np.ndarray:
        """Return the true trips per day in each interval (by scheduled departure)."""
        return metrics.trips_per_interval(self.truth_trips["scheduled_depart_s"].to_numpy(),
                                          intervals_s=intervals_s, n_days=self.n_days)


def run_config(twin: Twin, work: Path, distance_threshold: float | None = None) -> RunConfig:
    """Return the run configuration of the method on the twin (defaults, the twin's rate and seed)."""
    paths = {} if distance_threshold is None else {"paths": {"distance_threshold": distance_threshold}}
    return RunConfig(
        trips=twin.trips, counts=twin.counts, network=twin.network, output_dir=work / "run",
        result_storage=work / "cache", city="bench-twin",
        penetration_rate=twin.spec["penetration_rate"], seed=twin.spec["seed"], **paths,
    )


def isolate_prefect(work: Path) -> None:
    """Give Prefect a database of its own unless a server is configured (set before importing it)."""
    if "PREFECT_API_URL" not in os.environ:
        os.environ.setdefault("PREFECT_HOME", str(work / "prefect-home"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


# --- the three demands -----------------------------------------------------------------------

def run_method(config: RunConfig) -> dict[str, Any]:
    """Run the demand flow; return its outputs, wall time and the time of each task."""
    from flows.demand import estimate_demand

    flow = estimate_demand.with_options(result_storage=config.cache_dir)
    start = time.perf_counter()
    state = flow(config, return_state=True)
    wall_s = time.perf_counter() - start
    outputs = state.result()
    return {"outputs": outputs, "wall_s": wall_s, "task_s": task_times(state.state_details.flow_run_id)}


def task_times(flow_run_id: Any, timeout_s: float = 30.0) -> dict[str, float]:
    """Return task name → run time in seconds of a flow run's tasks (summed over repeats)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter

    async def read() -> list:
        async with get_client() as client:
            return await client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": [flow_run_id]}))

    deadline = time.monotonic() + timeout_s
    while True:
        runs = asyncio.run(read())
        done = runs and all(r.state is not None and r.state.is_final() for r in runs)
        if done or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    times: dict[str, float] = {}
    for r in runs:
        name = r.name.rsplit("-", 1)[0]
        if name.startswith("estimate-flows-interval"):
            name = "estimate_flows"
        seconds = r.total_run_time.total_seconds() if r.total_run_time else 0.0
        if not seconds and r.start_time and r.end_time:
            seconds = (r.end_time - r.start_time).total_seconds()
        times[name] = times.get(name, 0.0) + seconds
    return dict(sorted(times.items(), key=lambda kv: -kv[1]))


def cleaned_probes(config: RunConfig) -> pd.DataFrame:
    """Return the probe trips the method counts as demand after cleaning (same rules, same network).

    ``attrs["penetration_rates"]`` holds their rate per interval, as the method uses it
    (``CleaningResult.effective_penetration_rates``); ``attrs["timed"]`` the ids of the
    trips whose travel time is compared (the kept ones, not those below the speed rule).
    """
    network = read_network(config.network)
    trips = io.read_trips(config.trips, known_edges=set(network.edges.index))
    result = cleaning.clean_trips(trips, network.edges, network.successors,
                                  min_speed_mph=config.cleaning.min_speed_mph,
                                  max_speed_mph=config.cleaning.max_speed_mph)
    timed = set(result.trips["trip_id"])
    if config.cleaning.slow_trips_in_demand:
        result = result.for_demand()
    kept = result.trips
    kept.attrs["timed"] = timed
    kept.attrs["penetration_rates"] = result.effective_penetration_rates(
        config.intervals_s, config.penetration_rates()).tolist()
    return kept


def uniform_routes(probes: pd.DataFrame, config: RunConfig, out: Path, seed: int) -> Path:
    """Write the uniform up-sampling of the probes as a route file."""
    demand = upsample_probes(probes, penetration_rates=probes.attrs["penetration_rates"],
                             intervals_s=config.intervals_s, seed=seed)
    return write_route_file(demand, out)


def hourly_totals(probes: pd.DataFrame, config: RunConfig) -> np.ndarray:
    """Return the up-sampled probe trips departing in each hour of the day (trips/day)."""
    n_days = probes["date"].nunique()
    rates = np.asarray(probes.attrs["penetration_rates"])
    hour = np.floor(probes["depart_s"].to_numpy(float) / HOUR_S).astype(int).clip(0, 23)
    interval = metrics.interval_of(hour * HOUR_S, config.intervals_s)
    return np.bincount(hour, weights=1.0 / (n_days * rates[interval]), minlength=24)


def write_edgedata_counts(counts: pd.DataFrame, path: Path) -> Path:
    """Write link counts as a SUMO edgeData file, one ``<interval>`` per count window (``entered``)."""
    root = ET.Element("data")
    for (begin_s, end_s), group in counts.groupby(["begin_s", "end_s"], sort=True):
        interval = ET.SubElement(root, "interval", id=f"counts_{int(begin_s)}",
                                 begin=f"{begin_s:g}", end=f"{end_s:g}")
        for edge_id, count in zip(group["edge_id"], group["count"], strict=True):
            ET.SubElement(interval, "edge", id=str(edge_id), entered=f"{count:.3f}")
    ET.indent(root, space="    ")
    with io.atomic_path(path) as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    return path


def _routes(probes: pd.DataFrame) -> pd.Series:
    """Return each probe's route as a tuple (the trip table's edges are Arrow lists)."""
    return pd.Series([tuple(edges) for edges in probes["edges"].tolist()], index=probes.index, dtype=object)


def write_candidate_routes(probes: pd.DataFrame, path: Path) -> Path:
    """Write the distinct probe routes with ``probability`` = how many probe trips drove each."""
    frequency = _routes(probes).value_counts(sort=True)
    root = ET.Element("routes")
    for i, (edges, n) in enumerate(frequency.items()):
        ET.SubElement(root, "route", id=f"c{i}", edges=" ".join(edges), probability=str(int(n)))
    with io.atomic_path(path) as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    return path


def routesampler_routes(probes: pd.DataFrame, counts: pd.DataFrame, config: RunConfig, work: Path,
                        seed: int, *, timeout_s: float = 1800.0) -> tuple[list[Path], dict[str, Any]]:
    """Run routeSampler once per interval; return its route files and what it was given."""
    work.mkdir(parents=True, exist_ok=True)
    edgedata = write_edgedata_counts(counts, work / "counts.edgedata.xml")
    totals = np.round(hourly_totals(probes, config)).astype(int)
    script = sumo_home() / "tools" / "routeSampler.py"
    env = os.environ | {"SUMO_HOME": str(sumo_home())}
    files, log = [], {"calls": [], "candidate_routes": [], "total_count": totals.tolist()}
    for k, (begin_s, end_s) in enumerate(config.intervals_s):
        in_k = (probes["depart_s"] >= begin_s) & (probes["depart_s"] < end_s)
        candidates = write_candidate_routes(probes[in_k], work / f"candidates_{k}.rou.xml")
        hours = range(int(begin_s // HOUR_S), int(np.ceil(end_s / HOUR_S)))
        out = work / f"routesampler_{k}.rou.xml"
        command = [
            sys.executable, str(script), "--route-files", str(candidates), "--edgedata-files", str(edgedata),
            "--output-file", str(out), "--begin", f"{begin_s:g}", "--end", f"{end_s:g}",
            "--interval", f"{HOUR_S:g}", "--total-count", ",".join(str(totals[h]) for h in hours),
            "--weighted", "--seed", str(seed + k), "--prefix", f"rs{k}_",
        ]
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout_s, check=False)
        if done.returncode != 0:
            msg = f"routeSampler failed on interval {k}:\n{done.stderr[-3000:]}\n{' '.join(command)}"
            raise RuntimeError(msg)
        log["calls"].append({"interval": k, "wall_s": time.perf_counter() - start,
                             "command": " ".join(command[1:]), "stdout_tail": done.stdout[-600:],
                             "stderr_tail": done.stderr[-600:]})
        log["candidate_routes"].append(int(_routes(probes[in_k]).nunique()))
        files.append(out)
    return files, log


# --- simulation and measures -------------------------------------------------------------------

def scheduled_departures(route_files: list[Path]) -> np.ndarray:
    """Return the ``depart`` of every vehicle in the route files (seconds)."""
    departs = []
    for path in route_files:
        for _, elem in ET.iterparse(path, events=("end",)):
            if elem.tag == "vehicle":
                departs.append(float(elem.get("depart")))
                elem.clear()
    return np.asarray(departs)


def simulate(net: Path, routes: list[Path], twin: Twin, *, seed: int, timeout_s: float) -> SimulationResult:
    """Return one SUMO meso run of ``routes`` with the twin's true supply parameters."""
    return run_simulation(net, routes, parameters=twin.parameters["true_parameters"], seed=seed,
                          timeout_s=timeout_s, record_routes=True)


def evaluate(sim: SimulationResult, departures: np.ndarray, twin: Twin, counts: pd.DataFrame,
             intervals_s: list[tuple[float, float]], observed_tt: pd.DataFrame | None) -> dict[str, Any]:
    """Return every measure of one simulated demand against the twin's truth."""
    labels = [f"{b / HOUR_S:g}-{e / HOUR_S:g}h" for b, e in intervals_s]
    main_s = [intervals_s[k] for k in MAIN]
    truth_trips_day = float(len(twin.truth_trips) / twin.n_days)
    arrived = float(sim.trips["arrived"].sum())

    # totals per interval
    est = metrics.trips_per_interval(departures, intervals_s=intervals_s)
    true = twin.trips_per_interval(intervals_s)
    rel = est / true - 1.0

    # link flows: the simulation's entries per edge and hour, the truth's mean over days
    sim_flows = metrics.link_hour_flows(sim.trips, begin_s=0.0, end_s=DAY_S)
    truth_flows = twin.mean_link_hour_flows()
    count_links = sorted(counts["edge_id"].unique())
    observed_hourly = counts.assign(hour=(counts["begin_s"] // HOUR_S).astype(int),
                                    flow=counts["count"])[["edge_id", "hour", "flow"]]
    sim_counted = metrics.link_hour_flows(sim.trips, edges=count_links, begin_s=0.0, end_s=DAY_S)
    sim_iv = metrics.interval_flows(sim_counted, intervals_s=intervals_s)
    obs_iv = metrics.interval_flows(observed_hourly, intervals_s=intervals_s)
    both_iv = sim_iv.merge(obs_iv, on=["edge_id", "interval"], suffixes=("_sim", "_obs"))
    both_iv["geh"] = metrics.geh(both_iv["flow_vph_sim"], both_iv["flow_vph_obs"])
    main_iv = both_iv["interval"].isin(MAIN)
    counted_hours = metrics.geh_share_by_interval(sim_counted, observed_hourly, intervals_s=main_s)
    all_links = metrics.geh_share_by_interval(sim_flows, truth_flows, intervals_s=main_s)

    # daily flow per edge (entries before midnight), edges with traffic on either side
    daily = (sim_flows.groupby("edge_id")["flow"].sum().rename("sim").to_frame()
             .join(truth_flows.groupby("edge_id")["flow"].sum().rename("truth"), how="outer").fillna(0.0))

    # travel times
    trips = sim.trips
    scheduled = trips["depart_s"] - trips["depart_delay_s"]
    k_sim = metrics.interval_of(scheduled.to_numpy(float), intervals_s)
    k_true = metrics.interval_of(twin.truth_trips["scheduled_depart_s"].to_numpy(), intervals_s)
    true_arrived = twin.truth_trips["arrived"].to_numpy(bool)
    mean_tt = {
        labels[k]: {
            "simulated_s": float(trips.loc[(k_sim == k) & trips["arrived"], "travel_time_s"].mean()),
            "truth_s": float(twin.truth_trips.loc[(k_true == k) & true_arrived, "travel_time_s"].mean()),
        } for k in range(len(intervals_s))
    }
    result: dict[str, Any] = {
        "throughput": metrics.throughput(sim),
        "loaded": float(sim.summary.get("loaded", len(trips))),
        "scheduled": int(len(departures)),
        "arrived": arrived,
        "truth_trips_per_day": truth_trips_day,
        "loaded_vs_truth": float(sim.summary.get("loaded", len(trips))) / truth_trips_day,
        "completed_share_of_truth": arrived / truth_trips_day,
        "total_trips_by_interval": dict(zip(labels, est.tolist(), strict=True)),
        "truth_trips_by_interval": dict(zip(labels, true.tolist(), strict=True)),
        "total_trips_error_by_interval": dict(zip(labels, rel.tolist(), strict=True)),
        "total_trips_max_abs_error_main": float(np.abs(rel[list(MAIN)]).max()),
        "total_trips_max_abs_error_all": float(np.abs(rel).max()),
        "geh_counted_share": float((both_iv["geh"] < metrics.GEH_THRESHOLD).mean()),
        "geh_counted_share_main": float((both_iv.loc[main_iv, "geh"] < metrics.GEH_THRESHOLD).mean()),
        "geh_counted_link_intervals": int(len(both_iv)),
        "geh_counted_hours_share_main": float(counted_hours["geh_share"].iloc[-1]),
        "geh_counted_by_interval": {
            labels[k]: float((g["geh"] < metrics.GEH_THRESHOLD).mean()) for k, g in both_iv.groupby("interval")},
        "geh_all_links_share": float(all_links["geh_share"].iloc[-1]),
        "geh_all_links_link_hours": int(all_links["n"].iloc[-1]),
        "geh_all_links_median": float(all_links["geh_median"].iloc[-1]),
        "geh_all_links_by_interval": {
            labels[k]: float(v) for k, v in zip(MAIN, all_links["geh_share"].iloc[:-1], strict=True)},
        "edge_daily_flow": metrics.flow_errors(daily["sim"].to_numpy(), daily["truth"].to_numpy()),
        "mean_travel_time_by_interval": mean_tt,
        "teleports": float(sim.summary.get("teleports", 0.0)),
        "simulation_wall_s": float(sim.summary.get("wall_time_s", float("nan"))),
    }
    if observed_tt is not None:
        tagged = trips[trips["vehicle_id"].str.startswith("probe_")]
        simulated = pd.Series(tagged["travel_time_s"].to_numpy(),
                              index=tagged["vehicle_id"].str.removeprefix("probe_").to_numpy())
        obs = observed_tt.set_index("trip_id")
        obs = obs[obs.index.isin(simulated.index)]
        table = metrics.travel_time_errors_by_interval(simulated, obs["travel_time_s"], obs["depart_s"],
                                                       intervals_s=main_s)
        result["tagged_probe_travel_time_main"] = table.iloc[-1].drop(["interval", "begin_s", "end_s"]).to_dict()
    return result


def targets(result: dict[str, Any]) -> dict[str, bool]:
    """Return which of the issue's thresholds a demand meets."""
    return {
        "total_trips_within_5pct_main": result["total_trips_max_abs_error_main"] <= TARGETS["total_trips_rel_error"],
        "total_trips_within_5pct_all": result["total_trips_max_abs_error_all"] <= TARGETS["total_trips_rel_error"],
        "geh_counted_95pct": result["geh_counted_share"] >= TARGETS["geh_counted_share"],
        "geh_all_links_85pct": result["geh_all_links_share"] >= TARGETS["geh_all_links_share"],
    }


# --- the run -------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, write its JSON and return it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--twin", type=Path, required=True, help="a twin built by `trajcal twin`")
    parser.add_argument("--work", type=Path, help="working folder (default: a new temporary one)")
    parser.add_argument("--seed", type=int, default=101, help="SUMO seed of every compared run")
    parser.add_argument("--timeout-s", type=float, default=3600.0, help="wall-clock limit of one SUMO run")
    parser.add_argument("--no-truth-replay", action="store_true", help="skip the reference run of a true day")
    parser.add_argument("--demand-network", choices=["input", "patched"], default="input",
                        help="network of the three compared demands: the twin's (true supply) or the "
                             "method's speed-patched one")
    parser.add_argument("--no-patched-run", action="store_true",
                        help="skip the extra run of the method's demand on the patched network")
    parser.add_argument("--distance-threshold", type=float, default=None,
                        help="paths.distance_threshold of the method (default: the configuration's)")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/demand_twin.json"))
    args = parser.parse_args(argv)

    started = dt.datetime.now().astimezone()
    work = (args.work or Path(tempfile.mkdtemp(prefix="bench-demand-twin-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    isolate_prefect(work)
    twin = Twin.read(args.twin)
    config = run_config(twin, work, args.distance_threshold)
    counts = io.read_counts(config.counts)
    say = lambda msg: print(f"[bench-demand-twin] {msg}", file=sys.stderr, flush=True)  # noqa: E731

    say(f"method: demand flow on {twin.root}")
    method = run_method(config)
    patched = Path(method["outputs"]["network"])
    net = patched if args.demand_network == "patched" else twin.network
    demands: dict[str, list[Path]] = {"method": [Path(method["outputs"]["demand"]["routes"])]}
    say(f"method: {method['wall_s']:.0f} s")

    probes = cleaned_probes(config)
    timed = probes[probes["trip_id"].isin(probes.attrs["timed"])]
    observed_tt = timed.assign(travel_time_s=timed["arrival_s"] - timed["depart_s"])[
        ["trip_id", "depart_s", "travel_time_s"]]
    demands["uniform"] = [uniform_routes(probes, config, work / "uniform.rou.xml", args.seed)]
    start = time.perf_counter()
    demands["routesampler"], sampler_log = routesampler_routes(probes, counts, config, work / "routesampler", args.seed)
    sampler_log["wall_s"] = time.perf_counter() - start
    say(f"routeSampler: {sampler_log['wall_s']:.0f} s")

    runs = [(name, net, routes, name != "routesampler") for name, routes in demands.items()]
    if args.demand_network == "input" and not args.no_patched_run:
        runs.append(("method_patched_network", patched, demands["method"], True))
    if not args.no_truth_replay:
        runs.append(("truth_replay", twin.network, [twin.root / "truth" / "routes" / "day0.rou.xml"], False))
    results: dict[str, Any] = {}
    for name, network, routes, tagged in runs:
        departures = scheduled_departures(routes)
        say(f"{name}: simulating {len(departures):,} vehicles on {network.name}")
        try:
            sim = simulate(network, routes, twin, seed=args.seed, timeout_s=args.timeout_s)
        except SimulationError as exc:  # a gridlocked demand is a result, not a crash of the benchmark
            results[name] = {"failed": str(exc)[:2000], "network": str(network)}
            say(f"{name}: simulation failed: {str(exc)[:300]}")
            continue
        results[name] = evaluate(sim, departures, twin, counts, config.intervals_s,
                                 observed_tt if tagged else None)
        results[name]["targets"] = targets(results[name])
        results[name]["network"] = str(network)
        say(f"{name}: throughput {results[name]['throughput']:.3f}, GEH counted "
            f"{results[name]['geh_counted_share']:.2f}, all links {results[name]['geh_all_links_share']:.2f}, "
            f"{results[name]['simulation_wall_s']:.0f} s")

    summary = {
        "benchmark": "demand_twin",
        "started": started.isoformat(timespec="seconds"),
        "wall_s": (dt.datetime.now().astimezone() - started).total_seconds(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "twin": {"root": str(twin.root), "spec": twin.spec, "count_links": twin.parameters.get("count_links"),
                 "true_parameters": twin.parameters["true_parameters"], "n_probes": twin.parameters.get("n_probes")},
        "settings": {"sumo_seed": args.seed, "demand_network": args.demand_network,
                     "network_for_truth_replay": "the twin's input network", "sumo_version": sumo_version(),
                     "intervals_h": config.intervals_h, "main_intervals": list(MAIN),
                     "targets": TARGETS, "platform": platform.platform(), "cpus": os.cpu_count()},
        "method_flow": {"wall_s": method["wall_s"], "task_s": method["task_s"]},
        "routesampler": sampler_log,
        "cleaned_probes": int(len(probes)),
        "methods": results,
    }
    io.write_json(args.output, summary)
    say(f"wrote {args.output}")
    return summary


if __name__ == "__main__":
    main()
