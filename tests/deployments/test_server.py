"""The deployments on a real Prefect server, set up the way docs/operations.md says.

`make server`, `make pool`, `make workers` and `make deploy` against a server on a free
loopback port with its own PREFECT_HOME: the weekly deployment carries its cron schedule in
the configured time zone, both deployments allow one run at a time (ENQUEUE), and two
calibration runs triggered through the API at once complete on the process workers one
after the other, the second taking its steps from the first one's cache.

The calibration deployment itself runs, on the small twin with one SPSA iteration and a
fixed number of zones (so that no BIC search runs): about 10 s a run.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.sumo

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
TIMEZONE = "America/New_York"  # not the default, to see the setting arrive


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make(target: str, ops: dict, **variables: str) -> str:
    args = [f"{k}={v}" for k, v in {**ops["make"], **variables}.items()]
    # -o: never reinstall the venv from inside a test
    done = subprocess.run(["make", "--no-print-directory", "-o", ".venv/.trajcal-installed", target, *args],
                          cwd=ROOT, env=ops["env"], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, f"make {target} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _kill_groups(prefect_dir: Path) -> None:
    """Kill whatever `make stop` left behind (pids from the pid files)."""
    for pid_file in prefect_dir.glob("*.pid"):
        try:
            os.killpg(int(pid_file.read_text()), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


@pytest.fixture(scope="module")
def ops(tmp_path_factory):
    """A Prefect server, the work pool, two workers and the deployments, torn down after the module."""
    prefect_dir = tmp_path_factory.mktemp("prefect-ops")
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = dict(os.environ)
    env.update({
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_UI_ENABLED": "false",  # faster start; the API is what is tested
        # a queued run retries for its slot after 1 s (default 30 s); workers poll every second
        "PREFECT_SERVER_DEPLOYMENTS_CONCURRENCY_SLOT_WAIT_SECONDS": "1",
        "PREFECT_WORKER_QUERY_SECONDS": "1",
    })
    env.pop("PREFECT_API_URL", None)
    context = {"env": env, "api": api, "dir": prefect_dir,
               "make": {"BIN": str(BIN), "PREFECT_PORT": str(port), "PREFECT_DIR": str(prefect_dir)}}
    try:
        _make("server", context)
        yield context
    finally:
        subprocess.run(["make", "--no-print-directory", "stop", f"PREFECT_DIR={prefect_dir}"], cwd=ROOT,
                       env=env, capture_output=True, timeout=60)
        _kill_groups(prefect_dir)


@pytest.fixture(scope="module")
def deployed(ops, small_twin):
    _make("pool", ops)
    _make("deploy", ops, TRAJCAL_CITY="twin-small", TRAJCAL_CITY_DIR=str(small_twin), TRAJCAL_TIMEZONE=TIMEZONE)
    _make("workers", ops)
    return ops


@pytest.fixture()
def client(deployed):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: deployed["api"]}):
        yield


def test_server_answers_on_loopback(ops):
    import urllib.request

    with urllib.request.urlopen(ops["api"] + "/health", timeout=5) as answer:
        assert answer.status == 200


def test_deployments_carry_pool_schedule_timezone_and_one_run_at_a_time(client, small_twin):
    from prefect import get_client
    from prefect.client.schemas.objects import ConcurrencyLimitStrategy

    with get_client(sync_client=True) as api:
        calibrate = api.read_deployment_by_name("trajcal-calibrate/trajcal-calibrate")
        weekly = api.read_deployment_by_name("trajcal-weekly/trajcal-weekly")
        for deployment in (calibrate, weekly):
            assert deployment.work_pool_name == "trajcal-pool"
            assert deployment.global_concurrency_limit.limit == 1
            assert deployment.concurrency_options.collision_strategy == ConcurrencyLimitStrategy.ENQUEUE
            # runs start in the repository, where the entrypoints resolve
            assert deployment.pull_steps == [
                {"prefect.deployments.steps.set_working_directory": {"directory": str(ROOT)}}]
        assert not calibrate.schedules
        (schedule,) = weekly.schedules
        assert schedule.active
        assert schedule.schedule.cron == "0 3 * * 1"
        assert schedule.schedule.timezone == TIMEZONE
        # the flow parameter is the configuration model: the UI renders it as a form
        assert "RunConfig" in calibrate.parameter_openapi_schema["definitions"]
        assert "WeeklyConfig" in weekly.parameter_openapi_schema["definitions"]
        assert calibrate.parameters["config"]["trips"] == str(small_twin / "input" / "trips.parquet")
        assert weekly.parameters["config"]["timezone"] == TIMEZONE
        assert weekly.parameters["config"]["partitions_dir"] == str(small_twin / "input" / "partitions")
        pool = api.read_work_pool("trajcal-pool")
        assert pool.type == "process"


def _config(small_twin: Path, out: Path) -> dict:
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    return {
        "trips": str(small_twin / "input" / "trips.parquet"), "counts": str(small_twin / "input" / "counts.parquet"),
        "network": str(small_twin / "input" / "network.net.xml"), "output_dir": str(out / "run"),
        "result_storage": str(out / "cache"), "city": "twin-small",
        "penetration_rate": spec["penetration_rate"], "seed": spec["seed"],
        "supply": {"max_iter": 1}, "zoning": {"n_zones": 8},
    }


def test_two_runs_triggered_through_the_api_complete_on_workers_one_at_a_time(client, deployed, small_twin, tmp_path):
    from prefect import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId, FlowRunFilterParentFlowRunId
    from prefect.deployments import run_deployment

    config = _config(small_twin, tmp_path)
    runs = [run_deployment("trajcal-calibrate/trajcal-calibrate", parameters={"config": config}, timeout=0)
            for _ in range(2)]
    seen: dict[str, set[str]] = {str(r.id): set() for r in runs}
    deadline = time.monotonic() + 240
    with get_client(sync_client=True) as api:
        while time.monotonic() < deadline:
            flow_runs = [api.read_flow_run(r.id) for r in runs]
            for fr in flow_runs:
                seen[str(fr.id)].add(fr.state.name)
            if all(fr.state.is_final() for fr in flow_runs):
                break
            time.sleep(0.5)
        else:
            pytest.fail(f"runs did not finish in 240 s: {seen}")
        assert [fr.state.name for fr in flow_runs] == ["Completed", "Completed"], seen
        first, second = sorted(flow_runs, key=lambda fr: fr.start_time)
        # one run of the city at a time: the second waited for the first one's slot
        assert first.end_time <= second.start_time, (first.end_time, second.start_time)
        assert "AwaitingConcurrencySlot" in seen[str(second.id)], seen
        assert all(fr.work_pool_name == "trajcal-pool" for fr in flow_runs)

        def task_states(flow_run_id) -> dict[str, str]:
            """Task run name → state, over the run and its subflows (the supply flow nests two deep)."""
            ids, frontier = [flow_run_id], [flow_run_id]
            while frontier:
                children = api.read_flow_runs(flow_run_filter=FlowRunFilter(
                    parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
                frontier = [c.id for c in children]
                ids += frontier
            tasks = api.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)))
            return {t.name: t.state.name for t in tasks if t.state}

        again = task_states(second.id)
    assert again["evaluate-k0-plus0"] == "Cached" and again["evaluate-k0-minus0"] == "Cached", again
    assert any(name.startswith("fit_zones") and state == "Cached" for name, state in again.items()), again
    run = tmp_path / "run"
    assert (run / "manifest.json").exists()
    assert json.loads((run / "supply" / "calibrated_parameters.json").read_text())["iterations"] == 1
