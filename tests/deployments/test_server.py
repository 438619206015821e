"""The deployments on a real Prefect server, set up the way docs/operations.md says.

`make server`, `make pool`, `make workers` and `make deploy` against a server on a free
loopback port with its own PREFECT_HOME, torn down with `make stop`. The weekly deployment
carries its cron schedule in the configured time zone; both allow one run at a time
(ENQUEUE); the form refuses a misspelt key; two calibration runs triggered through the API
at once complete on the process workers one after the other, the second from the first
one's cache; a failed run retried as the UI's Retry button does reuses every finished step.

The calibration deployment itself runs, on the small twin with one SPSA iteration and a
fixed number of zones (so that no BIC search runs): about 10 s a run on an idle machine.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from zoneinfo import ZoneInfo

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
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId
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
        # the scheduler has laid out the coming weekly runs: Mondays, 03:00 in the city
        # (the scheduler service lays them out on its own loop: wait for it, on a busy machine too)
        deadline = time.monotonic() + 90
        while not (upcoming := api.read_flow_runs(
                deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[weekly.id])))):
            assert time.monotonic() < deadline, "the scheduler laid out no weekly run in 90 s"
            time.sleep(1)
        for flow_run in upcoming:
            local = flow_run.expected_start_time.astimezone(ZoneInfo(TIMEZONE))
            assert (local.weekday(), local.hour, local.minute) == (0, 3, 0), local


def _config(small_twin: Path, out: Path) -> dict:
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    return {
        "trips": str(small_twin / "input" / "trips.parquet"), "counts": str(small_twin / "input" / "counts.parquet"),
        "network": str(small_twin / "input" / "network.net.xml"), "output_dir": str(out / "run"),
        "result_storage": str(out / "cache"), "city": "twin-small",
        "penetration_rate": spec["penetration_rate"], "seed": spec["seed"],
        "supply": {"max_iter": 1, "screening": {"enabled": False}}, "zoning": {"n_zones": 8},
    }


def test_the_form_refuses_a_misspelt_key_before_a_run_exists(client, small_twin, tmp_path):
    from prefect.deployments import run_deployment

    config = _config(small_twin, tmp_path) | {"supply": {"max_iters": 1}}
    with pytest.raises(Exception, match="(?i)validation"):
        run_deployment("trajcal-calibrate/trajcal-calibrate", parameters={"config": config}, timeout=0)


def _wait(api, flow_run_ids, timeout_s: float = 240) -> tuple[list, dict[str, set[str]]]:
    """Poll until every flow run is final; return them and the state names each went through."""
    seen: dict[str, set[str]] = {str(i): set() for i in flow_run_ids}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        flow_runs = [api.read_flow_run(i) for i in flow_run_ids]
        for fr in flow_runs:
            seen[str(fr.id)].add(fr.state.name)
        if all(fr.state.is_final() for fr in flow_runs):
            return flow_runs, seen
        time.sleep(0.5)
    pytest.fail(f"flow runs did not finish in {timeout_s:.0f} s: {seen}")


def _task_states(api, flow_run_id, *, created_after=None) -> dict[str, str]:
    """Return task run name → state over a flow run and its subflows (the supply flow nests two deep)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId, FlowRunFilterParentFlowRunId

    ids, frontier = [flow_run_id], [flow_run_id]
    while frontier:
        children = api.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
        frontier = [c.id for c in children if created_after is None or c.created > created_after]
        ids += frontier
    tasks = api.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)))
    # task names without Prefect's random suffix, so that two runs' states can be compared
    return {re.sub(r"-[0-9a-f]{3}$", "", t.name): t.state.name for t in tasks
            if t.state and (created_after is None or t.created > created_after)}


def test_two_runs_triggered_through_the_api_complete_on_workers_one_at_a_time(client, small_twin, tmp_path):
    from prefect import get_client
    from prefect.deployments import run_deployment

    config = _config(small_twin, tmp_path)
    runs = [run_deployment("trajcal-calibrate/trajcal-calibrate", parameters={"config": config}, timeout=0)
            for _ in range(2)]
    with get_client(sync_client=True) as api:
        flow_runs, seen = _wait(api, [r.id for r in runs])
        assert [fr.state.name for fr in flow_runs] == ["Completed", "Completed"], seen
        first, second = sorted(flow_runs, key=lambda fr: fr.start_time)
        # one run of the city at a time: the second waited for the first one's slot
        assert first.end_time <= second.start_time, (first.end_time, second.start_time)
        assert "AwaitingConcurrencySlot" in seen[str(second.id)], seen
        assert all(fr.work_pool_name == "trajcal-pool" for fr in flow_runs)
        again = _task_states(api, second.id)
    assert again["evaluate-k0-plus0"] == "Cached" and again["evaluate-k0-minus0"] == "Cached", again
    assert any(name.startswith("fit_zones") and state == "Cached" for name, state in again.items()), again
    run = tmp_path / "run"
    assert (run / "manifest.json").exists()
    assert json.loads((run / "supply" / "calibrated_parameters.json").read_text())["iterations"] == 1


def test_a_failed_run_retried_as_the_ui_does_takes_its_finished_steps_from_the_cache(client, small_twin, tmp_path, uncached_tasks):
    from prefect import get_client
    from prefect.client.schemas.objects import State, StateType
    from prefect.deployments import run_deployment

    # the last writer fails: a folder stands where the SPSA history goes
    blocker = tmp_path / "run" / "supply" / "spsa_history.parquet"
    blocker.mkdir(parents=True)
    run = run_deployment("trajcal-calibrate/trajcal-calibrate",
                         parameters={"config": _config(small_twin, tmp_path)}, timeout=0)
    with get_client(sync_client=True) as api:
        (failed,), _ = _wait(api, [run.id])
        assert failed.state.name == "Failed", failed.state
        blocker.rmdir()
        retried_at = api.read_flow_run(run.id).updated
        finished_before = {n for n, s in _task_states(api, run.id).items() if s in ("Completed", "Cached")}
        # what the UI's Retry button sends
        api.set_flow_run_state(run.id, State(type=StateType.SCHEDULED, name="AwaitingRetry",
                                             message="Retry from the UI"), force=False)
        (done,), _ = _wait(api, [run.id])
        assert done.state.name == "Completed", done.state
        assert done.run_count == 2
        retry = _task_states(api, run.id, created_after=retried_at)
    # every cacheable step that had finished before the failure comes from the cache
    uncached = uncached_tasks
    # (a subflow shows as a task run named after its flow; flows are not cached, their tasks are)
    computed = {n: s for n, s in retry.items() if n in finished_before and s != "Cached"
                and n not in uncached and not n.startswith("trajcal-")}
    assert not computed, computed
    assert retry["evaluate-k0-plus0"] == "Cached" and retry["evaluate-k0-minus0"] == "Cached", retry
    assert (tmp_path / "run" / "supply" / "spsa_history.parquet").is_file()


def test_a_weekly_run_on_a_worker_calibrates_its_week_and_makes_it_current(client, small_twin, tmp_path):
    from prefect.deployments import run_deployment

    from calibration import io, weekly

    weekly.write_partitions(io.read_trips(small_twin / "input" / "trips.parquet"), tmp_path / "partitions")
    base = _config(small_twin, tmp_path)
    config = {
        "city": "twin-small", "timezone": TIMEZONE, "partitions_dir": str(tmp_path / "partitions"),
        "counts": base["counts"], "network": base["network"], "root_dir": str(tmp_path / "weeks"),
        "week": "2024-W10", "weeks": 1, "weekdays": ["mon", "tue"],
        **{k: base[k] for k in ("penetration_rate", "seed", "supply", "zoning")},
    }
    flow_run = run_deployment("trajcal-weekly/trajcal-weekly", parameters={"config": config}, timeout=240)
    assert flow_run.state.name == "Completed", flow_run.state
    assert flow_run.name == "weekly-twin-small"
    city = tmp_path / "weeks" / "twin-small"
    assert json.loads((city / "current.json").read_text())["week"] == "2024-W10"
    assert (city / "2024-W10" / "changes.md").exists()
