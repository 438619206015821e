"""`trajcal calibrate` end to end at the paper's city size: wall time, peak memory, per-stage profile.

Runs ``trajcal calibrate`` on the city ``benchmarks/scale_city.py`` built, with its default
configuration (25 SPSA iterations, the screening on, two SUMO workers), from an empty cache;
then once more unchanged, which must take every step from the cache. While each runs, the
resident memory of trajcal and all its children (SUMO, the temporary Prefect server) is
summed and sampled every second: ``peak_rss_mb`` is the largest sum, what the machine had to
hold at once. The per-stage figures come from the run's own ``profile.json``; the
calibration's figures (method against the baselines) from its ``metrics.json``. Merged into
``benchmarks/results/scale_end_to_end.json``::

    nice -n 10 .venv/bin/python benchmarks/scale_city.py --out /tmp/trajcal-scale/city --days 10 --workers 2
    nice -n 10 .venv/bin/python benchmarks/bench_scale_end_to_end.py --city /tmp/trajcal-scale/city
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_end_to_end import NAMES, scenario_figures  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "scale_end_to_end.json"
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def _tree_rss_mb(root: int) -> float:
    """Return the summed resident memory of ``root`` and all its descendants, MiB."""
    parent, rss = {}, {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as handle:
                fields = handle.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended while read
        pid = int(entry.name)
        parent[pid], rss[pid] = int(fields[1]), int(fields[21]) * PAGE_MB
    tree, todo = {root}, [root]
    while todo:
        p = todo.pop()
        for child in (c for c, pp in parent.items() if pp == p):
            if child not in tree:
                tree.add(child)
                todo.append(child)
    return sum(rss.get(p, 0.0) for p in tree)


def run_calibrate(config: Path, log: Path, env: dict[str, str], *, rss_root: int | None = None) -> dict[str, Any]:
    """Run ``trajcal calibrate``; return its wall time, exit code and the tree's peak resident memory.

    The tree is trajcal's process and its children, or the one under ``rss_root`` when given.
    """
    peak = [0.0]
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "calibrate", "--config", str(config)],
                                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)

        def sample() -> None:
            while proc.poll() is None:
                peak[0] = max(peak[0], _tree_rss_mb(proc.pid if rss_root is None else rss_root))
                time.sleep(1.0)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        code = proc.wait()
        sampler.join()
    wall = time.perf_counter() - start
    if code:
        sys.exit(f"trajcal calibrate exited {code}; its log: {log}\n{log.read_text()[-4000:]}")
    return {"wall_s": round(wall, 1), "peak_rss_mb": round(peak[0]), "log": str(log)}


def sumo_evaluations(profile: dict[str, Any]) -> dict[str, Any]:
    """Return the SUMO runs of SPSA's and the screening's evaluations: how many, median wall and CPU time."""
    runs = [r for r in profile["runs"] if r["sumo_runs"] and r["stage"].startswith("evaluate")]
    wall = [r["sumo_wall_s"] / r["sumo_runs"] for r in runs]
    cpu = [r["sumo_cpu_s"] / r["sumo_runs"] for r in runs]
    return {"evaluations": sum(r["sumo_runs"] for r in runs),
            "median": round(statistics.median(wall), 1) if wall else None,
            "median_cpu": round(statistics.median(cpu), 1) if cpu else None,
            "sumo_runs_all": profile["sumo_runs"]}


def _batch(record: dict[str, Any]) -> str | None:
    """Return which batch of side-by-side SUMO runs a task run belongs to (None: not a SUMO evaluation)."""
    run = record["run"]
    if record["stage"] == "simulate_scenario":
        return "scenarios"
    if not run.startswith("evaluate-"):
        return None
    kind = run.split("-")[1]  # screen, k<N> (k0 holds the step gain's estimates), verify
    return kind


def cost_model(profile: dict[str, Any], workers: tuple[int, ...] = (1, 2, 4, 16)) -> dict[str, Any]:
    """Return the calibration's wall time predicted for other numbers of SUMO workers, from its profile.

    A batch of runs side by side (the screening, each SPSA iteration, the verification, the
    scenarios) is scheduled on W workers longest run first, each run as long as it was
    measured (about ceil(n / W) rounds when its runs cost alike); the rest of the run
    (demand, writing, Prefect) is what the measured wall time leaves when the batches' own
    spans are taken out. SPSA's iterations follow one another: each holds 2q runs (q = 1 by
    default), so workers beyond 2q shorten only the screening, the step gain's estimates, the
    verification and the scenarios, unless q is raised with them.
    """
    import math

    batches: dict[str, list[dict[str, Any]]] = {}
    for r in profile["runs"]:
        key = _batch(r)
        if key is not None and r["sumo_runs"]:
            batches.setdefault(key, []).append(r)
    span = {k: max(r["begin_s"] + r["wall_s"] for r in rs) - min(r["begin_s"] for r in rs) for k, rs in batches.items()}
    median = {k: statistics.median(r["wall_s"] for r in rs) for k, rs in batches.items()}
    rest_s = profile["wall_s"] - sum(span.values())
    predicted = {str(w): round(rest_s + sum(_makespan([r["wall_s"] for r in rs], w) for rs in batches.values()))
                 for w in workers}
    rounds = {str(w): sum(math.ceil(len(rs) / w) for rs in batches.values()) for w in workers}
    return {"batches": {k: len(rs) for k, rs in batches.items()}, "rest_s": round(rest_s, 1),
            "median_run_s": round(statistics.median(r["wall_s"] for rs in batches.values() for r in rs), 1),
            "median_run_s_by_batch": {k: round(v, 1) for k, v in median.items()},
            "rounds": rounds, "predicted_calibrate_s": predicted,
            "measured_calibrate_s": round(profile["wall_s"], 1)}


def _makespan(walls: list[float], workers: int) -> float:
    """Return how long ``walls`` take on ``workers``, each run to the first free worker, longest first."""
    import heapq

    free = [0.0] * workers
    for wall in sorted(walls, reverse=True):
        heapq.heapreplace(free, free[0] + wall)
    return max(free)


def cache_states(profile: dict[str, Any]) -> dict[str, Any]:
    """Return a run's task runs counted by final state, and the stages that did not all come from the cache."""
    states: dict[str, int] = {}
    for stage in profile["stages"].values():
        for state, n in stage["states"].items():
            states[state] = states.get(state, 0) + n
    return {"states": states, "stages_not_cached": sorted(
        name for name, s in profile["stages"].items() if set(s["states"]) - {"Cached"})}


def variant_config(config: Any, city: Path, name: str, *, simulation: dict[str, Any] | None = None,
                   **supply: Any) -> Path:
    """Write the city's configuration with ``supply`` and ``simulation`` settings changed, into run-<name>/.

    It has a cache of its own, which keeps the variant end to end: no stage comes from the
    default run's cache.
    """
    from calibration.config import dump_config
    from calibration.io import write_text

    variant = config.model_copy(update={"supply": config.supply.model_copy(update=supply),
                                        "simulation": config.simulation.model_copy(update=simulation or {}),
                                        "output_dir": city / f"run-{name}",
                                        "result_storage": city / f".trajcal-cache-{name}"})
    path = city / f"config_{name}.yaml"
    write_text(path, dump_config(variant))
    return path


def short_config(config: Any, city: Path) -> Path:
    """Write the city's configuration with no screening and one SPSA iteration, into run-rerun/; return its file.

    What a cached re-run costs depends on the city's size (route files, report, the digests of
    its trip tables), hardly on how many SPSA evaluations the cache holds (62 took 0.6 s).
    """
    return variant_config(config, city, "rerun", max_iter=1,
                          screening=config.supply.screening.model_copy(update={"enabled": False}))


def held_config(config: Any, city: Path, *, name: str = "held", simulation: dict[str, Any] | None = None) -> Path:
    """Write the city's configuration with SPSA held to all its ``max_iter`` iterations (``tol: 0``), into run-held/."""
    return variant_config(config, city, name, simulation=simulation, tol=0.0)


def dask_cluster(workers: int) -> Any:
    """Start a ``distributed.LocalCluster`` of ``workers`` processes, one thread each, that can import trajcal.

    A real cluster's scheduler address goes into ``simulation.dask_address`` the same way
    (docs/operations.md); its workers need trajcal and SUMO installed.
    """
    import distributed

    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    return distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                    dashboard_address=None)


def measure_rerun(config_file: Path, out_dir: Path, city: Path, env: dict[str, str]) -> dict[str, Any]:
    """Run a calibration, then the same again; return both wall times and the second run's task states."""
    first = run_calibrate(config_file, city / "calibrate-rerun-first.log", env)
    print(f"first run: {first['wall_s']:.0f} s", flush=True)
    again = run_calibrate(config_file, city / "calibrate-rerun-cached.log", env)
    profile = json.loads((out_dir / "profile.json").read_text())
    slowest = sorted(profile["stages"].items(), key=lambda kv: -kv[1]["wall_s"])[:8]
    return {"first_run_s": first["wall_s"], "cached_rerun_s": again["wall_s"],
            "flow_s": round(profile["wall_s"], 1), **cache_states(profile),
            "slowest_stages_s": {name: round(s["wall_s"], 2) for name, s in slowest},
            "config": "the default configuration without the screening and with one SPSA iteration"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", type=Path, default=Path("/tmp/trajcal-scale/city"))
    parser.add_argument("--fresh", action="store_true", help="remove the city's run and cache folders first")
    parser.add_argument("--skip-cached", action="store_true", help="no second, cached run")
    parser.add_argument("--floors", action="store_true",
                        help="keep the twin's truth_dir: also simulate the floors (the reference day's truth and "
                             "each other day's, with its rerouting drivers), which a real city has not")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--rerun-only", action="store_true",
                        help="measure the cached re-run alone: a short calibration (no screening, one SPSA "
                             "iteration) into run-rerun/, then the same again; recorded under cached_rerun")
    parser.add_argument("--dask-workers", type=int, default=0,
                        help="SPSA's and the other SUMO evaluations on a distributed.LocalCluster of this many "
                             "workers (simulation.task_runner: dask), into run-dask<N>/ with a cache of its own; "
                             "recorded under dask.end_to_end")
    parser.add_argument("--hold-iterations", action="store_true",
                        help="SPSA runs all its max_iter iterations (the stopping rule off), into run-held/ with "
                             "a cache of its own")
    args = parser.parse_args()

    from calibration.config import load_config

    config_file = args.city / "config.yaml"
    if not args.floors:
        # A city's own configuration: no truth to score floors against (they are the twin's yardstick,
        # one truth-model SUMO run per probe day, not part of a city's weekly job).
        from calibration.config import dump_config
        from calibration.io import write_text

        city_file = args.city / "config_city.yaml"
        write_text(city_file, dump_config(load_config(config_file).model_copy(update={"truth_dir": None})))
        config_file = city_file
    config = load_config(config_file)
    cluster, simulation, variant = None, None, "held" if args.hold_iterations else ""
    if args.dask_workers:
        cluster = dask_cluster(args.dask_workers)
        simulation = {"task_runner": "dask", "dask_address": cluster.scheduler_address,
                      "workers": args.dask_workers}
        variant = "-".join(filter(None, [variant, f"dask{args.dask_workers}"]))
    if args.rerun_only:
        config_file = short_config(config, args.city)
        config = load_config(config_file)
    elif args.hold_iterations:
        config_file = held_config(config, args.city, name=variant, simulation=simulation)
        config = load_config(config_file)
    elif cluster is not None:
        config_file = variant_config(config, args.city, variant, simulation=simulation)
        config = load_config(config_file)
    out_dir, cache_dir = Path(config.output_dir), Path(config.cache_dir)
    if args.fresh:
        for folder in (out_dir, cache_dir):
            shutil.rmtree(folder, ignore_errors=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PREFECT_HOME=str(args.city / "prefect-home"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false", PYTHONUNBUFFERED="1")
    env.pop("PREFECT_API_URL", None)
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    load_start = os.getloadavg()
    if args.rerun_only:
        shutil.rmtree(out_dir, ignore_errors=True)
        shutil.rmtree(cache_dir, ignore_errors=True)
        rerun = measure_rerun(config_file, out_dir, args.city, env)
        rerun.update(started=started, load_average_at_start=load_start, load_average_at_end=os.getloadavg(),
                     command=f"nice -n 10 .venv/bin/python benchmarks/bench_scale_end_to_end.py --city {args.city} "
                             "--rerun-only")
        merged = json.loads(args.results.read_text()) if args.results.exists() else {"benchmark": "scale_end_to_end"}
        merged["cached_rerun"] = rerun
        args.results.write_text(json.dumps(merged, indent=2) + "\n")
        print(json.dumps(rerun, indent=2))
        return
    logs = "-".join(filter(None, ["calibrate", variant]))  # the default run's logs stay
    # On Dask the SUMO runs are the cluster's, children of this process, not of trajcal's.
    rss_root = os.getpid() if cluster is not None else None
    first = run_calibrate(config_file, args.city / f"{logs}.log", env, rss_root=rss_root)
    print(f"calibrate: {first['wall_s']:.0f} s, peak RSS {first['peak_rss_mb']:,} MB", flush=True)
    profile = json.loads((out_dir / "profile.json").read_text())
    shutil.copy(out_dir / "profile.json", args.city / "profile-first-run.json")  # the cached run rewrites it
    metrics = json.loads((out_dir / "metrics.json").read_text())
    spsa = json.loads((out_dir / "supply" / "calibrated_parameters.json").read_text())
    cached: dict[str, Any] = {}
    if not args.skip_cached:
        cached = run_calibrate(config_file, args.city / f"{logs}-cached.log", env, rss_root=rss_root)
        cached.update(cache_states(json.loads((out_dir / "profile.json").read_text())))
        print(f"cached re-run: {cached['wall_s']:.0f} s; task states {cached['states']}", flush=True)
    sumo = sumo_evaluations(profile)
    scenarios = {NAMES.get(name, name): scenario_figures(row) for name, row in metrics["scenarios"].items()}
    mse = {name: s["tt_mse_s2"] for name, s in scenarios.items()}
    figures = {
        "calibrate_s": first["wall_s"],
        "cached_rerun_s": cached.get("wall_s"),
        "peak_rss_mb": first["peak_rss_mb"],
        "stages_s": {k: round(v, 1) for k, v in profile["stages_s"].items()},
        "evaluations": sumo["evaluations"],
        "cost_model": cost_model(profile),
        "calibration": {
            **scenarios,
            "ratios": {f"method_over_{k}": mse["method"] / mse[k] for k in mse if k != "method" and mse[k]},
            "spsa_iterations": spsa["iterations"], "spsa_status": spsa["status"],
            "calibrated": spsa.get("names") or spsa.get("parameters"),
        },
        "end_to_end": {
            "started": started,
            "command": f"nice -n 10 .venv/bin/python benchmarks/bench_scale_end_to_end.py --city {args.city}"
                       + (" --floors" if args.floors else "") + (" --hold-iterations" if args.hold_iterations else "")
                       + (f" --dask-workers {args.dask_workers}" if cluster is not None else ""),
            "floors": args.floors,
            "spsa_held_to_max_iter": args.hold_iterations,
            "load_average_at_start": load_start, "load_average_at_end": os.getloadavg(),
            "first_run": first, "cached_run": cached, "sumo": sumo,
            "sumo_peak_rss_mb": profile.get("sumo_peak_rss_mb"),
            "trajcal_peak_rss_mb": profile.get("peak_rss_mb"),
        },
    }
    merged = json.loads(args.results.read_text()) if args.results.exists() else {"benchmark": "scale_end_to_end"}
    if cluster is not None:  # beside the default run's figures, not in their place
        cluster.close()
        figures["end_to_end"].update(dask_workers=args.dask_workers, cpus=os.cpu_count(),
                                     peak_rss_tree="this benchmark's process and all its children: trajcal, "
                                                   "the Dask scheduler and workers, SUMO")
        merged.setdefault("dask", {})["end_to_end"] = figures
    else:
        merged.update(figures)
        merged.setdefault("sumo_eval_s", {})["median"] = sumo["median"]
    args.results.write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
