"""Congestion the model must form: every tagged trip scored from its scheduled departure, per preset and probe draw.

For each twin preset (``demo``, ``jam``) and each probe draw (``trajcal twin --probe-seed N``)
this builds the twin and calibrates it (the two commands of ``make demo``, in a fresh folder
with an empty cache), then measures against the twin's truth:

* from the run's ``metrics.json``: the travel-time MSE over every tagged trip of the
  reference day that departs 7-22 h (the trips below 5 mph too, each scored from its
  scheduled departure) of the method, the typical-day floor, the same-day floor and the
  paper's baselines 1 and 2, and their throughput;
* from three more SUMO runs of the calibrated scenario (the method's demand with the calibrated
  parameters, the run's seed and the next two, routes recorded; ``--runs``): the mean time
  loss of each main interval over the runs against the truth's over its days (a trip's time
  loss: its time from the scheduled departure, the wait to get onto the network included,
  less its route's time at the speed limits, `route_time_at_limits_s`; SUMO's ``timeLoss``
  plus ``departDelay`` beside it as ``..._sumo``; the trip in the interval of its scheduled
  departure); and GEH < 5 on every link-hour of 7-22 h that carries traffic in the truth
  (mean over days) or the run, the worst of the runs.

Writes ``benchmarks/results/congestion.json``::

    {"presets": {"demo": P, "jam": P}}
    P = {"truth_outside_model", "slow_probe_share", "mean_depart_delay_s",
         "draws": [{"probe_seed", "method": {"tt_mse_s2", "throughput",
                    "time_loss_error_by_interval": {interval: relative error}, "geh_all_links_share"},
                    "floor_typical_day": {"tt_mse_s2"}, "floor": {"tt_mse_s2"},
                    "baseline1": {...}, "baseline2": {...}}]}

``truth_day_spread`` beside them is the yardstick of the time-loss target: each of the truth's
days against the mean of its other days, and how many of them are within 10 % in every main
interval (``spread --twin <twin>`` adds it to results measured before it).

A preset the installed ``trajcal twin`` does not offer is recorded as missing. Run::

    .venv/bin/python benchmarks/bench_congestion.py --presets demo jam --probe-seeds 2 3 4

``diagnose`` takes one finished run apart on the twin's truth, one SUMO run per case (the
method's demand with the true parameters, the true demand with the calibrated ones, both
calibrated, and the truth re-simulated), each with the same figures::

    .venv/bin/python benchmarks/bench_congestion.py diagnose --twin demo/twin

``waits`` says how typical the reference day is (each main interval's mean trip time on it and
over every probe day) and where trips wait to get on, truth against the model::

    .venv/bin/python benchmarks/bench_congestion.py waits --twin jam/twin --output waits.json \
        --edges=142575661#1,-318210373#1,-318210373#0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration import metrics  # noqa: E402
from calibration import parameters as param_space  # noqa: E402
from calibration.cleaning import MPS_PER_MPH  # noqa: E402
from calibration.network import read_network  # noqa: E402
from calibration.network_update import time_at_limit_s  # noqa: E402
from calibration.scenario import read_route_vehicles  # noqa: E402
from calibration.simulation import SimulationResult, run_simulation, trip_time_s  # noqa: E402
from calibration.supply import LossTerms, travel_time_loss  # noqa: E402
from twincity.floor import floor_case  # noqa: E402

TRAJCAL = [sys.executable, "-m", "flows.cli"]
DEFAULT_OUTPUT = ROOT / "benchmarks" / "results" / "congestion.json"
HOUR_S = 3600.0
DAY_S = 86_400.0
SLOW_MPS = 5.0 * MPS_PER_MPH
NAMES = {"Calibrated": "method", "Baseline 1": "baseline1", "Baseline 2": "baseline2", "Floor": "floor",
         "Floor (typical day)": "floor_typical_day"}
TARGETS = {"method_over_floor_typical_day": 1.25, "time_loss_rel_error": 0.10, "throughput": 0.99,
           "geh_all_links_share": 0.95, "method_over_baseline1": 0.2, "method_over_baseline2": 0.25}


# --- what a run is measured with -----------------------------------------------------------

def interval_labels(intervals_s: list[tuple[float, float]]) -> list[str]:
    return [f"{b / HOUR_S:02.0f}-{e / HOUR_S:02.0f} h" for b, e in intervals_s]


def time_loss_by_interval(scheduled_s: np.ndarray, time_loss_s: np.ndarray, depart_delay_s: np.ndarray,
                          arrived: np.ndarray, intervals_s: list[tuple[float, float]],
                          limit_loss_s: np.ndarray) -> pd.DataFrame:
    """Return per interval (by scheduled departure) the arrived trips' mean time loss, wait included.

    ``time_loss_s`` is SUMO's (against each vehicle's own desired speed), ``limit_loss_s``
    the trip's time from its scheduled departure less its route's time at the speed limits.
    """
    k = metrics.interval_of(scheduled_s, intervals_s)
    frame = pd.DataFrame({"k": k, "loss": time_loss_s + np.nan_to_num(depart_delay_s),
                          "limit_loss": limit_loss_s,
                          "wait": np.nan_to_num(depart_delay_s), "arrived": arrived})
    frame = frame[frame["arrived"] & (frame["k"] >= 0)]
    table = frame.groupby("k").agg(time_loss_s=("loss", "mean"), limit_loss_s=("limit_loss", "mean"),
                                   depart_delay_s=("wait", "mean"), trips=("loss", "size"))
    return table.reindex(range(len(intervals_s)))


def route_time_at_limits_s(edges: pd.Series, network_edges: pd.DataFrame) -> np.ndarray:
    """Return each route's time at the speed limits: Σ length ÷ limit over its edges (``edges``: lists of ids).

    ``network_edges`` is the edge table of ``calibration.network.read_network``.

    One reference for the truth and every model: a city reads delay off GPS traces against
    the posted limits, not against each driver's hidden desired speed, which SUMO's own
    time loss takes (a model with another spread of speed factors than the truth's would
    differ in SUMO's time loss at the very same travel times).
    """
    per_edge = network_edges["length_m"] / network_edges["speed_limit_mps"]
    # once per distinct route: a day's trips share a few thousand routes
    index: dict[tuple, int] = {}
    codes = np.fromiter((index.setdefault(tuple(e), len(index)) for e in edges), dtype=np.int64, count=len(edges))
    per_route = np.array([float(per_edge.reindex(list(e)).sum()) for e in index], dtype=float)
    return per_route[codes] if len(codes) else np.zeros(0)


def truth_time_loss(truth: TwinTruth, intervals_s: list[tuple[float, float]],
                    day: int | None = None) -> pd.DataFrame:
    """Return the truth's time loss per interval: over all its days (``day`` None) or one day."""
    t = truth.trips if day is None else truth.trips[truth.trips["day"] == day]
    limit_loss = (t["arrival_s"] - t["scheduled_depart_s"] - t["route_time_at_limits_s"]).to_numpy(float)
    return time_loss_by_interval(t["scheduled_depart_s"].to_numpy(float), t["time_loss_s"].to_numpy(float),
                                 t["depart_delay_s"].to_numpy(float), t["arrived"].to_numpy(bool), intervals_s,
                                 limit_loss_s=limit_loss)


def truth_day_spread(truth: TwinTruth, intervals_s: list[tuple[float, float]],
                     target: float | None = None) -> dict[str, Any]:
    """Return how far each of the truth's days is from the mean of its other days, per main interval.

    The yardstick for the time-loss target: a model of the typical weekday is one more
    realisation beside the truth's days, so a day of the truth itself is as near the others'
    mean as a perfect model could be expected to come (time loss against the limits).
    """
    target = TARGETS["time_loss_rel_error"] if target is None else target
    main = list(range(1, len(intervals_s) - 1))
    labels = [interval_labels(intervals_s)[k] for k in main]
    loss = np.array([truth_time_loss(truth, intervals_s, day=d)["limit_loss_s"].to_numpy(float)[main]
                     for d in range(truth.n_days)])
    others = (loss.sum(axis=0) - loss) / max(truth.n_days - 1, 1)
    error = loss / others - 1
    within = np.all(np.abs(error) <= target, axis=1)
    return {"n_days": truth.n_days, "days_within_target_every_interval": int(within.sum()),
            "target": target,
            "sd_rel_by_interval": dict(zip(labels, (loss.std(axis=0, ddof=1) / loss.mean(axis=0)).tolist(),
                                           strict=True)),
            "error_by_day": [dict(zip(labels, row.tolist(), strict=True)) for row in error]}


def sim_time_loss(sim: SimulationResult, scheduled: pd.Series, at_limits_s: pd.Series,
                  intervals_s: list[tuple[float, float]]) -> pd.DataFrame:
    """Return a run's time loss per interval; ``scheduled`` and ``at_limits_s`` are by vehicle id."""
    trips = sim.trips
    sched = scheduled.reindex(trips["vehicle_id"]).to_numpy(float)
    limit_loss = trips["arrival_s"].to_numpy(float) - sched - at_limits_s.reindex(trips["vehicle_id"]).to_numpy(float)
    return time_loss_by_interval(sched, trips["time_loss_s"].to_numpy(float), trips["depart_delay_s"].to_numpy(float),
                                 trips["arrived"].eq(True).to_numpy(), intervals_s, limit_loss_s=limit_loss)


def truth_link_hours(truth_dir: Path, n_days: int) -> pd.DataFrame:
    flow = pd.read_parquet(truth_dir / "link_flow.parquet")
    flow = flow[flow["interval"] < 24]
    mean = flow.groupby(["edge_id", "interval"])["entries"].sum() / n_days
    return mean.rename("flow").rename_axis(["edge_id", "hour"]).reset_index()


def geh_all_links(sim: SimulationResult, truth_flows: pd.DataFrame, main_s: list[tuple[float, float]]) -> float:
    sim_flows = metrics.link_hour_flows(sim.trips, begin_s=0.0, end_s=DAY_S)
    table = metrics.geh_share_by_interval(sim_flows, truth_flows, intervals_s=main_s)
    return float(table["geh_share"].iloc[-1])


def slow_share(trips: pd.DataFrame, lengths: pd.Series, start_s: pd.Series, window_s: tuple[float, float]) -> float:
    """Return the share of arrived trips starting in ``window_s`` below 5 mph, timed from ``start_s``."""
    inside = trips["arrived"].eq(True) & (start_s >= window_s[0]) & (start_s < window_s[1])
    t = trips[inside]
    metres = t["edges"].map(lambda e: float(lengths.reindex(e).sum()) if isinstance(e, (list, np.ndarray)) else np.nan)
    speed = metres / (t["arrival_s"] - start_s[inside])
    return float((speed < SLOW_MPS).mean()) if len(t) else float("nan")


class TwinTruth:
    """The twin's truth as the benchmark reads it."""

    def __init__(self, twin_dir: Path) -> None:
        self.dir = Path(twin_dir)
        self.truth_dir = self.dir / "truth"
        self.meta = json.loads((self.truth_dir / "parameters.json").read_text())
        self.n_days = len(self.meta["dates"])
        self.network_file = self.dir / "input" / "network.net.xml"
        self.edges = read_network(self.network_file).edges
        # at the limits along its planned route: a rerouted driver's detour is part of its delay
        planned = pd.concat([read_route_vehicles(self.truth_dir / "routes" / f"day{d}.rou.xml").assign(day=d)
                             for d in range(self.n_days)], ignore_index=True)
        planned["route_time_at_limits_s"] = route_time_at_limits_s(planned["edges"], self.edges)
        self.trips = pd.read_parquet(self.truth_dir / "trips.parquet").merge(
            planned[["day", "vehicle_id", "route_time_at_limits_s"]], on=["day", "vehicle_id"], how="left",
            validate="one_to_one")
        self.parameters = dict(self.meta["true_parameters"])
        self.flows = truth_link_hours(self.truth_dir, self.n_days)

    def trips_with_origin(self) -> pd.DataFrame:
        """Return the truth's trips with ``origin_edge``, the access edge each departs from."""
        paths = pd.read_parquet(self.truth_dir / "path_flow.parquet").drop_duplicates("path_id").set_index("path_id")
        return self.trips.assign(origin_edge=paths["origin_edge"].reindex(self.trips["path_id"]).to_numpy())

    def probe_figures(self, window_s: tuple[float, float]) -> dict[str, float]:
        """Return the share of probe trips below 5 mph (from the scheduled departure) and the mean wait."""
        trips = pd.read_parquet(self.dir / "input" / "trips.parquet")
        normal = set(self.trips.loc[self.trips["is_probe"] & (self.trips["abnormal"] == ""), "trip_id"])
        trips = trips[trips["trip_id"].isin(normal)]
        lengths = self.edges["length_m"]
        inside = (trips["depart_s"] >= window_s[0]) & (trips["depart_s"] < window_s[1])
        t = trips[inside]
        metres = t["edges"].map(lambda e: float(lengths.reindex(list(e)).sum()))
        speed = metres / (t["arrival_s"] - t["depart_s"])
        arrived = self.trips[self.trips["arrived"]]
        return {"slow_probe_share": float((speed < SLOW_MPS).mean()),
                "mean_depart_delay_s": float(arrived["depart_delay_s"].mean()),
                # the twin says why no θ of trajcal's reproduces its truth (empty: it is inside)
                "truth_outside_model": bool(self.meta.get("truth", {}).get("outside_model_class")),
                "outside_model_class": list(self.meta.get("truth", {}).get("outside_model_class") or [])}


# --- one end-to-end draw ---------------------------------------------------------------------

def _run(args: list[str], env: dict, log: Path) -> float:
    start = time.perf_counter()
    with log.open("a") as out:
        done = subprocess.run([*TRAJCAL, *args], cwd=ROOT, env=env, text=True, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode:
        raise RuntimeError(f"trajcal {' '.join(args)} failed; see {log}")
    return time.perf_counter() - start


def run_files(run: Path) -> dict[str, Any]:
    """Return the calibrated scenario's network, route file, parameters and the measured ones of a run folder."""
    calibrated = run / "supply" / "calibrated_parameters.json"
    answer = json.loads(calibrated.read_text()) if calibrated.exists() else {}
    net = run / "network" / "network.patched.net.xml"
    if not net.exists():
        net = run / "network" / "network.net.xml"
    draws = sorted((run / "demand" / "draws").glob("demand.draw*.rou.xml"),
                   key=lambda p: int(p.name.removeprefix("demand.draw").removesuffix(".rou.xml")))
    # each draw's tagged probes: draw 0 the reference day's, draw j ≥ 1 under supply/draws/draw<j>
    observed = [run / "supply" / "observed_travel_times.parquet",
                *[run / "supply" / "draws" / f"draw{j}" / "observed_travel_times.parquet"
                  for j in range(1, len(draws) + 1)]]
    # the calibrated scenario's demand: the access correction's when it moved departures
    routes = run / "demand" / "access" / "demand.rou.xml"
    if not routes.exists():
        routes = run / "demand" / "demand.rou.xml"
    return {"net": net, "routes": routes, "vehicles": routes.with_name("vehicles.parquet"),
            "parameters": answer.get("parameters"),
            "measured": answer.get("measured", []), "route_draws": draws, "observed": observed}


def measure_scenario(sims: list[SimulationResult], scheduled: list[pd.Series], at_limits_s: list[pd.Series],
                     truth: TwinTruth, intervals_s: list[tuple[float, float]],
                     reference_day: int | None = None) -> dict[str, Any]:
    """Return time loss per main interval against the truth's, and GEH on all link-hours 7-22 h.

    ``sims`` are runs of one scenario on different seeds (and, when the run wrote several,
    draws of the weekday); ``scheduled`` and ``at_limits_s`` are each run's vehicles'. The
    model's figure is their mean, as the truth's is its mean over the twin's days (the
    typical weekday both stand for): one run alone adds its seed's noise (which queue broke
    down when) to the error. Each run's own errors are kept beside it (``..._by_seed``), GEH
    is the worst run's and the throughput the lowest. With ``reference_day`` the errors
    against that one day (the tagged trips' day) follow.
    """
    main = list(range(1, len(intervals_s) - 1))
    labels = interval_labels(intervals_s)
    tables = [sim_time_loss(sim, sched, at, intervals_s)
              for sim, sched, at in zip(sims, scheduled, at_limits_s, strict=True)]
    ours = sum(t[["time_loss_s", "limit_loss_s", "depart_delay_s"]] for t in tables) / len(tables)
    true = truth_time_loss(truth, intervals_s)
    main_s = [intervals_s[k] for k in main]

    def errors(table: pd.DataFrame, against: pd.DataFrame, column: str = "limit_loss_s") -> dict[str, float]:
        return {labels[k]: float(table.loc[k, column] / against.loc[k, column] - 1) for k in main}

    def seconds(table: pd.DataFrame, column: str) -> dict[str, float]:
        return {labels[k]: float(table.loc[k, column]) for k in main}

    extra = {}
    if reference_day is not None:
        day = truth_time_loss(truth, intervals_s, day=reference_day)
        extra = {"reference_day": reference_day,
                 "time_loss_error_by_interval_reference_day": errors(ours, day),
                 "reference_day_time_loss_s_by_interval": seconds(day, "limit_loss_s")}
    geh = [geh_all_links(sim, truth.flows, main_s) for sim in sims]
    return {**extra,
        "runs": len(sims),
        "throughput_run": float(min(sim.throughput for sim in sims)),
        "time_loss_error_by_interval": errors(ours, true),
        "time_loss_error_by_interval_by_seed": [errors(t, true) for t in tables],
        "time_loss_s_by_interval": seconds(ours, "limit_loss_s"),
        "truth_time_loss_s_by_interval": seconds(true, "limit_loss_s"),
        # SUMO's timeLoss, each against its vehicle's own desired speed (the figure before)
        "time_loss_error_by_interval_sumo": errors(ours, true, "time_loss_s"),
        "time_loss_error_by_interval_sumo_by_seed": [errors(t, true, "time_loss_s") for t in tables],
        "time_loss_s_by_interval_sumo": seconds(ours, "time_loss_s"),
        "truth_time_loss_s_by_interval_sumo": seconds(true, "time_loss_s"),
        "depart_delay_s_by_interval": seconds(ours, "depart_delay_s"),
        "truth_depart_delay_s_by_interval": seconds(true, "depart_delay_s"),
        "geh_all_links_share": float(min(geh)),
        "geh_all_links_share_by_seed": geh,
    }


def one_draw(preset: str, probe_seed: int, work: Path, log: Path, supply: dict[str, Any] | None = None,
             runs: int = 3, departures: dict[str, Any] | None = None) -> dict[str, Any]:
    """Build the twin of ``preset`` with probe draw ``probe_seed``, calibrate it, measure it.

    ``supply`` and ``departures`` are settings of the run's sections of those names that
    differ from the defaults (a variant measured side by side against the recorded draws).
    """
    env = dict(os.environ, PYTHONPATH=str(ROOT), PREFECT_HOME=str(work / "prefect-home"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    twin_dir = work / "twin"
    # The draws of a preset are one city: its simulated days are kept once for all of them.
    twin_s = _run(["twin", "--preset", preset, "--probe-seed", str(probe_seed), "--out", str(twin_dir),
                   "--day-cache", str(work.parent / "days")], env, log)
    variant = {name: dict(settings) for name, settings in (("supply", supply), ("departures", departures))
               if settings}
    if variant:
        import yaml

        config = _config(twin_dir)
        for name, settings in variant.items():
            config.setdefault(name, {}).update(settings)
        (twin_dir / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    calibrate_s = _run(["calibrate", "--config", str(twin_dir / "config.yaml")], env, log)
    draw = measure_draw(twin_dir, probe_seed, runs=runs)
    draw["wall_s"] = {"twin": twin_s, "calibrate": calibrate_s}
    draw.update(variant)
    return draw


def measure_draw(twin_dir: Path, probe_seed: int | None, runs: int = 3,
                 parameters: Path | None = None) -> dict[str, Any]:
    """Return one draw's figures from a calibrated twin (``<twin_dir>/run``): ``runs`` more SUMO runs.

    The first run has the run's seed, the others the next ones (see `measure_scenario`).
    ``parameters``: another run's ``calibrated_parameters.json`` to run instead of this
    run's θ (e.g. the defaults' θ on a variant's draws of the weekday, side by side).
    """
    run = twin_dir / "run"
    scenarios = json.loads((run / "metrics.json").read_text())["scenarios"]
    config = _config(twin_dir)
    intervals_s = _intervals_s(config)
    truth = TwinTruth(twin_dir)
    files = run_files(run)
    theta = files["parameters"] if parameters is None else json.loads(Path(parameters).read_text())["parameters"]
    # run r on draw r of the weekday when the run wrote several (departures.draws), each with its vehicles
    draws = [files["routes"], *files["route_draws"]]
    routes = [draws[r % len(draws)] for r in range(runs)]
    sims = [run_simulation(files["net"], [route_file], parameters=theta,
                           seed=int(config["seed"]) + r, record_routes=True, timeout_s=3600.0)
            for r, route_file in enumerate(routes)]
    # each run's MSE on its own draw's tagged probes (draw 0: the reference day's)
    observed_by_draw = [pd.read_parquet(p) for p in files["observed"]]
    window_s = (intervals_s[1][0], intervals_s[-2][1])
    mse_by_run = [travel_time_loss(sim, observed_by_draw[r % len(draws)], window_s=window_s).mse_s2
                  for r, sim in enumerate(sims)]
    vehicles = {p: read_route_vehicles(p) for p in set(routes)}
    scheduled = [vehicles[p].set_index("vehicle_id")["depart_s"] for p in routes]
    at_limits = [pd.Series(route_time_at_limits_s(vehicles[p]["edges"], truth.edges), index=s.index)
                 for p, s in zip(routes, scheduled, strict=True)]
    day = floor_case(truth.truth_dir, observed_by_draw[0]).day
    measured = measure_scenario(sims, scheduled, at_limits, truth, intervals_s, reference_day=day)

    def figures(name: str) -> dict[str, Any]:
        row = scenarios.get(name)
        if row is None:
            return {}
        return {"tt_mse_s2": row["mse_s2"], "throughput": row["throughput"],
                "tt_mse_s2_paper_rule": row.get("mse_s2_paper_rule"), "trips_compared": row["n_compared"],
                "slow_trips_compared": row.get("n_slow"), "geh_counted_share": row["geh_share_below_5"]}

    draw = {"probe_seed": probe_seed, **{NAMES[n]: figures(n) for n in NAMES}}
    draw["method"].update({k: measured[k] for k in ("time_loss_error_by_interval", "time_loss_error_by_interval_sumo",
                                                    "geh_all_links_share")})
    draw["method_detail"] = {**measured, "departure_draws": len({str(p) for p in routes}),
                             "tt_mse_s2_by_run_on_its_draws_probes": mse_by_run}
    if parameters is not None:
        draw["method_detail"]["parameters_from"] = str(parameters)
    draw["truth"] = truth.probe_figures((intervals_s[1][0], intervals_s[-2][1]))
    draw["truth"]["day_spread"] = truth_day_spread(truth, intervals_s)
    draw["calibrated"] = calibrated_summary(run)
    return draw


def calibrated_summary(run: Path) -> dict[str, Any]:
    """Return the run's calibrated parameters and how SPSA ended (from ``supply/calibrated_parameters.json``)."""
    path = run / "supply" / "calibrated_parameters.json"
    if not path.exists():
        return {}
    record = json.loads(path.read_text())
    return {key: record[key] for key in ("parameters", "iterations", "status") if key in record}


def measure(args: argparse.Namespace) -> None:
    """Write one draw measured on an already calibrated twin, under ``--label`` in the results."""
    draw = measure_draw(Path(args.twin), args.probe_seed, runs=args.runs, parameters=args.parameters)
    result = json.loads(args.output.read_text()) if args.output.exists() else {"presets": {}}
    entry = result.setdefault("presets", {}).setdefault(args.label, {"draws": []})
    entry["draws"] = [d for d in entry["draws"] if d.get("probe_seed") != args.probe_seed] + [draw]
    _take_truth_figures(entry, draw)
    entry["summary"] = summarise(entry["draws"])
    entry["note"] = args.note
    _write_json(args.output, result)
    print(json.dumps({k: draw[k] for k in ("probe_seed", "method", "floor_typical_day", "floor")}, indent=1))


def spread(args: argparse.Namespace) -> None:
    """Print the truth's day-to-day spread of one twin and write it under ``--label`` in ``--output``."""
    twin_dir = Path(args.twin)
    figures = truth_day_spread(TwinTruth(twin_dir), _intervals_s(_config(twin_dir)))
    print(f"{figures['days_within_target_every_interval']} of {figures['n_days']} days within "
          f"{figures['target']:.0%} of the other days' mean in every main interval; spread (sd) "
          + ", ".join(f"{k} {v:.1%}" for k, v in figures["sd_rel_by_interval"].items()))
    if args.output.exists():
        result = json.loads(args.output.read_text())
        result.setdefault("presets", {}).setdefault(args.label, {"draws": []})["truth_day_spread"] = figures
        _write_json(args.output, result)
    else:
        print(f"{args.output} does not exist: nothing written")


def _config(twin_dir: Path) -> dict:
    import yaml

    return yaml.safe_load((twin_dir / "config.yaml").read_text())


def _intervals_s(config: dict) -> list[tuple[float, float]]:
    """Return the run's time-of-day intervals in seconds (``intervals_h`` of its configuration)."""
    return [(b * HOUR_S, e * HOUR_S) for b, e in config["intervals_h"]]


def summarise(draws: list[dict]) -> dict[str, Any]:
    """Return the medians over draws and the targets met."""
    def med(values: list[float]) -> float:
        values = [v for v in values if v is not None and np.isfinite(v)]
        return float(np.median(values)) if values else float("nan")

    ratio = med([d["method"]["tt_mse_s2"] / d["floor_typical_day"]["tt_mse_s2"] for d in draws
                 if d["floor_typical_day"]])
    worst = [max(abs(v) for v in d["method"]["time_loss_error_by_interval"].values()) for d in draws]
    # draws measured before the limits' reference have SUMO's figure only (as time_loss_error_by_interval)
    worst_sumo = [max(abs(v) for v in d["method"]["time_loss_error_by_interval_sumo"].values())
                  for d in draws if "time_loss_error_by_interval_sumo" in d["method"]]
    return {
        "median_method_over_floor_typical_day": ratio,
        "median_method_over_baseline1": med([d["method"]["tt_mse_s2"] / d["baseline1"]["tt_mse_s2"] for d in draws]),
        "median_method_over_baseline2": med([d["method"]["tt_mse_s2"] / d["baseline2"]["tt_mse_s2"] for d in draws]),
        "worst_time_loss_rel_error_by_draw": worst,
        "worst_time_loss_rel_error_by_draw_sumo": worst_sumo,
        "targets": TARGETS,
        "met": {
            "tt_mse_vs_floor_typical_day": bool(ratio <= TARGETS["method_over_floor_typical_day"]),
            "time_loss_every_main_interval": bool(all(w <= TARGETS["time_loss_rel_error"] for w in worst)),
            "time_loss_every_main_interval_sumo": bool(worst_sumo and all(w <= TARGETS["time_loss_rel_error"]
                                                                          for w in worst_sumo)),
            "throughput": bool(all(d["method"]["throughput"] >= TARGETS["throughput"] for d in draws)),
            "geh_all_links": bool(all(d["method"]["geh_all_links_share"] >= TARGETS["geh_all_links_share"]
                                      for d in draws)),
        },
    }


def benchmark(args: argparse.Namespace) -> None:
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-congestion-"))
    output = args.output
    result: dict[str, Any] = json.loads(output.read_text()) if args.resume and output.exists() else {"presets": {}}
    result.setdefault("presets", {})
    available = _presets()
    for preset in args.presets:
        entry = result["presets"].setdefault(preset, {"draws": []})
        if preset not in available:
            entry.update({"missing": f"trajcal twin has no preset {preset!r} (it offers {sorted(available)})"})
            _write(output, result, args)
            continue
        done = {d["probe_seed"] for d in entry["draws"]}
        for seed in args.probe_seeds:
            if seed in done:
                continue
            folder = work / preset / f"seed{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            print(f"[bench] {preset} probe seed {seed}: {folder}", flush=True)
            try:
                draw = one_draw(preset, seed, folder, folder / "log.txt", _settings(args.supply), runs=args.runs,
                                departures=_settings(args.departures))
            except Exception as error:  # a failed draw is recorded, the others still run
                entry.setdefault("failed", []).append({"probe_seed": seed, "error": str(error)})
                _write(output, result, args)
                continue
            entry["draws"].append(draw)
            _take_truth_figures(entry, draw)
            entry["summary"] = summarise(entry["draws"])
            _forget_measured_failures(entry)
            _write(output, result, args)
            print(json.dumps({k: draw[k] for k in ("probe_seed", "method", "floor_typical_day", "floor")},
                             indent=1), flush=True)


def _settings(items: list[str] | None) -> dict[str, Any]:
    """Return ``--supply`` or ``--departures`` ``key=value`` items as settings, each value read as YAML (``1.0``)."""
    import yaml

    settings = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--supply and --departures take key=value, got {item!r}")
        settings[key] = yaml.safe_load(value)
    return settings


def _take_truth_figures(entry: dict[str, Any], draw: dict[str, Any]) -> None:
    """Copy a draw's figures of the twin's truth, the same for every draw of a preset, into its entry."""
    entry.update({k: draw["truth"][k] for k in ("truth_outside_model", "slow_probe_share",
                                                "mean_depart_delay_s", "outside_model_class")})
    entry["truth_day_spread"] = draw["truth"]["day_spread"]


def _forget_measured_failures(entry: dict[str, Any]) -> None:
    """Drop a preset's records of failure that a measured draw has since replaced."""
    measured = {d["probe_seed"] for d in entry["draws"]}
    failed = [f for f in entry.get("failed", []) if f["probe_seed"] not in measured]
    if failed:
        entry["failed"] = failed
    else:
        entry.pop("failed", None)
    if entry["draws"]:
        entry.pop("missing", None)
    if not entry.get("note"):
        entry.pop("note", None)


def _presets() -> set[str]:
    done = subprocess.run([*TRAJCAL, "twin", "--help"], cwd=ROOT, text=True, capture_output=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    text = done.stdout.replace("\n", " ")
    start = text.find("--preset {")
    return set(text[start + 10:text.find("}", start)].split(",")) if start >= 0 else {"demo"}


def _write(output: Path, result: dict, args: argparse.Namespace) -> None:
    result["command"] = ("python benchmarks/bench_congestion.py --presets " + " ".join(args.presets)
                         + " --probe-seeds " + " ".join(str(s) for s in args.probe_seeds))
    _write_json(output, result)


def _write_json(output: Path, result: dict) -> None:
    """Write ``result`` to ``output`` under a temporary name, then rename: no half-written results file."""
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(output)


# --- diagnosis: the two halves apart ------------------------------------------------------

def diagnose(args: argparse.Namespace) -> None:
    """Simulate the cross cases of one finished run against the twin's truth; print and write the figures."""
    twin_dir = Path(args.twin)
    run = twin_dir / "run" if args.run is None else Path(args.run)
    config = _config(twin_dir)
    intervals_s = _intervals_s(config)
    window_s = (intervals_s[1][0], intervals_s[-2][1])
    truth = TwinTruth(twin_dir)
    files = run_files(run)
    if args.truck_share:
        files["routes"] = with_trucks(files["routes"], truth.meta, args.truck_share,
                                      Path(tempfile.mkdtemp(prefix="trucks-")) / "demand.rou.xml",
                                      attributes=_settings(args.truck_type) if args.truck_type else None)
    if args.more_from:
        more_s = (args.more_window[0] * HOUR_S, args.more_window[1] * HOUR_S)
        files["routes"], added = with_more_departures(files["routes"], args.more_from, args.more_share, more_s,
                                                      Path(tempfile.mkdtemp(prefix="more-")) / "demand.rou.xml")
        print(f"{added} vehicles more from {args.more_from}, {args.more_window[0]:g}-{args.more_window[1]:g} h",
              flush=True)
    observed = pd.read_parquet(files["observed"][0])
    floor = floor_case(truth.truth_dir, observed)
    vehicles = pd.read_parquet(files["vehicles"])
    method_sched = vehicles.set_index("vehicle_id")["depart_s"]
    true_day = read_route_vehicles(floor.route_file)
    true_sched = true_day.set_index("vehicle_id")["depart_s"]
    own_net = twin_dir / "input" / "network.net.xml"
    method_limits = pd.Series(route_time_at_limits_s(vehicles["edges"], truth.edges), index=method_sched.index)
    true_limits = pd.Series(route_time_at_limits_s(true_day["edges"], truth.edges), index=true_sched.index)
    lengths = truth.edges["length_m"]
    extra = list(args.sumo_option or [])
    additional: list[Path] = []
    if args.local_edges:  # those edges with θ's meso values scaled, the rest of the network as it is
        files["net"], type_file = with_local_meso_type(files["net"], files["parameters"], args.local_edges,
                                                       _settings(args.local_scale),
                                                       Path(tempfile.mkdtemp(prefix="local-")))
        additional.append(type_file)
    cases = {
        "method demand, calibrated θ": (files["net"], files["routes"], files["parameters"], observed,
                                        method_sched, method_limits),
        "method demand, true θ": (own_net, files["routes"], truth.parameters, observed, method_sched, method_limits),
        "true demand, calibrated θ": (files["net"], floor.route_file, files["parameters"], floor.observed,
                                      true_sched, true_limits),
        "true demand, true θ (floor)": (own_net, floor.route_file, truth.parameters, floor.observed, true_sched,
                                        true_limits),
    }
    if args.only:
        cases = {k: v for k, v in cases.items() if any(o in k for o in args.only)}
    cases = {k: v for k, v in cases.items() if v[2] is not None}  # no calibrated θ yet: those cases wait
    out: dict[str, Any] = {}
    for name, (net, routes, params, obs, sched, at_limits) in cases.items():
        start = time.perf_counter()
        sim = run_simulation(net, [routes], parameters={**params, **_overrides(args)}, seed=floor.seed,
                             record_routes=True, timeout_s=3600.0, extra_options=extra, additional_files=additional,
                             max_teleports=args.max_teleports)
        # unit weights: the two extra terms as they are, to read what λ or ν would favour
        loss = travel_time_loss(sim, obs, window_s=window_s, terms=LossTerms(
            intervals_s=tuple(intervals_s), interval_mean_weight=1.0, distribution_weight=1.0))
        measured = measure_scenario([sim], [sched], [at_limits], truth, intervals_s, reference_day=floor.day)
        tagged = sim.trips[sim.trips["vehicle_id"].isin(set(obs["vehicle_id"]))]
        start_s = tagged["vehicle_id"].map(sched)
        errors = (trip_time_s(tagged.set_index("vehicle_id")).reindex(obs["vehicle_id"]).to_numpy(float)
                  - obs["observed_s"].to_numpy(float))
        inside = (obs["depart_s"] >= window_s[0]) & (obs["depart_s"] < window_s[1])
        out[name] = {
            "tt_mse_s2": loss.mse_s2, "mean_error_s": float(np.nanmean(errors[inside.to_numpy()])),
            "interval_bias_s2": loss.interval_bias_s2, "distribution_s2": loss.distribution_s2,
            "n_unfinished": loss.n_unfinished, "throughput": float(sim.throughput),
            "slow_share_tagged": slow_share(tagged, lengths, start_s, window_s),
            **measured, "wall_s": time.perf_counter() - start,
        }
        print(f"{name}: MSE {loss.mse_s2:,.0f} s², mean error {out[name]['mean_error_s']:+.1f} s, "
              f"interval bias {loss.interval_bias_s2:,.0f} s², W2² {loss.distribution_s2:,.0f} s², "
              f"slow {out[name]['slow_share_tagged']:.1%}, time loss "
              + ", ".join(f"{k} {v:+.1%}" for k, v in measured["time_loss_error_by_interval"].items())
              + " (SUMO's: " + ", ".join(f"{v:+.1%}" for v in measured["time_loss_error_by_interval_sumo"].values())
              + ")"
              + f"; wait {', '.join(f'{v:.0f}' for v in measured['depart_delay_s_by_interval'].values())} s "
              f"(truth {', '.join(f'{v:.0f}' for v in measured['truth_depart_delay_s_by_interval'].values())}); "
              f"GEH all {measured['geh_all_links_share']:.1%}", flush=True)
    if args.output:
        Path(args.output).write_text(json.dumps(out, indent=2) + "\n")


def scan(args: argparse.Namespace) -> None:
    """Print and write the loss along one parameter at a run's calibrated θ, on the reference day (SPSA's loss)."""
    twin_dir = Path(args.twin)
    run = twin_dir / "run"
    config = _config(twin_dir)
    intervals_s = _intervals_s(config)
    files = run_files(run)
    observed = pd.read_parquet(files["observed"][0])
    supply = config.get("supply", {})
    terms = LossTerms(intervals_s=tuple(intervals_s), interval_mean_weight=float(supply.get("interval_mean_weight", 0)),
                      distribution_weight=float(supply.get("distribution_weight", 0)))
    out: dict[str, Any] = {"parameter": args.parameter, "calibrated": files["parameters"][args.parameter],
                           "terms": dataclasses.asdict(terms), "runs": []}
    for value in args.values:
        for seed in args.seeds:
            sim = run_simulation(files["net"], [files["routes"]], parameters={**files["parameters"],
                                                                              args.parameter: value},
                                 seed=seed, record_routes=True, timeout_s=3600.0)
            loss = travel_time_loss(sim, observed, window_s=(intervals_s[1][0], intervals_s[-2][1]), terms=terms)
            out["runs"].append({"value": value, "seed": seed, "loss_s2": loss.loss_s2, "mse_s2": loss.mse_s2,
                                "interval_bias_s2": loss.interval_bias_s2, "distribution_s2": loss.distribution_s2})
            print(f"{args.parameter} {value}, seed {seed}: L {loss.loss_s2:,.0f} s², MSE {loss.mse_s2:,.0f} s²",
                  flush=True)
    means = pd.DataFrame(out["runs"]).groupby("value")["loss_s2"].agg(["mean", "min", "max"])
    print(means.round(0).to_string())
    if args.output:
        _write_json(Path(args.output), out)


def waits(args: argparse.Namespace) -> None:
    """Print and write how typical the reference day is, and where the trips wait to get on, truth against model.

    Per main interval: the mean trip time of the reference day's tagged trips, of every probe
    day's and of the truth's every trip over its days and on the reference day; the mean wait
    to get on in the truth (ten days, reference day) and in one run of the method's demand at
    the calibrated θ and at the true θ (the truth's network; the reference day's seed). Then
    the access edges with the longest waits in ``--interval`` (default the third main one, the PM).
    """
    twin_dir = Path(args.twin)
    run = twin_dir / "run"
    intervals_s = _intervals_s(_config(twin_dir))
    main = intervals_s[1:-1]
    truth = TwinTruth(twin_dir)
    files = run_files(run)
    observed = pd.read_parquet(files["observed"][0])
    floor = floor_case(truth.truth_dir, observed)
    vehicles = pd.read_parquet(files["vehicles"])
    vehicles["origin_edge"] = vehicles["edges"].map(lambda e: e[0])
    trips = truth.trips_with_origin()
    trips["trip_s"] = trips["arrival_s"] - trips["scheduled_depart_s"]
    probes = pd.read_parquet(twin_dir / "input" / "trips.parquet")
    probes = probes[probes["trip_id"].isin(set(trips.loc[trips["is_probe"] & (trips["abnormal"] == ""), "trip_id"]))]
    probes = probes.assign(trip_s=probes["arrival_s"] - probes["depart_s"],
                           limits_s=route_time_at_limits_s(probes["edges"], truth.edges))
    tagged = observed.merge(vehicles[["vehicle_id", "edges"]], on="vehicle_id")
    tagged["limits_s"] = route_time_at_limits_s(tagged["edges"], truth.edges)
    cases = {"calibrated θ": (files["net"], files["routes"], files["parameters"]),
             "true θ": (truth.network_file, files["routes"], truth.parameters),
             # the drivers' routes are observed: rerouting on top of them adapts twice
             "true θ, no rerouting": (truth.network_file, files["routes"], {**truth.parameters,
                                                                             "rerouting_probability": 0.0})}
    if args.edges:  # the reference day's true demand at the true θ (the floor's run), for its edges
        cases["truth's day"] = (truth.network_file, floor.route_file, truth.parameters)
    waited, driven = {}, {}
    for name, (net, routes, params) in cases.items():
        sim = run_simulation(net, [routes], parameters=params, seed=floor.seed, timeout_s=3600.0,
                             record_routes=bool(args.edges))
        driven[name] = sim.trips
        if routes == files["routes"]:
            waited[name] = vehicles.merge(sim.trips[["vehicle_id", "depart_delay_s"]], on="vehicle_id")

    def inside(frame: pd.DataFrame, column: str, begin_s: float, end_s: float) -> pd.DataFrame:
        return frame[(frame[column] >= begin_s) & (frame[column] < end_s)]

    rows = []
    for begin_s, end_s in main:
        t = inside(trips, "scheduled_depart_s", begin_s, end_s)
        day = t[t["day"] == floor.day]
        row = {"interval": interval_labels([(begin_s, end_s)])[0],
               "tagged_reference_day_s": inside(observed, "depart_s", begin_s, end_s)["observed_s"].mean(),
               "probes_every_day_s": inside(probes, "depart_s", begin_s, end_s)["trip_s"].mean(),
               # their time at the speed limits: a target of every day's trips fits the tagged ones
               # only when the two take routes alike
               "limits_tagged_s": inside(tagged, "depart_s", begin_s, end_s)["limits_s"].mean(),
               "limits_every_day_s": inside(probes, "depart_s", begin_s, end_s)["limits_s"].mean(),
               "truth_days_s": t["trip_s"].mean(), "truth_reference_day_s": day["trip_s"].mean(),
               "wait_truth_days_s": t["depart_delay_s"].mean(),
               "wait_truth_reference_day_s": day["depart_delay_s"].mean()}
        for name, frame in waited.items():
            row[f"wait_{name}_s"] = inside(frame, "depart_s", begin_s, end_s)["depart_delay_s"].mean()
        rows.append(row)
    by_interval = pd.DataFrame(rows)
    begin_s, end_s = main[args.interval]
    t = inside(trips, "scheduled_depart_s", begin_s, end_s)
    edges = pd.DataFrame({
        "trips_a_day": t.groupby("origin_edge").size() / truth.n_days,
        "trips_method": inside(vehicles, "depart_s", begin_s, end_s).groupby("origin_edge").size(),
        "wait_truth_days_s": t.groupby("origin_edge")["depart_delay_s"].mean(),
        "wait_truth_reference_day_s": t[t["day"] == floor.day].groupby("origin_edge")["depart_delay_s"].mean(),
        # on how many days its trips waited over a minute on average
        "days_over_60_s": t.groupby(["origin_edge", "day"])["depart_delay_s"].mean().gt(60).groupby(level=0).sum(),
        **{f"wait_{name}_s": inside(frame, "depart_s", begin_s, end_s).groupby("origin_edge")["depart_delay_s"].mean()
           for name, frame in waited.items()},
    }).sort_values("wait_truth_days_s", ascending=False).head(args.top)
    on_edges = named_edge_times(driven, args.edges, (args.window[0] * HOUR_S, args.window[1] * HOUR_S))
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(by_interval.round(1).to_string(index=False))
        print(f"access edges, {interval_labels([(begin_s, end_s)])[0]}, reference day {floor.day}:")
        print(edges.round(1).to_string())
        if args.edges:
            print(f"vehicles entering each edge {args.window[0]:g}-{args.window[1]:g} h and their mean time on it:")
            print(on_edges.round(1).to_string())
    if args.output:
        _write_json(Path(args.output), {"twin": str(twin_dir), "reference_day": int(floor.day),
                                        "by_interval": by_interval.to_dict(orient="records"),
                                        "access_edges": edges.reset_index(names="origin_edge").to_dict(
                                            orient="records"),
                                        "edges": {"window_h": list(args.window),
                                                  "by_edge": on_edges.reset_index(names="edge").to_dict(
                                                      orient="records")}})


def ablate(args: argparse.Namespace) -> None:
    """Print and write what each of the truth's features outside the model class does to its own day.

    The reference day's true demand at the true θ (the floor's run), then the same with one
    feature switched off at a time (rerouting, the trucks made cars of the default type, the
    speed spread at SUMO's default) and with all three off (inside trajcal's model class):
    per main interval the time loss against the truth's ten days and the wait to get on,
    and with ``--edges`` the vehicles entering each edge in ``--window`` and their time on it.
    One SUMO run per case, the floor's seed.
    """
    twin_dir = Path(args.twin)
    intervals_s = _intervals_s(_config(twin_dir))
    truth = TwinTruth(twin_dir)
    observed = pd.read_parquet(run_files(twin_dir / "run")["observed"][0])
    floor = floor_case(truth.truth_dir, observed)
    true_day = read_route_vehicles(floor.route_file)
    sched = true_day.set_index("vehicle_id")["depart_s"]
    limits = pd.Series(route_time_at_limits_s(true_day["edges"], truth.edges), index=sched.index)
    work = Path(tempfile.mkdtemp(prefix="ablate-"))
    cars = work / "cars.rou.xml"  # every vehicle the default type: θ's cars
    cars.write_text(floor.route_file.read_text().replace(' type="truck"', ""))
    no_rerouting = {"rerouting_probability": 0.0}
    no_spread = param_space.defaults(["speed_dev"])  # SUMO's own spread
    cases = {"truth's features (the floor)": (floor.route_file, {}),
             "no rerouting": (floor.route_file, no_rerouting),
             "trucks as cars": (cars, {}),
             f"speed spread {no_spread['speed_dev']:g}": (floor.route_file, no_spread),
             "all three off (trajcal's model class)": (cars, {**no_rerouting, **no_spread})}
    if args.only:
        cases = {k: v for k, v in cases.items() if any(o in k for o in args.only)}
    out: dict[str, Any] = {"twin": str(twin_dir), "reference_day": int(floor.day), "seed": int(floor.seed),
                           "cases": {}}
    driven = {}
    for name, (routes, changes) in cases.items():
        start = time.perf_counter()
        sim = run_simulation(truth.network_file, [routes], parameters={**truth.parameters, **changes},
                             seed=floor.seed, record_routes=True, timeout_s=3600.0,
                             max_teleports=args.max_teleports)
        measured = measure_scenario([sim], [sched], [limits], truth, intervals_s, reference_day=floor.day)
        driven[name] = sim.trips
        out["cases"][name] = {
            "changes": changes, "throughput": float(sim.throughput), "teleports": sim.summary.get("teleports", 0.0),
            "gridlocked": bool(sim.summary.get("gridlocked")),
            "wall_s": time.perf_counter() - start,
            **{k: measured[k] for k in ("time_loss_error_by_interval", "time_loss_error_by_interval_reference_day",
                                        "time_loss_s_by_interval", "depart_delay_s_by_interval",
                                        "truth_depart_delay_s_by_interval", "geh_all_links_share")}}
        print(f"{name}: time loss " + ", ".join(f"{k} {v:+.1%}" for k, v in
                                                 measured["time_loss_error_by_interval"].items())
              + " (reference day " + ", ".join(f"{v:+.1%}" for v in
                                               measured["time_loss_error_by_interval_reference_day"].values())
              + f"); wait {', '.join(f'{v:.0f}' for v in measured['depart_delay_s_by_interval'].values())} s "
              f"(truth's days {', '.join(f'{v:.0f}' for v in measured['truth_depart_delay_s_by_interval'].values())}"
              f"); throughput {sim.throughput:.1%}, {sim.summary.get('teleports', 0):.0f} teleports", flush=True)
    if args.edges:
        on_edges = named_edge_times(driven, args.edges, (args.window[0] * HOUR_S, args.window[1] * HOUR_S))
        with pd.option_context("display.width", 250, "display.max_columns", 30):
            print(f"vehicles entering each edge {args.window[0]:g}-{args.window[1]:g} h and their mean time on it:")
            print(on_edges.round(1).to_string())
        out["edges"] = {"window_h": list(args.window),
                        "by_edge": on_edges.reset_index(names="edge").to_dict(orient="records")}
    if args.output:
        _write_json(Path(args.output), out)


def access(args: argparse.Namespace) -> None:
    """Print and write, per access edge, its departures in a window: the truth's, the probes' scaled, the method's.

    Where the truth queues to get on, a few per cent of demand decide the queue: per access edge
    (those with the truth's longest waits in the window) the truth's departures a day by
    scheduled time, every probe day's probes ÷ (penetration × days), the method's vehicles (its
    one weekday), and the truth's mean wait. No SUMO run.
    """
    twin_dir = Path(args.twin)
    config = _config(twin_dir)
    truth = TwinTruth(twin_dir)
    begin_s, end_s = args.window[0] * HOUR_S, args.window[1] * HOUR_S
    trips = truth.trips_with_origin()
    trips = trips[(trips["scheduled_depart_s"] >= begin_s) & (trips["scheduled_depart_s"] < end_s)]
    probes = pd.read_parquet(twin_dir / "input" / "trips.parquet")
    probes = probes[(probes["depart_s"] >= begin_s) & (probes["depart_s"] < end_s)]
    vehicles = pd.read_parquet(run_files(twin_dir / "run")["vehicles"])
    vehicles = vehicles[(vehicles["depart_s"] >= begin_s) & (vehicles["depart_s"] < end_s)]
    rate = float(np.atleast_1d(config.get("penetration_rate", 0.075))[0])
    table = pd.DataFrame({
        "truth_a_day": trips.groupby("origin_edge").size() / truth.n_days,
        "probes_scaled": probes.groupby(probes["edges"].map(lambda e: e[0])).size()
        / (rate * probes["date"].nunique()),
        "method": vehicles.groupby(vehicles["edges"].map(lambda e: e[0])).size(),
        "wait_truth_s": trips.groupby("origin_edge")["depart_delay_s"].mean(),
    }).sort_values("wait_truth_s", ascending=False).head(args.top)
    table["probes_over_truth"] = table["probes_scaled"] / table["truth_a_day"] - 1
    table["method_over_truth"] = table["method"] / table["truth_a_day"] - 1
    # one of them day by day: a queue near capacity forms on some days and not on others
    pick = args.edge or (table.index[0] if len(table) else "")
    first = trips[trips["origin_edge"] == pick]
    by_day = first.groupby("day").agg(departures=("trip_id", "size"), wait_s=("depart_delay_s", "mean"))
    # what its probes show of it: their first edge's time beyond its time at the limit (calibration.access_waits)
    mine = probes[probes["edges"].map(lambda e: e[0] == pick)]
    ahead_s = mine["exit_times_s"].map(lambda x: float(x[0])) - mine["depart_s"]
    at_limit_s = float(time_at_limit_s(truth.edges.loc[[pick]])[0]) if pick else 0.0
    day_of = {d: k for k, d in enumerate(truth.meta["dates"])}
    by_day["probe_wait_s"] = (ahead_s - at_limit_s).clip(lower=0).groupby(
        mine["date"].map(lambda d: day_of[str(d)])).mean()
    by_day["probes"] = mine.groupby(mine["date"].map(lambda d: day_of[str(d)])).size()
    with pd.option_context("display.width", 200):
        print(f"departures {args.window[0]:g}-{args.window[1]:g} h by access edge:")
        print(table.round(3).to_string())
        print(f"{pick} day by day (the truth):")
        print(by_day.round(1).T.to_string())
    if args.output:
        _write_json(Path(args.output), {"twin": str(twin_dir), "window_h": list(args.window),
                                        "access_edges": table.reset_index(names="origin_edge").to_dict(
                                            orient="records"),
                                        "by_day": {"edge": pick,
                                                   "days": by_day.reset_index().to_dict(orient="records")}})


def counted_probe_trips(twin_dir: Path, config: dict, network: Any) -> pd.DataFrame:
    """Return the probe trips a twin's run counts in its demand: the plausible ones and the slow ones (flows.demand)."""
    from calibration.cleaning import clean_trips

    cleaning_config = config.get("cleaning", {})
    return clean_trips(pd.read_parquet(twin_dir / "input" / "trips.parquet"), network.edges, network.successors,
                       min_speed_mph=cleaning_config.get("min_speed_mph", 5.0),
                       max_speed_mph=cleaning_config.get("max_speed_mph", 100.0)).for_demand().trips


def edge_times_cmd(args: argparse.Namespace) -> None:
    """Print and write where a run's calibrated model is faster or slower than the probes on the edges.

    The evaluation's own reading (`calibration.edge_times`, `evaluation/edge_times.csv` of a new
    run) from one SUMO run of the run's calibrated demand at its θ and seed, against every
    probe day's cleaned trips; the ``--top`` edge-intervals by vehicle-hours off in the main
    intervals.
    """
    from calibration.edge_times import compare_edge_times, edge_times, model_edge_times

    rows = []
    for twin_dir in map(Path, args.twin):
        config = _config(twin_dir)
        intervals_s = _intervals_s(config)
        files = run_files(twin_dir / "run")
        network = read_network(twin_dir / "input" / "network.net.xml")
        probes = edge_times(counted_probe_trips(twin_dir, config, network), network.edges.index, intervals_s)
        sim = run_simulation(files["net"], [files["routes"]], parameters=files["parameters"],
                             seed=int(config["seed"]), record_routes=True, timeout_s=3600.0)
        compared = compare_edge_times(probes, {"Calibrated": model_edge_times(sim.trips, network.edges.index,
                                                                              intervals_s)})
        main = compared[(compared["interval"] > 0) & (compared["interval"] < len(intervals_s) - 1)]
        off = main[main["off"]]
        labels = interval_labels(intervals_s)
        print(f"{twin_dir}: {len(off)} of {len(main)} edge-intervals off; by interval, vehicle-hours "
              "faster / slower: " + ", ".join(
                  f"{labels[k]} {-g.loc[g['difference_s'] < 0, 'difference_h'].sum():.1f} / "
                  f"{g.loc[g['difference_s'] > 0, 'difference_h'].sum():.1f}" for k, g in off.groupby("interval")))
        with pd.option_context("display.width", 250, "display.max_columns", 30):
            print(off.head(args.top).drop(columns=["scenario", "begin_s", "end_s"]).round(1).to_string(index=False))
        rows.append({"twin": str(twin_dir), "edge_intervals": len(main), "off": len(off),
                     "top": off.head(args.top).assign(interval=[labels[k] for k in off.head(args.top)["interval"]])
                     .drop(columns=["scenario"]).to_dict(orient="records")})
    if args.output:
        _write_json(Path(args.output), {"edge_times": rows})


def poisson_day(vehicles: pd.DataFrame, seed: int, jitter_s: float = 60.0) -> pd.DataFrame:
    """Return one day of the weekday's demand: each non-probe vehicle k ~ Poisson(1) times, copies within a minute.

    Every path and interval then varies from day to day as independent trips do (the twin's
    truth draws its days so); the probes stay as observed. Copies are ``<id>_d<j>``.
    """
    rng = np.random.default_rng(seed)
    k = np.where(vehicles["is_probe"].to_numpy(bool), 1, rng.poisson(1.0, len(vehicles)))
    kept = vehicles[k >= 1]
    extra = np.repeat(np.arange(len(vehicles)), np.maximum(k - 1, 0))
    copies = vehicles.iloc[extra].copy()
    copies["vehicle_id"] = [f"{v}_d{j}" for j, v in enumerate(copies["vehicle_id"])]
    copies["depart_s"] = np.maximum(copies["depart_s"].to_numpy(float) + rng.uniform(-jitter_s, jitter_s, len(copies)),
                                    0.0)
    day = pd.concat([kept, copies], ignore_index=True)
    return day.sort_values("depart_s", kind="stable").reset_index(drop=True)


def poisson_days(args: argparse.Namespace) -> None:
    """Print and write a run's time loss on ``--runs`` Poisson days of its demand, beside the truth's ten-day mean.

    Day r is `poisson_day` of the run's calibrated demand (the corrected one where the run has
    it) at seed 100 + r, run at the run's seed + r and its calibrated θ, as `measure_draw` runs
    the one weekday: the two side by side say what the days' variation adds.
    """
    from calibration.demand import Demand, write_route_file

    result = []
    for twin_dir in map(Path, args.twin):
        config = _config(twin_dir)
        intervals_s = _intervals_s(config)
        truth = TwinTruth(twin_dir)
        files = run_files(twin_dir / "run")
        vehicles = pd.read_parquet(files["vehicles"])
        work = Path(tempfile.mkdtemp(prefix="days-"))
        sims, scheduled, at_limits = [], [], []
        for r in range(args.runs):
            day = poisson_day(vehicles, 100 + r)
            routes = write_route_file(Demand(day), work / f"day{r}.rou.xml")
            sims.append(run_simulation(files["net"], [routes], parameters=files["parameters"],
                                       seed=int(config["seed"]) + r, record_routes=True, timeout_s=3600.0))
            scheduled.append(day.set_index("vehicle_id")["depart_s"])
            at_limits.append(pd.Series(route_time_at_limits_s(day["edges"], truth.edges), index=scheduled[-1].index))
        observed = pd.read_parquet(files["observed"][0])
        measured = measure_scenario(sims, scheduled, at_limits, truth, intervals_s,
                                    reference_day=floor_case(truth.truth_dir, observed).day)
        print(f"{twin_dir}: time loss on {args.runs} Poisson days "
              + ", ".join(f"{k} {v:+.1%}" for k, v in measured["time_loss_error_by_interval"].items())
              + "; by day " + " | ".join(", ".join(f"{v:+.1%}" for v in by.values())
                                         for by in measured["time_loss_error_by_interval_by_seed"]), flush=True)
        result.append({"twin": str(twin_dir), "vehicles": len(vehicles),
                       "days_vehicles": [len(s) for s in scheduled], **measured})
    if args.output:
        _write_json(Path(args.output), {"poisson_days": result})


def access_demand(args: argparse.Namespace) -> None:
    """The access correction on finished runs at their calibrated θ, beside the unmoved demand; print and write.

    Per twin (its ``run`` folder): the gaps where the calibrated model's wait to get on is a
    minute or more off the probes' (two runs, the run's seed and the next), the strength
    chosen per gap from runs at ``--strengths`` (`calibration.access_demand`), then both
    demands ``--runs`` times (seeds from the run's): time loss per main interval against the
    truth's ten-day mean and its reference day, the reference day's MSE (the first run, the
    evaluation's seed) and the throughput.
    """
    from concurrent.futures import ThreadPoolExecutor

    out: dict[str, Any] = {}
    pool = ThreadPoolExecutor(args.workers)
    for twin in args.twin:
        out[str(twin)] = _access_demand_twin(Path(twin), args, pool)
        if args.output:
            _write_json(Path(args.output), out)
    if args.into:
        _into_results(args.into, out)


def _into_results(results: Path, measured: dict[str, Any]) -> None:
    """Set the corrected demand's figures as each draw's method in a results file (`bench_congestion.py`'s own).

    A twin folder is ``<work>/<preset>/seed<n>/twin``, as `one_draw` builds it; the figures
    before the correction stay beside, as ``method_before_access_correction``.
    """
    result = json.loads(Path(results).read_text())
    for twin, entry in measured.items():
        preset, seed = Path(twin).parent.parent.name, int(Path(twin).parent.name.removeprefix("seed"))
        draw = next(d for d in result["presets"][preset]["draws"] if d["probe_seed"] == seed)
        corrected = entry["corrected"]
        draw["method_before_access_correction"] = draw.get("method_before_access_correction", draw["method"])
        draw["method"] = {key: corrected[key] for key in (
            "tt_mse_s2", "throughput", "tt_mse_s2_paper_rule", "trips_compared", "slow_trips_compared",
            "geh_counted_share", "time_loss_error_by_interval", "time_loss_error_by_interval_sumo",
            "geh_all_links_share")}
        draw["method_detail"] = {key: value for key, value in corrected.items() if key not in draw["method"]}
        draw["access_correction"] = {"gaps": entry["gaps"], "vehicles_moved": entry["vehicles_moved"]}
    note = ("; the access correction (access_demand, on by default; it runs after SPSA and changes nothing "
            "before it) applied at each draw's calibrated θ with `bench_congestion.py access-demand --into`")
    for preset in result["presets"].values():
        preset["summary"] = summarise(preset["draws"])
        if note not in preset.get("defaults_at", ""):
            preset["defaults_at"] = preset.get("defaults_at", "") + note
    _write_json(Path(results), result)


def _access_demand_twin(twin_dir: Path, args: argparse.Namespace, pool: Any) -> dict[str, Any]:
    """Return `access_demand`'s figures of one twin."""
    from calibration.access_demand import correct_access_demand, hourly_intervals
    from calibration.access_waits import access_waits, model_access_waits
    from calibration.demand import Demand, write_route_file
    from calibration.evaluation import evaluate_scenario

    config = _config(twin_dir)
    intervals_s = _intervals_s(config)
    window_s = (intervals_s[1][0], intervals_s[-2][1])
    truth = TwinTruth(twin_dir)
    run = twin_dir / "run"
    files = run_files(run)
    seed = int(config["seed"])
    edges = truth.edges[["length_m", "speed_limit_mps"]]
    probe_trips = counted_probe_trips(twin_dir, config, read_network(twin_dir / "input" / "network.net.xml"))
    probes = access_waits(probe_trips, edges, intervals_s)
    probes_hourly = access_waits(probe_trips, edges, hourly_intervals(intervals_s), min_probes=1)
    vehicles = pd.read_parquet(run / "demand" / "vehicles.parquet")
    work = Path(tempfile.mkdtemp(prefix="access-"))
    written: dict[int, Path] = {}

    def simulate(batch: list[tuple[pd.DataFrame, int]]) -> list[SimulationResult]:
        for frame, _ in batch:  # one route file per demand, written before its runs share it
            if id(frame) not in written:
                written[id(frame)] = write_route_file(Demand(frame), work / f"demand{len(written)}.rou.xml")
        return list(pool.map(lambda item: run_simulation(
            files["net"], [written[id(item[0])]], parameters=files["parameters"], seed=item[1],
            record_routes=True, timeout_s=3600.0), batch))

    def waits(sims: list[SimulationResult]) -> list[pd.DataFrame]:
        return [model_access_waits(sim.trips, edges, intervals_s) for sim in sims]

    start = time.perf_counter()
    seeds = [seed + r for r in range(args.runs)]
    base = simulate([(vehicles, k) for k in seeds])
    correction = correct_access_demand(
        vehicles, probes, lambda batch: waits(simulate(list(batch))), seeds=seeds[:2],
        base_waits=waits(base[:2]), strengths=args.strengths, seed=seed,
        probes_hourly=None if args.whole_interval else probes_hourly)
    final = simulate([(correction.vehicles, k) for k in seeds]) if correction.moved else base
    observed = pd.read_parquet(files["observed"][0])
    day = floor_case(truth.truth_dir, observed).day
    counts = pd.read_parquet(twin_dir / "input" / "counts.parquet")
    entry: dict[str, Any] = {"gaps": correction.gaps.round(3).to_dict(orient="records"),
                             "vehicles_moved": int(len(correction.vehicles) - len(vehicles))}
    for name, sims, frame in (("unmoved", base, vehicles), ("corrected", final, correction.vehicles)):
        scheduled = frame.set_index("vehicle_id")["depart_s"]
        at_limits = pd.Series(route_time_at_limits_s(frame["edges"], truth.edges), index=scheduled.index)
        measured = measure_scenario(sims, [scheduled] * len(sims), [at_limits] * len(sims), truth, intervals_s,
                                    reference_day=day)
        mse = [travel_time_loss(sim, observed, window_s=window_s).mse_s2 for sim in sims]
        # the evaluation's own scoring of the run at the run's seed (what metrics.json says): the
        # first run has the evaluation's seed and options
        fit = evaluate_scenario(sims[0], observed, counts, frame, intervals_s, edge_length_m=truth.edges["length_m"])
        entry[name] = {"tt_mse_s2": fit.mse_s2, "throughput": fit.throughput,
                       "tt_mse_s2_paper_rule": fit.mse_s2_paper_rule, "trips_compared": fit.n_compared,
                       "slow_trips_compared": fit.n_slow, "geh_counted_share": fit.geh_share_below_5,
                       "tt_mse_s2_by_run": mse, **measured}
        print(f"{twin_dir} {name}: MSE {fit.mse_s2:,.0f} s² (runs {', '.join(f'{m:,.0f}' for m in mse)}), time loss "
              + ", ".join(f"{k} {v:+.1%}" for k, v in measured["time_loss_error_by_interval"].items())
              + "; reference day " + ", ".join(
                  f"{v:+.1%}" for v in measured["time_loss_error_by_interval_reference_day"].values())
              + f"; throughput {measured['throughput_run']:.3f}", flush=True)
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(correction.gaps.round(1).to_string(), flush=True)
    entry["wall_s"] = time.perf_counter() - start
    return entry


def named_edge_times(runs: dict[str, pd.DataFrame], edges: list[str] | None,
                     window_s: tuple[float, float]) -> pd.DataFrame:
    """Return, per run and edge, how many vehicles entered the edge in ``window_s`` and their mean time on it.

    A vehicle's time on an edge runs from leaving the previous one (its actual departure for
    the first) to leaving this one; routes as driven (``record_routes``).
    """
    wanted = set(edges or ())
    entries: dict[tuple[str, str], list[float]] = {(name, e): [] for name in runs for e in wanted}
    for name, trips in runs.items():
        if not wanted or "edges" not in trips.columns:
            continue
        for route, exits, depart in zip(trips["edges"], trips["exit_times_s"], trips["depart_s"], strict=True):
            if not isinstance(route, (list, np.ndarray)) or not wanted.intersection(route):
                continue
            entered = depart
            for edge, left in zip(route, exits, strict=False):
                if edge in wanted and window_s[0] <= entered < window_s[1] and left >= entered:
                    entries[name, edge].append(left - entered)
                entered = left
    table = pd.DataFrame({f"{name} {what}": pd.Series({e: (len(v) if what == "n" else np.mean(v) if v else np.nan)
                                                        for (n, e), v in entries.items() if n == name})
                          for name in runs for what in ("n", "s")})
    return table.reindex(list(edges or ()))


def with_local_meso_type(net: Path, theta: dict[str, Any], edges: list[str], scale: dict[str, Any],
                         out_dir: Path) -> tuple[Path, Path]:
    """Write ``net`` with ``edges`` retyped to a meso edge type of their own, and that type; return both files.

    The type carries θ's meso values (SUMO's defaults where θ has none), each key of ``scale``
    (``tauff``, ``taufj``, ``taujf``, ``taujj``, ``tls_penalty``, ``minor_penalty``) times its
    factor: a local capacity the global θ does not have. A meso type applies to the edges of
    that type in the network (an additional file's ``<type><meso/></type>``).
    """
    import re

    text = net.read_text()
    for edge in edges:
        text, found = re.subn(r'(<edge id="' + re.escape(edge) + r'"[^>]*?) type="[^"]*"', r'\1 type="trajcal.local"',
                              text, count=1)
        if not found:
            raise SystemExit(f"edge {edge!r} with a type attribute is not in {net}")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "network.net.xml").write_text(text)
    attributes = {"tauff": "tauff", "taufj": "taufj", "taujf": "taujf", "taujj": "taujj",
                  "tls_penalty": "tlsPenalty", "minor_penalty": "minorPenalty"}
    values = {key: float(theta.get(f"meso_{key}", param_space.PARAMETER_SPACE[f"meso_{key}"].default))
              * float(scale.get(key, 1.0)) for key in attributes}
    unknown = set(scale) - set(attributes)
    if unknown:
        raise SystemExit(f"--local-scale knows {sorted(attributes)}, not {sorted(unknown)}")
    junction = str(bool(theta.get("meso_junction_control", False))).lower()
    meso = " ".join(f'{attributes[k]}="{v:.4f}"' for k, v in values.items())
    (out_dir / "local.add.xml").write_text(f'<additional>\n  <type id="trajcal.local">\n    <meso {meso} '
                                           f'junctionControl="{junction}"/>\n  </type>\n</additional>\n')
    return out_dir / "network.net.xml", out_dir / "local.add.xml"


def with_trucks(routes: Path, truth_meta: dict[str, Any], share: float, out: Path, seed: int = 0,
                attributes: dict[str, str] | None = None) -> Path:
    """Write ``routes`` with ``share`` of its vehicles that are no probes made trucks; return ``out``.

    The truck type (the truth's, or ``attributes``: SUMO fills what they leave out from
    its vClass defaults) is written into the file, so θ (the default type's) leaves them alone.
    """
    import re

    truck = attributes or truth_meta["truth"]["vehicle_types"]["truck"]
    attributes = " ".join(f'{k}="{v}"' for k, v in truck.items())
    rng = np.random.default_rng(seed)

    def retype(match: re.Match) -> str:
        tag = match.group(0)
        if 'id="probe_' in tag or rng.random() >= share:  # connected cars stay cars
            return tag
        return tag.replace("<vehicle ", '<vehicle type="truck" ', 1)

    text = re.sub(r"<vehicle [^>]*>", retype, routes.read_text())
    out.write_text(text.replace("<routes>", f'<routes>\n    <vType id="truck" {attributes}/>', 1))
    return out


def with_more_departures(routes: Path, edge: str, share: float, window_s: tuple[float, float], out: Path,
                         seed: int = 0) -> tuple[Path, int]:
    """Write ``routes`` with ``share`` more vehicles departing from ``edge`` in ``window_s``; return it and how many.

    Each added vehicle copies a random one of the demand's own (no probe) departing there
    then, on its route, within a minute of its departure: the access edge's demand a few
    per cent higher, as the probes' sampling allows, the rest of the day unchanged.
    """
    import re

    text = routes.read_text()
    route_edges = dict(re.findall(r'<route id="([^"]+)" edges="([^"]+)"', text))
    vehicles = re.findall(r'(<vehicle id="([^"]+)" depart="([0-9.]+)"[^>]*?(?:/>|>.*?</vehicle>))', text, flags=re.S)
    rng = np.random.default_rng(seed)
    rows = [(float(depart), tag) for tag, _, depart in vehicles]
    added = 0
    for tag, vid, depart in vehicles:
        route = re.search(r'route="([^"]+)"', tag)
        if (vid.startswith("probe_") or route is None or route_edges[route.group(1)].split()[0] != edge
                or not window_s[0] <= float(depart) < window_s[1] or rng.random() >= share):
            continue
        at = float(depart) + rng.uniform(-60.0, 60.0)
        rows.append((at, f'<vehicle id="more_{vid}" depart="{at:.2f}" route="{route.group(1)}"/>'))
        added += 1
    rows.sort(key=lambda row: row[0])  # SUMO loads a route file's departures in order
    head = text[:text.index("<vehicle ")]
    out.write_text(head + "\n    ".join(tag for _, tag in rows) + "\n</routes>\n")
    return out, added


def combine(args: argparse.Namespace) -> None:
    """Write one results file from several (e.g. one per preset, or draws of one preset run apart).

    A preset's draws are merged by probe seed, a later part's draw replacing an earlier one's,
    and its summary is made anew over them.
    """
    result: dict[str, Any] = {"presets": {}}
    commands = []
    for path in args.parts:
        part = json.loads(Path(path).read_text())
        for name, entry in part.get("presets", {}).items():
            merged = result["presets"].setdefault(name, {**entry, "draws": []})
            merged.update({k: v for k, v in entry.items() if k != "draws"})
            seeds = {d["probe_seed"] for d in entry["draws"]}
            merged["draws"] = sorted([d for d in merged["draws"] if d["probe_seed"] not in seeds] + entry["draws"],
                                     key=lambda d: d["probe_seed"])
            merged["summary"] = summarise(merged["draws"])
            _forget_measured_failures(merged)
        commands.append(part.get("command", ""))
    result["command"] = " ; ".join(c for c in commands if c)
    _write_json(args.output, result)


def _overrides(args: argparse.Namespace) -> dict:
    values = {}
    for item in args.set or []:
        key, value = item.split("=", 1)
        values[key] = float(value) if value.replace(".", "", 1).replace("-", "", 1).isdigit() else value
    return values


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command")
    parser.add_argument("--presets", nargs="+", default=["demo", "jam"])
    parser.add_argument("--probe-seeds", nargs="+", type=int, default=[2, 3, 4])
    parser.add_argument("--work", type=Path, default=None, help="folder for the twins (default: a temp dir)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    parser.add_argument("--resume", action="store_true", help="keep the draws already in --output")
    # extend: a repeated flag adds its settings (with the default, the last one alone counted)
    parser.add_argument("--supply", nargs="*", action="extend", default=[],
                        help="supply settings key=value for every draw's calibration, e.g. distribution_weight=1 "
                             "(a variant: write it to its own --output)")
    parser.add_argument("--departures", nargs="*", action="extend", default=[],
                        help="departures settings key=value for every draw's run, e.g. draws=5 (a variant)")
    parser.add_argument("--runs", type=int, default=3,
                        help="SUMO runs (seeds) of the calibrated scenario for the time loss and GEH")
    d = sub.add_parser("diagnose", help="the cross cases of one finished run on the twin's truth")
    d.add_argument("--twin", type=Path, required=True)
    d.add_argument("--run", type=Path, default=None, help="the run folder (default: <twin>/run)")
    d.add_argument("--only", nargs="*", help="cases whose name contains one of these words")
    d.add_argument("--set", nargs="*", help="parameter overrides name=value for every case")
    d.add_argument("--sumo-option", nargs="*", help="extra SUMO options for every case")
    d.add_argument("--local-edges", type=lambda text: [e for e in text.split(",") if e], default=None,
                   help="edges given a meso type of their own in the calibrated cases: --local-edges=a,-b")
    d.add_argument("--local-scale", nargs="*", default=[],
                   help="their meso values as θ's times a factor: tauff=1.25 taujj=1.25 tls_penalty=1.1")
    d.add_argument("--max-teleports", type=int, default=None, help="stop a gridlocked case's run there")
    d.add_argument("--truck-share", type=float, default=0.0,
                   help="make this share of the method demand's non-probe vehicles the truth's trucks")
    d.add_argument("--truck-type", nargs="*", default=None,
                   help="the trucks' vType attributes key=value instead of the truth's, e.g. vClass=truck length=12")
    d.add_argument("--more-from", default=None,
                   help="an access edge whose departures in --more-window get --more-share more vehicles "
                        "(--more-from=-a#1, with '=')")
    d.add_argument("--more-share", type=float, default=0.05)
    d.add_argument("--more-window", nargs=2, type=float, default=[16.0, 18.0], help="hours")
    d.add_argument("--output", type=Path, default=None)
    m = sub.add_parser("measure", help="one draw from an already calibrated twin")
    m.add_argument("--twin", type=Path, required=True)
    m.add_argument("--probe-seed", type=int, default=None)
    m.add_argument("--label", default="demo")
    m.add_argument("--runs", type=int, default=3)
    m.add_argument("--note", default="")
    m.add_argument("--parameters", type=Path, default=None,
                   help="another run's supply/calibrated_parameters.json to measure instead of this run's θ")
    m.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    s = sub.add_parser("spread", help="the truth's own day-to-day spread of the time loss (one twin)")
    s.add_argument("--twin", type=Path, required=True)
    s.add_argument("--label", default="demo")
    s.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    n = sub.add_parser("scan", help="the loss along one parameter at a run's calibrated θ")
    n.add_argument("--twin", type=Path, required=True)
    n.add_argument("--parameter", required=True)
    n.add_argument("--values", nargs="+", type=float, required=True)
    n.add_argument("--seeds", nargs="+", type=int, default=[101, 102])
    n.add_argument("--output", type=Path, default=None)
    w = sub.add_parser("waits", help="how typical the reference day is; where trips wait to get on, truth and model")
    w.add_argument("--twin", type=Path, required=True)
    w.add_argument("--interval", type=int, default=2, help="which main interval's access edges (0: the first)")
    w.add_argument("--top", type=int, default=8)
    w.add_argument("--edges", type=lambda text: [e for e in text.split(",") if e], default=None,
                   help="edges whose entries and mean time to show, the truth's day run too: "
                        "--edges=a,-b,c (with '=', as edge ids may start with '-')")
    w.add_argument("--window", nargs=2, type=float, default=[17.0, 18.5], help="hours of the edges' entries")
    w.add_argument("--output", type=Path, default=None)
    a = sub.add_parser("ablate", help="the truth's own day with each of its features outside the model class off")
    a.add_argument("--twin", type=Path, required=True)
    a.add_argument("--only", nargs="*", help="cases whose name contains one of these words")
    a.add_argument("--edges", type=lambda text: [e for e in text.split(",") if e], default=None,
                   help="edges whose entries and mean time to show: --edges=a,-b,c")
    a.add_argument("--window", nargs=2, type=float, default=[17.0, 18.5], help="hours of the edges' entries")
    a.add_argument("--max-teleports", type=int, default=None,
                   help="stop a case's SUMO run after this many teleports (a gridlock; SUMO's --max-num-teleports)")
    a.add_argument("--output", type=Path, default=None)
    x = sub.add_parser("access", help="departures per access edge in a window: truth, probes scaled, method")
    x.add_argument("--twin", type=Path, required=True)
    x.add_argument("--window", nargs=2, type=float, default=[16.0, 18.0], help="hours of the departures")
    x.add_argument("--top", type=int, default=5)
    x.add_argument("--edge", default=None, help="the access edge to show day by day (default: the longest wait); "
                                                "--edge=-a#1, with '='")
    x.add_argument("--output", type=Path, default=None)
    y = sub.add_parser("poisson-days", help="a run's time loss on Poisson days of its demand (day-to-day variation)")
    y.add_argument("--twin", nargs="+", required=True, help="twin folders, each with its calibrated run/")
    y.add_argument("--runs", type=int, default=3)
    y.add_argument("--output", type=Path)
    t = sub.add_parser("edge-times", help="where a run's calibrated model is faster or slower than the probes, by edge")
    t.add_argument("--twin", nargs="+", required=True, help="twin folders, each with its calibrated run/")
    t.add_argument("--top", type=int, default=10)
    t.add_argument("--output", type=Path)
    q = sub.add_parser("access-demand", help="the access correction on finished runs, beside the unmoved demand")
    q.add_argument("--twin", nargs="+", required=True, help="twin folders, each with its calibrated run/")
    q.add_argument("--strengths", type=float, nargs="+", default=[1.0, 2.0])
    q.add_argument("--runs", type=int, default=3, help="SUMO runs of each demand for the figures")
    q.add_argument("--whole-interval", action="store_true", help="move the whole interval, not the hours queued")
    q.add_argument("--workers", type=int, default=2)
    q.add_argument("--output", type=Path)
    q.add_argument("--into", type=Path, help="a results file whose draws' method figures become the corrected ones")
    c = sub.add_parser("combine", help="one results file from several")
    c.add_argument("parts", nargs="+", type=Path)
    c.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args()
    if args.command == "diagnose":
        diagnose(args)
    elif args.command == "combine":
        combine(args)
    elif args.command == "scan":
        scan(args)
    elif args.command == "waits":
        waits(args)
    elif args.command == "ablate":
        ablate(args)
    elif args.command == "access-demand":
        access_demand(args)
    elif args.command == "access":
        access(args)
    elif args.command == "poisson-days":
        poisson_days(args)
    elif args.command == "edge-times":
        edge_times_cmd(args)
    elif args.command == "spread":
        spread(args)
    elif args.command == "measure":
        measure(args)
    else:
        benchmark(args)


if __name__ == "__main__":
    main()
