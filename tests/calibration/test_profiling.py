"""The profile's arithmetic, and a SUMO run's own usage from the kernel."""

from __future__ import annotations

import threading
import time

import pytest

from calibration import profiling
from calibration.simulation import run_simulation


def test_sampler_answers_the_peak_of_a_window_and_the_sample_before_a_short_one():
    sampler = profiling.RssSampler(period_s=0.02).start()
    time.sleep(0.1)
    begin = time.time()
    block = bytearray(200 * profiling.MB)  # resident once written
    block[::4096] = b"x" * len(block[::4096])
    time.sleep(0.1)
    end = time.time()
    del block
    sampler.stop()
    before = sampler.peak_between(sampler._times[0], sampler._times[1])
    assert sampler.peak_between(begin, end) > before + 150
    # a window between two samples still gets the sample just before it
    assert sampler.peak_between(end + 1e-6, end + 2e-6) > 0


def test_summary_adds_runs_up_by_stage_in_order_of_first_start():
    sampler = profiling.RssSampler().start()
    sampler.stop()
    t0 = sampler._times[0]
    sumo = [profiling.ChildUsage("sumo", 2.0, 1.5, 120.0, 0), profiling.ChildUsage("sumo", 3.0, 2.5, 150.0, 0)]
    records = [
        profiling.stage_record("evaluate_theta", "evaluate-plus", "Completed", begin=t0 + 1, end=t0 + 4,
                               origin=t0, sampler=sampler, children=sumo[:1]),
        profiling.stage_record("load_network", "load_network-1", "Cached", begin=t0, end=t0 + 0.5,
                               origin=t0, sampler=sampler),
        profiling.stage_record("evaluate_theta", "evaluate-minus", "Completed", begin=t0 + 1, end=t0 + 5,
                               origin=t0, sampler=sampler, children=sumo[1:]),
    ]
    summary = profiling.profile_summary(records, wall_s=6.0, peak_rss_mb=sampler.peak_mb)
    assert list(summary["stages_s"]) == ["load_network", "evaluate_theta"]
    theta = summary["stages"]["evaluate_theta"]
    assert theta["runs"] == 2 and theta["wall_s"] == pytest.approx(7.0) and theta["wall_s_max"] == pytest.approx(4.0)
    assert theta["sumo_runs"] == 2 and theta["sumo_cpu_s"] == pytest.approx(4.0) and theta["sumo_peak_rss_mb"] == 150.0
    assert summary["stages"]["load_network"]["states"] == {"Cached": 1}
    assert summary["sumo_peak_rss_mb"] == 150.0 and summary["sumo_runs"] == 2
    assert "| evaluate_theta | 2 | 7.0 | 4.0 |" in profiling.profile_table(summary)


def test_a_thread_collects_the_children_it_waited_for_and_not_the_other_threads():
    def usage(n: int) -> profiling.ChildUsage:
        return profiling.ChildUsage("sumo", wall_s=float(n), cpu_s=1.0, peak_rss_mb=50.0, returncode=0)

    collected: dict[str, list] = {}
    barrier = threading.Barrier(2)

    def worker(name: str, n: int) -> None:
        with profiling.children_of_this_thread() as children:
            barrier.wait()  # both listen before either child ends
            profiling.record_child(usage(n))
            barrier.wait()
        collected[name] = children

    threads = [threading.Thread(target=worker, args=(name, n)) for name, n in (("a", 1), ("b", 2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [c.wall_s for c in collected["a"]] == [1.0] and [c.wall_s for c in collected["b"]] == [2.0]
    profiling.record_child(usage(3))  # after the block nothing listens any more
    assert len(collected["a"]) == 1


def test_a_stage_run_elsewhere_has_no_memory_of_this_process():
    record = profiling.stage_record("evaluate_theta", "evaluate-k0-plus0", "Completed", begin=10.0, end=40.0,
                                    origin=0.0, sampler=None)
    assert record.peak_rss_mb == 0.0 and record.wall_s == 30.0 and record.begin_s == 10.0


@pytest.mark.sumo
def test_sumo_runs_side_by_side_each_report_their_own_usage(adlershof_file, route_file_factory):
    from concurrent.futures import ThreadPoolExecutor

    seen: list[profiling.ChildUsage] = []
    stop = profiling.add_child_listener(seen.append)
    try:
        small, large = route_file_factory(50, name="small"), route_file_factory(8000, seed=2, name="large")
        with ThreadPoolExecutor(2) as pool:
            results = list(pool.map(lambda r: run_simulation(adlershof_file, [r], record_routes=False),
                                    [small, large]))
    finally:
        stop()
    assert sorted(u.returncode for u in seen) == [0, 0] and {u.program for u in seen} == {"sumo"}
    ballast = bytearray(600 * profiling.MB)  # this process far bigger than a SUMO run: not what SUMO reports
    ballast[::4096] = b"x" * len(ballast[::4096])
    results.append(run_simulation(adlershof_file, [small], record_routes=False))
    assert profiling.current_rss_mb() > 600 and results[-1].summary["peak_rss_mb"] < 400
    for result in results:
        assert result.summary["peak_rss_mb"] > 20 and result.summary["cpu_time_s"] > 0
    # each run its own figure: the bigger demand costs more CPU (RUSAGE_CHILDREN would sum or max them)
    assert results[1].summary["cpu_time_s"] > results[0].summary["cpu_time_s"]
    assert sorted(u.peak_rss_mb for u in seen[:2]) == sorted(r.summary["peak_rss_mb"] for r in results[:2])


def test_a_spawned_process_peak_memory_is_its_own_not_its_parents(tmp_path):
    """A child started by fork and exec reports its own high-water mark, not the parent's pages it forked from."""
    import multiprocessing

    from calibration.profiling import own_peak_rss_mb

    ballast = bytearray(300 * 2**20)  # 300 MiB resident in the parent when the child forks
    ballast[::4096] = b"x" * len(ballast[::4096])
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        child_mb = pool.apply(own_peak_rss_mb)
    assert own_peak_rss_mb() > 300
    assert child_mb < 250, child_mb
    del ballast
