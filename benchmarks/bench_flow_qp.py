"""Time the flow QP on a random Birmingham-sized instance: lifted vs naive formulation.

The instance has the paper's dimensions (3,540 OD pairs, 15,000 paths, about
3,000 links, paths of 10-30 links) on a grid network. Its data are drawn the
way the real ones arise: full-scale OD demand, route shares, probe trips at a
7.5% penetration over 20 weekdays (G, x̃ and the OD prior come from the probe
sample), 12 counted links, and capacities set so that about 3% of the links
are over capacity under the up-sampled probe demand.

Run::

    .venv/bin/python benchmarks/bench_flow_qp.py [--runs 3] [--naive-timeout 180]

It prints one JSON dict. The naive formulation runs in a child process that
is killed after ``--naive-timeout`` seconds; its time is then a lower bound
(``qp_naive_timed_out``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.assignment import IntervalSystem  # noqa: E402
from calibration.flow_estimation import estimate_flows  # noqa: E402

_HOUR_S = 3600.0


def random_system(
    *,
    n_od: int = 3540,
    n_paths: int = 15000,
    grid_size: int = 28,
    min_links: int = 10,
    max_links: int = 30,
    total_trips: float = 42000.0,
    penetration_rate: float = 0.075,
    n_days: int = 20,
    n_counted: int = 12,
    over_capacity_share: float = 0.03,
    random_state: int = 0,
) -> IntervalSystem:
    """Return a random AM-peak (07:00-10:00) IntervalSystem of the given size.

    Links are the directed edges of a ``grid_size × grid_size`` grid
    (2·2·n·(n−1) links, 3,024 for n = 28); OD pairs join nodes 10-30 links
    apart, and their paths are distinct monotone lattice paths, alternatives
    made by reshuffling a stretch of the first so they share most links.
    """
    rng = np.random.default_rng(random_state)
    n = grid_size

    def link_id(a: tuple[int, int], b: tuple[int, int]) -> int:
        # Horizontal links first, then vertical; two directions each.
        (r0, c0), (r1, c1) = a, b
        if r0 == r1:
            base = 2 * (r0 * (n - 1) + min(c0, c1))
            return base + (c1 < c0)
        base = 2 * n * (n - 1) + 2 * (c0 * (n - 1) + min(r0, r1))
        return base + (r1 < r0)

    n_links_grid = 4 * n * (n - 1)

    ods: list[tuple[tuple[int, int], tuple[int, int]]] = []
    seen: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    while len(ods) < n_od:
        a = (int(rng.integers(n)), int(rng.integers(n)))
        b = (int(rng.integers(n)), int(rng.integers(n)))
        dr, dc = abs(a[0] - b[0]), abs(a[1] - b[1])
        if dr < 2 or dc < 2 or not (min_links <= dr + dc <= max_links) or (a, b) in seen:
            continue
        seen.add((a, b))
        ods.append((a, b))

    # At least one path per OD pair, the rest spread with random propensities.
    extra = rng.multinomial(n_paths - n_od, rng.dirichlet(np.full(n_od, 2.0)))
    per_od = np.minimum(1 + extra, 12)
    while per_od.sum() < n_paths:
        i = int(rng.integers(n_od))
        per_od[i] += per_od[i] < 12

    def walk(a: tuple[int, int], b: tuple[int, int], moves: np.ndarray) -> list[int]:
        step_r = 1 if a[0] <= b[0] else -1
        step_c = 1 if a[1] <= b[1] else -1
        node, links = a, []
        for vertical in moves:
            nxt = (node[0] + step_r, node[1]) if vertical else (node[0], node[1] + step_c)
            links.append(link_id(node, nxt))
            node = nxt
        return links

    rows, cols, path_od = [], [], []
    for i, ((a, b), k) in enumerate(zip(ods, per_od, strict=True)):
        dr, dc = abs(a[0] - b[0]), abs(a[1] - b[1])
        base = rng.permutation(np.r_[np.ones(dr, bool), np.zeros(dc, bool)])
        variants = {base.tobytes(): base}
        tries = 0
        while len(variants) < k and tries < 200:
            tries += 1
            moves = base.copy()
            width = int(rng.integers(4, min(12, len(moves)) + 1))
            start = int(rng.integers(0, len(moves) - width + 1))
            moves[start : start + width] = rng.permutation(moves[start : start + width])
            variants.setdefault(moves.tobytes(), moves)
        for moves in variants.values():
            j = len(path_od)
            links = walk(a, b, moves)
            rows.extend(links)
            cols.extend([j] * len(links))
            path_od.append(i)
    path_od = np.asarray(path_od)
    m = len(path_od)
    omega_full = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_links_grid, m))
    used = np.flatnonzero(omega_full.getnnz(axis=1) > 0)
    omega = omega_full[used]
    phi = sp.csr_matrix((np.ones(m), (path_od, np.arange(m))), shape=(n_od, m))

    # Full-scale truth, then the probe sample the estimator sees.
    demand = rng.lognormal(0.0, 1.2, n_od)
    demand *= total_trips / demand.sum()
    true_share = np.concatenate([rng.dirichlet(np.ones(k)) for k in np.bincount(path_od, minlength=n_od)])
    order = np.argsort(path_od, kind="stable")
    share = np.empty(m)
    share[order] = true_share
    true_path = demand[path_od] * share
    probes = rng.poisson(true_path * penetration_rate * n_days).astype(float)
    probes_od = phi @ probes
    seen_od = probes_od > 0
    # OD pairs without a probe in the interval fall back to (here: the true) all-day shares.
    g_values = np.where(seen_od[path_od], probes / np.where(seen_od, probes_od, 1.0)[path_od], share)
    assignment = sp.csr_matrix((g_values, (np.arange(m), path_od)), shape=(m, n_od))
    assignment.eliminate_zeros()
    upscale = 1.0 / (n_days * penetration_rate)
    od_prior = probes_od * upscale

    true_link = omega @ true_path
    prior_link = omega @ (assignment @ od_prior)
    counted = rng.choice(np.argsort(true_link)[-len(true_link) // 10 :], n_counted, replace=False)
    link_count = np.zeros(len(used))
    link_weight = np.zeros(len(used))
    link_count[counted] = true_link[counted] * (1.0 + 0.05 * rng.standard_normal(n_counted))
    link_weight[counted] = 1.0
    # Volume/capacity ratios drawn so that `over_capacity_share` of the links exceed 1.
    ratio = rng.beta(2.0, 5.0, len(used))
    ratio *= 1.0 / np.quantile(ratio, 1.0 - over_capacity_share)
    duration_h = 3.0
    # Links the prior leaves (nearly) empty keep a quarter-lane capacity.
    capacity = np.where(prior_link >= 1.0, prior_link / np.maximum(ratio, 1e-3), 0.25 * 1800.0 * duration_h)

    return IntervalSystem(
        interval=1,
        begin_s=7 * _HOUR_S,
        end_s=10 * _HOUR_S,
        od_ids=np.arange(n_od),
        path_ids=np.arange(m),
        edge_ids=np.array([f"e{e}" for e in used], dtype=object),
        od_path_incidence=phi,
        link_path_incidence=omega,
        assignment_matrix=assignment,
        total_trips=float(od_prior.sum()),
        od_prior=od_prior,
        link_count=link_count,
        link_weight=link_weight,
        od_upper=3.0 * np.maximum(probes_od, 1.0) * upscale,
        path_upper=np.full(m, np.inf),
        link_capacity=capacity,
        penetration_rate=penetration_rate,
        n_days=n_days,
    )


def time_qp(system: IntervalSystem, runs: int, **options: object) -> dict:
    """Return wall and OSQP times (median of runs) and the last estimate's figures."""
    wall, osqp_s = [], []
    for _ in range(runs):
        start = time.perf_counter()
        estimate = estimate_flows(system, **options)
        wall.append(time.perf_counter() - start)
        osqp_s.append(estimate.solve_time_s)
    return {
        "wall_median_s": statistics.median(wall),
        "osqp_median_s": statistics.median(osqp_s),
        "runs_s": wall,
        "objective": estimate.objective.value,
        "status": estimate.status,
        "iterations": estimate.iterations,
        "rounds": estimate.rounds,
        "capacity_rows": estimate.capacity_rows_added,
    }


def _naive_child(queue: mp.Queue, size: dict, runs: int) -> None:
    system = random_system(**size)
    queue.put(time_qp(system, runs, formulation="naive"))


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark and print its JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per formulation (median is reported)")
    parser.add_argument(
        "--naive-timeout", type=float, default=180.0, help="seconds before the naive run is killed"
    )
    parser.add_argument("--n-od", type=int, default=3540)
    parser.add_argument("--n-paths", type=int, default=15000)
    parser.add_argument("--grid-size", type=int, default=28)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)

    size = {
        "n_od": args.n_od,
        "n_paths": args.n_paths,
        "grid_size": args.grid_size,
        "random_state": args.seed,
    }
    start = time.perf_counter()
    system = random_system(**size)
    build_s = time.perf_counter() - start

    lifted = time_qp(system, args.runs)
    lifted_all = time_qp(system, args.runs, capacity_rows="all")

    queue: mp.Queue = mp.get_context("fork").Queue()
    child = mp.get_context("fork").Process(target=_naive_child, args=(queue, size, args.runs))
    start = time.perf_counter()
    child.start()
    child.join(args.naive_timeout)
    timed_out = child.is_alive()
    if timed_out:
        child.terminate()
        child.join()
        naive = {"wall_median_s": time.perf_counter() - start}
    else:
        naive = queue.get(timeout=10)

    prior_link = system.link_path_incidence @ (system.assignment_matrix @ system.od_prior)
    summary = {
        "qp_median_s": lifted["wall_median_s"],
        "qp_naive_median_s": naive["wall_median_s"],
        "qp_naive_timed_out": timed_out,
        "qp_lifted_all_capacity_rows_median_s": lifted_all["wall_median_s"],
        "osqp_median_s": lifted["osqp_median_s"],
        "osqp_naive_median_s": naive.get("osqp_median_s"),
        "osqp_lifted_all_capacity_rows_median_s": lifted_all["osqp_median_s"],
        "paths": len(system.path_ids),
        "od_pairs": len(system.od_ids),
        "edges": len(system.edge_ids),
        "counted_links": int(system.counted.sum()),
        "links_over_capacity_at_start": int((prior_link > system.link_capacity).sum()),
        "lifted": lifted,
        "lifted_all_capacity_rows": lifted_all,
        "naive": naive,
        "instance_build_s": build_s,
        "runs": args.runs,
        "naive_timeout_s": args.naive_timeout,
    }
    text = json.dumps(summary, indent=2)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
    return summary


if __name__ == "__main__":
    main()
