"""Map matching of the twin's raw GPS against its true routes: accuracy by sampling interval, speed, scale.

    .venv/bin/python benchmarks/bench_map_matching.py [--twin DIR] [--week | --week-only] [--sumolib-trips 150]
                                                      [--seeds 0 1 2] [--week-city DIR] [--speed-only]

Without ``--twin`` the small twin is built in a temporary folder (real SUMO, about a
minute). For each sampling interval (1, 5, 15, 30 s; noise σ = 10 m, outliers, dropouts
and gaps as `twincity.gps.GpsTraceSpec`) the probes' GPS is synthesised from
their true trip records, validated and matched with the default matcher (hmm) on both workers; each
matched route is compared with the true one:

- recall: share of the true route's length on the matched route; precision: share of the
  matched length on the true route (median over matched trips);
- exact route share: matched edge list identical to the true one;
- travel-time error: |matched arrival − departure − true| / true (median).

At 5 s, for each GPS noise seed of ``--seeds``, the HMM on SUMO's connections (``hmm``,
the default) and fastmm match the same fixes, one process each, side by side: accuracy,
fixes/s, and the routes that are not exact sorted into classes of miss (`miss_classes`).
sumolib's mapTrace runs on the first ``--sumolib-trips`` trips beside fastmm (0: skip, the
previous figures kept). ``--week`` tiles
the twin's traces into ≥ 5 M fixes and times validation plus matching on two workers,
with the peak RSS; with ``--week-city`` (a city of ``benchmarks/scale_city.py``) it takes
that city's own probes of its first ``--week-days`` days instead, and scores them against
their true routes too. ``--speed-only`` measures the hmm's fixes per second of one process
at 5 s (wall and CPU time, median of 3 runs per seed). Results go to
benchmarks/results/map_matching.json (keys kept when this run does not measure them, e.g.
``end_to_end``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from calibration import gps, io  # noqa: E402
from calibration import map_matching as mm  # noqa: E402
from calibration.network import read_network  # noqa: E402
from twincity.gps import GpsTraceSpec, synthesize_gps  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "map_matching.json"


def route_scores(matched: pd.DataFrame, truth: pd.DataFrame, length_m: pd.Series) -> pd.DataFrame:
    """Return per matched trip: recall, precision (length-weighted), exact route, travel-time error."""
    rows = []
    for trip_id, edges, depart, arrival in zip(matched["trip_id"], matched["edges"], matched["depart_s"],
                                               matched["arrival_s"], strict=True):
        true = list(truth.at[trip_id, "edges"])
        mine = list(edges)
        true_set, mine_set = set(true), set(mine)
        l_true = float(length_m[true].sum())
        l_mine = float(length_m[mine].sum())
        true_tt = float(truth.at[trip_id, "arrival_s"] - truth.at[trip_id, "depart_s"])
        rows.append({
            "trip_id": trip_id,
            "recall": float(length_m[[e for e in true if e in mine_set]].sum()) / l_true if l_true else 1.0,
            "precision": float(length_m[[e for e in mine if e in true_set]].sum()) / l_mine if l_mine else 0.0,
            "exact": mine == true,
            "tt_error": abs((arrival - depart) - true_tt) / max(true_tt, 1e-9),
        })
    return pd.DataFrame(rows)


def _reverse(graph: mm.MatchGraph, a: str, b: str) -> bool:
    i, j = graph.index[a], graph.index[b]
    return bool(graph.from_node[i] == graph.to_node[j] and graph.to_node[i] == graph.from_node[j])


def miss_classes(matched: pd.DataFrame, truth: pd.DataFrame, graph: mm.MatchGraph) -> dict[str, int]:
    """Return, over the trips whose matched route is not the true one, how often each kind of difference occurs.

    The two edge lists are aligned (difflib); each differing stretch is named by where it is
    (``start``, ``end``, ``middle``) and what it is: ``missing`` true edges (a ``u-turn`` if the
    true stretch turns round), ``extra`` edges (``u-turn`` likewise), ``opposite`` (the reverse
    of true edges) or ``other`` (a parallel or wrong street).
    """
    import difflib
    from collections import Counter

    counts: Counter = Counter()
    for trip_id, edges in zip(matched["trip_id"], matched["edges"], strict=True):
        true, mine = list(truth.at[trip_id, "edges"]), list(edges)
        if true == mine:
            continue
        counts["trips"] += 1
        for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(a=true, b=mine, autojunk=False).get_opcodes():
            if tag == "equal":
                continue
            where = "start" if i1 == 0 and j1 == 0 else "end" if i2 == len(true) and j2 == len(mine) else "middle"
            if tag == "delete":
                turn = any(_reverse(graph, a, b)
                           for a, b in zip(true[max(i1 - 1, 0):i2], true[i1:i2 + 1], strict=False))
                kind = "missing u-turn" if turn else "missing"
            elif tag == "insert":
                turn = any(_reverse(graph, a, b)
                           for a, b in zip(mine[max(j1 - 1, 0):j2], mine[j1:j2 + 1], strict=False))
                kind = "extra u-turn" if turn else "extra"
            else:
                opposite = all(any(_reverse(graph, a, b) for b in true[i1:i2]) for a in mine[j1:j2])
                kind = "opposite" if opposite else "other"
            counts[f"{where} {kind}"] += 1
    return dict(counts.most_common())


def summarise(scores: pd.DataFrame, n_trips: int) -> dict:
    return {"recall": round(float(scores["recall"].median()), 4),
            "precision": round(float(scores["precision"].median()), 4),
            "recall_mean": round(float(scores["recall"].mean()), 4),
            "precision_mean": round(float(scores["precision"].mean()), 4),
            "exact_route_share": round(float(scores["exact"].mean()), 4),
            "tt_error_median": round(float(scores["tt_error"].median()), 5),
            "trips": n_trips, "trips_matched": len(scores),
            "matched_share": round(len(scores) / max(n_trips, 1), 4)}


def gps_of(trips: pd.DataFrame, graph: mm.MatchGraph, interval_s: float, noise_m: float, folder: Path,
           seed: int = 0) -> tuple[gps.GpsPoints, float]:
    """Return the validated GPS points of ``trips`` at ``interval_s`` and the synthesis time."""
    start = time.perf_counter()
    points = synthesize_gps(trips, graph, GpsTraceSpec(interval_s=interval_s, noise_m=noise_m,
                                                                         seed=seed))
    synth_s = time.perf_counter() - start
    path = gps.write_gps_points(folder / f"gps_{interval_s:g}s.parquet", points)
    bounds = gps.network_bounds_lonlat(read_network(graph.net_file).edges["shape_lonlat"])
    return gps.validate_points(gps.read_gps_table(path), bounds), synth_s


def accuracy(twin: Path, folder: Path, sumolib_trips: int, seeds: list[int]) -> dict:
    net_file = twin / "input" / "network.net.xml"
    truth = io.read_trips(twin / "input" / "trips.parquet")
    graph = mm.build_graph(net_file)
    length_m = read_network(net_file).edges["length_m"]
    truth_by_id = truth.set_index("trip_id")
    by_sampling, out = {}, {}
    for interval in (1.0, 5.0, 15.0, 30.0):
        valid, synth_s = gps_of(truth, graph, interval, 10.0, folder)
        table_dir = folder / f"tables_{interval:g}"
        result = mm.match_trips_parallel(valid.points, net_file, mm.MatchSettings(gps_error_m=10.0),
                                         cache_dir=table_dir, workers=2, chunk_trips=500)
        scores = route_scores(result.trips, truth_by_id, length_m)
        row = summarise(scores, len(truth)) | {
            "points": len(valid.points), "rejected_validation": valid.rejected_counts(),
            "rejected_matching": int((result.quality["status"] == "rejected").sum()),
            "points_per_s": round(len(valid.points) / result.match_s), "table_bound_m": result.table_bound_m,
            "table_build_s": round(result.table_build_s, 3)}
        by_sampling[f"{interval:g}"] = row
        print(f"{interval:>4g} s: {row}", flush=True)
        if interval == 5.0:
            out["points_per_s"] = row["points_per_s"]
            out["table_build_s"] = row["table_build_s"]
            out["twin"] = {k: row[k] for k in ("recall", "precision", "exact_route_share", "tt_error_median")} | {
                "sampling_s": 5.0, "noise_m": 10.0, "matcher": "hmm"}
            if sumolib_trips > 0:
                out["comparison_5s"] = side_by_side(valid.points, net_file, graph, truth_by_id, length_m, folder,
                                                    sumolib_trips)
    out["twin"]["by_sampling"] = by_sampling
    out["matchers_5s"] = matchers_by_seed(truth, graph, net_file, length_m, folder, seeds)
    return out


def matchers_by_seed(truth: pd.DataFrame, graph: mm.MatchGraph, net_file: Path, length_m: pd.Series,
                     folder: Path, seeds: list[int]) -> dict:
    """Return hmm and fastmm on the same 5 s fixes of each noise seed, one process each: accuracy, speed, misses."""
    truth_by_id = truth.set_index("trip_id")
    out: dict = {"noise_m": 10.0, "sampling_s": 5.0, "seeds": seeds, "by_seed": {}}
    for seed in seeds:
        valid, _ = gps_of(truth, graph, 5.0, 10.0, folder, seed=seed)
        row = {}
        for matcher in ("fastmm", "hmm"):
            result = mm.match_trips(valid.points, net_file, mm.MatchSettings(matcher=matcher, gps_error_m=10.0),
                                    cache_dir=folder / "tables_seeds", graph=graph)
            scores = route_scores(result.trips, truth_by_id, length_m)
            row[matcher] = summarise(scores, len(truth)) | {
                "points_per_s": round(len(valid.points) / result.match_s),
                "misses": miss_classes(result.trips, truth_by_id, graph)}
            print(f"  seed {seed} {matcher}: {row[matcher]}", flush=True)
        out["by_seed"][str(seed)] = row
    for matcher in ("fastmm", "hmm"):
        rows = [out["by_seed"][str(seed)][matcher] for seed in seeds]
        out[matcher] = {key: round(float(np.median([r[key] for r in rows])), 4)
                        for key in ("recall", "precision", "recall_mean", "precision_mean", "exact_route_share",
                                    "tt_error_median", "points_per_s")}
    out["note"] = "medians over the seeds; fixes/s of one process each, measured one after the other on one machine"
    return out


def speed(truth: pd.DataFrame, graph: mm.MatchGraph, net_file: Path, folder: Path, seeds: list[int],
          reps: int = 3) -> dict:
    """Return the hmm's speed at 5 s: fixes per second of one process, per second of wall and of CPU time.

    CPU time (``time.process_time``) is what a core of its own would give: on a shared
    machine the wall time of one process also counts the time it waited for a core.
    """
    rows = {}
    settings = mm.MatchSettings(gps_error_m=10.0)
    for seed in seeds:
        valid, _ = gps_of(truth, graph, 5.0, 10.0, folder, seed=seed)
        n = len(valid.points)
        mm.match_trips(valid.points.head(1000), net_file, settings, cache_dir=folder / "tables_speed", graph=graph)
        wall, cpu = [], []
        for _ in range(reps):
            c0 = time.process_time()
            result = mm.match_trips(valid.points, net_file, settings, cache_dir=folder / "tables_speed", graph=graph)
            cpu.append(time.process_time() - c0)
            wall.append(result.match_s)
        rows[str(seed)] = {"points": n, "points_per_s": round(n / float(np.median(wall))),
                           "points_per_cpu_s": round(n / float(np.median(cpu)))}
        print(f"  speed, seed {seed}: {rows[str(seed)]}", flush=True)
    keys = ("points_per_s", "points_per_cpu_s")
    return {"by_seed": rows, "reps": reps, "sampling_s": 5.0, "noise_m": 10.0,
            **{k: round(float(np.median([r[k] for r in rows.values()]))) for k in keys},
            "load_average": list(np.round(os.getloadavg(), 1)),
            "note": "one process, median of reps; its CPU time includes the candidates' search and the routes' "
                    "repair and bookkeeping, not the table build. Two workers: week_scale"}


def side_by_side(points: pd.DataFrame, net_file: Path, graph: mm.MatchGraph, truth: pd.DataFrame,
                 length_m: pd.Series, folder: Path, n_trips: int) -> dict:
    """Return fastmm and sumolib's mapTrace on the same first ``n_trips`` trips, one process each."""
    keep = points["trip_id"].isin(points["trip_id"].drop_duplicates().head(n_trips))
    subset = points[keep].reset_index(drop=True)
    out = {"trips": n_trips, "points": len(subset)}
    for matcher in ("fastmm", "sumolib"):
        result = mm.match_trips(subset, net_file, mm.MatchSettings(matcher=matcher, gps_error_m=10.0),
                                cache_dir=folder / "tables_5", graph=graph)
        scores = route_scores(result.trips, truth, length_m)
        out[matcher] = summarise(scores, n_trips) | {"points_per_s": round(len(subset) / result.match_s, 1)}
        print(f"  {matcher}: {out[matcher]}", flush=True)
    out["speed_ratio"] = round(out["fastmm"]["points_per_s"] / out["sumolib"]["points_per_s"], 1)
    return out


def _validate_and_match(path: Path, net_file: Path, folder: Path) -> tuple[mm.MatchResult, float, float]:
    """Return the match of the GPS file on two workers, the validation's and the whole wall time (s)."""
    start = time.perf_counter()
    raw = gps.read_gps_table(path)
    bounds = gps.network_bounds_lonlat(read_network(net_file).edges["shape_lonlat"])
    valid = gps.validate_points(raw, bounds)
    del raw
    validate_s = time.perf_counter() - start
    result = mm.match_trips_parallel(valid.points, net_file, mm.MatchSettings(gps_error_m=10.0),
                                     cache_dir=folder / "tables_week", workers=2, chunk_trips=5000,
                                     progress=lambda m: print(f"  {m}", flush=True))
    return result, validate_s, time.perf_counter() - start


def week_scale(twin: Path, folder: Path, target_points: int) -> dict:
    """Return the wall time and peak RSS of validating and matching >= target_points fixes on two workers."""
    net_file = twin / "input" / "network.net.xml"
    truth = io.read_trips(twin / "input" / "trips.parquet")
    graph = mm.build_graph(net_file)
    base = synthesize_gps(truth, graph, GpsTraceSpec(interval_s=5.0, noise_m=10.0, seed=7))
    copies = int(np.ceil(target_points / len(base)))
    # A city's week: the twin's traces again and again under new trip ids (matching costs per fix).
    frames = [base.assign(trip_id=base["trip_id"] + f"_w{k}") for k in range(copies)]
    points = pd.concat(frames, ignore_index=True)
    del frames, base
    path = gps.write_gps_points(folder / "week.parquet", points)
    n_points = len(points)
    del points
    print(f"week scale: {n_points:,} fixes", flush=True)
    result, validate_s, wall_s = _validate_and_match(path, net_file, folder)
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    worker_mb = result.worker_peak_rss_mb  # measured in the workers themselves
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return {"points": int(n_points), "wall_s": round(wall_s, 1), "validate_s": round(validate_s, 1),
            "match_s": round(result.match_s, 1), "trips_matched": len(result.trips),
            # the parent's peak plus both workers' (an upper bound: they need not peak together)
            "peak_rss_mb": round(self_mb + 2 * worker_mb), "peak_rss_parent_mb": round(self_mb),
            "peak_rss_worker_mb": round(worker_mb),
            "cpu_s": round(sum(u.ru_utime + u.ru_stime for u in usage), 1)}


def _match_in_child(path: str, net_file: str, folder: str, out: str) -> None:
    """Validate and match in a process of its own (as `trajcal match` would); pickle what came out."""
    import pickle

    result, validate_s, wall_s = _validate_and_match(Path(path), Path(net_file), Path(folder))
    cpu = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    with open(out, "wb") as handle:
        pickle.dump({"result": result, "validate_s": validate_s, "wall_s": wall_s,
                     "cpu_s": sum(u.ru_utime + u.ru_stime for u in cpu)}, handle)


def week_scale_city(city: Path, folder: Path, n_days: int) -> dict:
    """Return validating and matching a week of a city's probes on two workers: time, memory, accuracy.

    The probes of the city's first ``n_days`` days (its true routes and exit times) as raw
    GPS at 5 s, σ = 10 m, with the twin's outliers, dropouts and gaps (kept beside the city's
    inputs, so a second run skips the synthesis). Validation and matching run in a fresh
    process; the summed resident memory of it and its workers is sampled every 0.5 s.
    """
    import multiprocessing
    import pickle
    import threading

    from bench_scale_end_to_end import _tree_rss_mb

    net_file = city / "input" / "network.net.xml"
    truth = io.read_trips(city / "input" / "trips.parquet")
    days = sorted(truth["date"].unique())[:n_days]
    truth = truth[truth["date"].isin(days)].reset_index(drop=True)
    graph = mm.build_graph(net_file)
    path = city / f"week_gps_{len(days)}d_5s.parquet"
    synth_s = None
    if not path.exists():
        start = time.perf_counter()
        gps.write_gps_points(path, synthesize_gps(truth, graph, GpsTraceSpec(interval_s=5.0, noise_m=10.0, seed=7)))
        synth_s = round(time.perf_counter() - start, 1)
    n_points = pq.ParquetFile(path).metadata.num_rows
    print(f"week scale: {len(truth):,} probe trips over {len(days)} days, {n_points:,} fixes "
          f"(synthesised in {synth_s} s)", flush=True)
    load_start = os.getloadavg()
    out = folder / "week_result.pkl"
    child = multiprocessing.get_context("spawn").Process(
        target=_match_in_child, args=(str(path), str(net_file), str(folder), str(out)))
    child.start()
    peak = [0.0]

    def sample() -> None:
        while child.is_alive():
            peak[0] = max(peak[0], _tree_rss_mb(child.pid))
            time.sleep(0.5)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    child.join()
    sampler.join()
    if child.exitcode:
        sys.exit(f"the week's matching failed (exit {child.exitcode})")
    with open(out, "rb") as handle:
        done = pickle.load(handle)
    result = done["result"]
    scores = route_scores(result.trips, truth.set_index("trip_id"), read_network(net_file).edges["length_m"])
    return {"points": int(n_points), "trips": len(truth), "days": len(days), "city": str(city),
            "edges": len(graph.edge_ids), "wall_s": round(done["wall_s"], 1),
            "validate_s": round(done["validate_s"], 1), "match_s": round(result.match_s, 1),
            "table_build_s": round(result.table_build_s, 1), "table_bound_m": result.table_bound_m,
            "trips_matched": len(result.trips), "points_per_s": round(n_points / done["wall_s"]),
            "match_points_per_s": round(n_points / result.match_s),
            "peak_rss_mb": round(peak[0]), "peak_rss_worker_mb": round(result.worker_peak_rss_mb),
            "cpu_s": round(done["cpu_s"], 1), "synthesis_s": synth_s,
            "accuracy": summarise(scores, len(truth)), "matcher": "hmm",
            "load_average_at_start": [round(v, 1) for v in load_start],
            "load_average_at_end": [round(v, 1) for v in os.getloadavg()],
            "note": "wall_s: reading, validating and matching in a fresh process on two workers; peak_rss_mb: "
                    "that process and its workers summed, sampled every 0.5 s; peak_rss_worker_mb: the largest "
                    "worker's own VmHWM; cpu_s: the process and its workers"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--twin", type=Path, help="a twin folder (input/trips.parquet with exit times)")
    parser.add_argument("--week", action="store_true", help="also the week-scale run (>= 5M fixes)")
    parser.add_argument("--week-points", type=int, default=5_000_000)
    parser.add_argument("--week-only", action="store_true", help="only the week-scale run (keeps the rest)")
    parser.add_argument("--week-city", type=Path, help="week scale on this city's own probes "
                        "(benchmarks/scale_city.py) instead of the twin's traces tiled")
    parser.add_argument("--week-days", type=int, default=5, help="days of the city's probes (a week: 5)")
    parser.add_argument("--speed-only", action="store_true", help="only the hmm's speed at 5 s (keeps the rest)")
    parser.add_argument("--sumolib-trips", type=int, default=150, help="0: skip (keeps the previous comparison)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="GPS noise seeds at 5 s")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        twin = args.twin
        if twin is None and not (args.week_only and args.week_city):
            from twincity.spec import TwinSpec
            from twincity.twin import build_twin

            twin = folder / "twin"
            build_twin(TwinSpec.small(), twin, workers=2)
        results = json.loads(args.out.read_text()) if args.out.exists() else {}
        if args.speed_only:
            net_file = twin / "input" / "network.net.xml"
            results["speed"] = speed(io.read_trips(twin / "input" / "trips.parquet"), mm.build_graph(net_file),
                                     net_file, folder, args.seeds)
            results["points_per_s"] = results["speed"]["points_per_s"]
        elif not args.week_only:
            results |= accuracy(twin, folder, args.sumolib_trips, args.seeds)
            results["twin"]["source"] = "small twin (TwinSpec.small())"
        if args.week or args.week_only:
            results["week_scale"] = (week_scale_city(args.week_city, folder, args.week_days) if args.week_city
                                     else week_scale(twin, folder, args.week_points))
            print(f"week scale: {results['week_scale']}", flush=True)
        results.setdefault("week_scale", None)
        results.setdefault("end_to_end", None)
        io.write_json(args.out, results)
        print(f"written {args.out}")


if __name__ == "__main__":
    main()
