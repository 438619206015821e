"""The deployments on a real Prefect server, set up the way docs/operations.md says.

`make server`, `make pool`, `make workers` and `make deploy` against a server on a free
loopback port with its own PREFECT_HOME, torn down with `make stop`. The deployments are
registered from a city's configuration file and open with its values; a run changes one
setting with `overrides` and keeps the rest. The weekly deployment carries its cron schedule
in the configured time zone; both allow one run at a time (ENQUEUE); the form refuses a
misspelt key; two calibration runs triggered at once complete on the process workers one
after the other, the second from the first one's cache, each run's page holding its stages,
its SPSA evaluations and its artifacts; a failed run retried as the UI's Retry button does
reuses every finished step; a run whose process is killed mid-SPSA ends Crashed, and its
retry completes leaving nothing "Running"; `make stop` in the middle of a run ends every
process of the run and leaves it Cancelled.

The calibration deployment itself runs, on the small twin with one SPSA iteration, one
gain estimate, no verification runs and a fixed number of zones (so that no BIC search
runs): a run from the cache takes about 10 s on an idle machine.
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
import yaml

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
                          cwd=ROOT, env=ops["env"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"make {target} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _city(small_twin: Path, city_dir: Path) -> Path:
    """Write a city's configuration file: the small twin's inputs, outputs beside the file."""
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    city_dir.mkdir(parents=True, exist_ok=True)
    config = {
        "trips": str(small_twin / "input" / "trips.parquet"), "counts": str(small_twin / "input" / "counts.parquet"),
        "network": str(small_twin / "input" / "network.net.xml"), "output_dir": "run", "result_storage": "cache",
        "city": "twin-small", "penetration_rate": spec["penetration_rate"], "seed": spec["seed"],
        "supply": {"max_iter": 1, "gain_replications": 1, "replications": 1, "verify_replications": 0,
                   "screening": {"enabled": False}},
        "zoning": {"n_zones": 8},
    }
    assert config["penetration_rate"] != 0.075  # not trajcal's default, to see the city's value arrive
    (city_dir / "config.yaml").write_text(yaml.safe_dump(config))
    return city_dir / "config.yaml"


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
        subprocess.run(["make", "--no-print-directory", "stop", f"PREFECT_DIR={prefect_dir}", f"PREFECT_PORT={port}"],
                       cwd=ROOT, env=env, capture_output=True, timeout=120)
        _kill_groups(prefect_dir)


@pytest.fixture(scope="module")
def deployed(ops, small_twin, tmp_path_factory):
    city_file = _city(small_twin, tmp_path_factory.mktemp("city"))
    _make("pool", ops)
    _make("deploy", ops, TRAJCAL_CONFIG=str(city_file), TRAJCAL_TIMEZONE=TIMEZONE, TRAJCAL_WEEKS="2")
    _make("workers", ops)
    return ops | {"city_file": city_file}


@pytest.fixture()
def client(deployed):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings({PREFECT_API_URL: deployed["api"]}):
        yield


def test_server_answers_on_loopback(ops):
    import urllib.request

    with urllib.request.urlopen(ops["api"] + "/health", timeout=5) as answer:
        assert answer.status == 200


def test_deployments_carry_pool_schedule_timezone_and_one_run_at_a_time(client, deployed):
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
            assert deployment.tags[0] == "twin-small"  # the city's name, from its file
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


def test_a_deployment_from_a_city_file_opens_with_the_citys_values(client, deployed, small_twin):
    from prefect import get_client

    city_file = deployed["city_file"]
    city = yaml.safe_load(city_file.read_text())
    with get_client(sync_client=True) as api:
        calibrate = api.read_deployment_by_name("trajcal-calibrate/trajcal-calibrate").parameters["config"]
        weekly = api.read_deployment_by_name("trajcal-weekly/trajcal-weekly").parameters["config"]
    # the form's defaults are the file's values, its relative paths made absolute against its folder
    assert calibrate["penetration_rate"] == city["penetration_rate"] != 0.075
    assert calibrate["seed"] == city["seed"]
    assert calibrate["supply"] == city["supply"] and calibrate["zoning"] == city["zoning"]
    assert calibrate["trips"] == str(small_twin / "input" / "trips.parquet")
    assert calibrate["output_dir"] == str(city_file.parent / "run")
    assert calibrate["result_storage"] == str(city_file.parent / "cache")
    # the weekly run: the same method settings and files, its weeks from `make deploy`
    assert weekly["penetration_rate"] == city["penetration_rate"] and weekly["supply"] == city["supply"]
    assert weekly["city"] == "twin-small" and weekly["timezone"] == TIMEZONE and weekly["weeks"] == 2
    assert weekly["partitions_dir"] == str(small_twin / "input" / "partitions")
    assert weekly["root_dir"] == str(city_file.parent / "weeks")
    assert weekly["result_storage"] == calibrate["result_storage"]


def test_the_form_refuses_a_misspelt_key_before_a_run_exists(client, deployed, tmp_path):
    from prefect.deployments import run_deployment

    config = yaml.safe_load(deployed["city_file"].read_text()) | {"supply": {"max_iters": 1}}
    with pytest.raises(Exception, match="(?i)validation"):
        run_deployment("trajcal-calibrate/trajcal-calibrate", parameters={"config": config}, timeout=0)


def _wait(api, flow_run_ids, timeout_s: float = 600) -> tuple[list, dict[str, set[str]]]:
    """Poll until every flow run is final; return them and the state names each went through."""
    seen: dict[str, set[str]] = {str(i): set() for i in flow_run_ids}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        flow_runs = [api.read_flow_run(i) for i in flow_run_ids]
        for fr in flow_runs:
            seen[str(fr.id)].add(fr.state.name)
        if all(fr.state.is_final() for fr in flow_runs):
            # A state held for less than a poll (a slot freed at once) is in the run's history only.
            for fr in flow_runs:
                seen[str(fr.id)].update(state.name for state in api.read_flow_run_states(fr.id))
            return flow_runs, seen
        time.sleep(0.5)
    pytest.fail(f"flow runs did not finish in {timeout_s:.0f} s: {seen}")


def _task_runs(api, flow_run_id, *, attempt=None) -> list:
    """Return the task runs of a flow run and of any subflows under it (of its ``attempt``-th run only, if given)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId, FlowRunFilterParentFlowRunId

    ids, frontier = [flow_run_id], [flow_run_id]
    while frontier:
        children = api.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
        frontier = [c.id for c in children]
        ids += frontier
    found, page = [], None
    while page is None or len(page) == 200:  # the API's largest page
        page = api.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)), limit=200,
                                  offset=len(found))
        found += page
    # Which attempt a task run belongs to is recorded with it: the server's clock, which
    # stamps a task run when its first event arrives (late under load), cannot tell.
    return [t for t in found if t.state and (attempt is None or t.flow_run_run_count == attempt)]


def _states_by_name(task_runs) -> dict[str, str]:
    # task names without Prefect's random suffix, so that two runs' states can be compared
    return {re.sub(r"-[0-9a-f]{3}$", "", t.name): t.state.name for t in task_runs}


def _task_states(api, flow_run_id, *, attempt=None) -> dict[str, str]:
    """Return task run name → state over a flow run and its subflows."""
    return _states_by_name(_task_runs(api, flow_run_id, attempt=attempt))


def _settled_task_states(api, flow_run_id, *, attempt=None, timeout_s: float = 60) -> dict[str, str]:
    """Return `_task_states` once every task run is final and two reads a second apart agree.

    Task runs reach the server as events, a moment after the flow run's own state.
    """
    deadline, last = time.monotonic() + timeout_s, None
    while True:
        task_runs = _task_runs(api, flow_run_id, attempt=attempt)
        states = {t.id: t.state.name for t in task_runs}
        settled = states == last and all(t.state.is_final() for t in task_runs)
        if settled or time.monotonic() > deadline:
            return _states_by_name(task_runs)
        last = states
        time.sleep(1)


def _writer_reasons(api, flow_run_id) -> list[str]:
    """Return the run log's lines that say why a writer wrote again (`tasks.writing`)."""
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

    logs = api.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[flow_run_id])), limit=200)
    return [log.message for log in logs if "writes its outputs:" in log.message]


def _run(ops: dict, parameters: dict) -> str:
    """Start a calibration run from the command line, as docs/operations.md shows; return its id."""
    args = [arg for key, value in parameters.items() for arg in ("--param", f"{key}={json.dumps(value)}")]
    done = subprocess.run([str(BIN / "prefect"), "deployment", "run", "trajcal-calibrate/trajcal-calibrate", *args],
                          env=ops["env"] | {"PREFECT_API_URL": ops["api"], "PREFECT_HOME": str(ops["dir"])},
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    return re.search(r"UUID: ([0-9a-f-]{36})", done.stdout).group(1)


def test_two_runs_with_a_one_key_override_complete_on_workers_one_at_a_time(client, deployed, tmp_path):
    from prefect import get_client
    from prefect.client.schemas.filters import (
        ArtifactFilter,
        ArtifactFilterFlowRunId,
        FlowRunFilter,
        FlowRunFilterParentFlowRunId,
    )
    from prefect.deployments import run_deployment

    # one setting changed, from the command line and through the API; everything else is the city's
    overrides = {"output_dir": str(tmp_path / "run")}
    run_ids = [_run(deployed, {"overrides": overrides}),
               run_deployment("trajcal-calibrate/trajcal-calibrate", parameters={"overrides": overrides}, timeout=0).id]
    with get_client(sync_client=True) as api:
        flow_runs, seen = _wait(api, run_ids)
        assert [fr.state.name for fr in flow_runs] == ["Completed", "Completed"], seen
        first, second = sorted(flow_runs, key=lambda fr: fr.start_time)
        # one run of the city at a time: the second waited for the first one's slot
        assert first.end_time <= second.start_time, (first.end_time, second.start_time)
        assert "AwaitingConcurrencySlot" in seen[str(second.id)], seen
        assert all(fr.work_pool_name == "trajcal-pool" for fr in flow_runs)
        # Task runs reach the server as events, a moment after the run ends: the one that just finished may lag.
        deadline = time.monotonic() + 60
        while not {"evaluate-k0-plus0", "evaluate-k0-minus0"} <= set(again := _task_states(api, second.id)):
            if time.monotonic() > deadline:
                break
            time.sleep(1)
        # the run page a user lands on is the run: its stages, SPSA's evaluations, its artifacts
        assert not api.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[first.id])))
        page = _task_states(api, first.id)
        for stage in ("start_run", "fit_zones", "estimate-flows-interval-1", "evaluate-k0-plus0",
                      "simulate-Calibrated", "write_report_task", "publish_artifacts", "finish_run"):
            assert stage in page, sorted(page)
        artifacts = {a.key for a in api.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[first.id])))}
        assert {"spsa-progress", "scenario-comparison", "calibration-summary"} <= artifacts, artifacts
    assert again["evaluate-k0-plus0"] == "Cached" and again["evaluate-k0-minus0"] == "Cached", again
    assert any(name.startswith("fit_zones") and state == "Cached" for name, state in again.items()), again
    run = tmp_path / "run"
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    city = yaml.safe_load(deployed["city_file"].read_text())
    assert recorded["output_dir"] == str(run)
    assert recorded["penetration_rate"] == city["penetration_rate"] and recorded["supply"]["max_iter"] == 1
    assert (run / "manifest.json").exists()
    assert json.loads((run / "supply" / "calibrated_parameters.json").read_text())["iterations"] == 1


def _retry(api, flow_run_id) -> None:
    """Do what the UI's Retry button does."""
    from prefect.client.schemas.objects import State, StateType

    api.set_flow_run_state(flow_run_id, State(type=StateType.SCHEDULED, name="AwaitingRetry",
                                              message="Retry from the UI"), force=False)


def test_a_failed_run_retried_as_the_ui_does_takes_its_finished_steps_from_the_cache(
        client, deployed, tmp_path, uncached_tasks):
    from prefect import get_client
    from prefect.deployments import run_deployment

    # the last writer fails: a folder stands where the SPSA history goes
    blocker = tmp_path / "run" / "supply" / "spsa_history.parquet"
    blocker.mkdir(parents=True)
    run = run_deployment("trajcal-calibrate/trajcal-calibrate",
                         parameters={"overrides": {"output_dir": str(tmp_path / "run")}}, timeout=0)
    with get_client(sync_client=True) as api:
        (failed,), _ = _wait(api, [run.id])
        assert failed.state.name == "Failed", failed.state
        blocker.rmdir()
        finished_before = {n for n, s in _settled_task_states(api, run.id, attempt=1).items()
                           if s in ("Completed", "Cached")}
        _retry(api, run.id)
        (done,), _ = _wait(api, [run.id])
        assert done.state.name == "Completed", done.state
        assert done.run_count == 2
        retry = _settled_task_states(api, run.id, attempt=2)
        # every cacheable step that had finished before the failure comes from the cache
        computed = {n: s for n, s in retry.items() if n in finished_before and s != "Cached"
                    and n not in uncached_tasks}
        assert not computed, (computed, _writer_reasons(api, run.id))
    assert retry["evaluate-k0-plus0"] == "Cached" and retry["evaluate-k0-minus0"] == "Cached", retry
    assert (tmp_path / "run" / "supply" / "spsa_history.parquet").is_file()


def _processes_when_sumo_runs(flow_run_id: str, timeout_s: float = 180) -> list[int]:
    """Wait until the flow run has a SUMO process going; return every process of the run."""
    from flows.stop import processes_of

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pids = processes_of(flow_run_id)
        commands = []
        for pid in pids:
            try:
                commands.append(Path(f"/proc/{pid}/cmdline").read_bytes())
            except OSError:
                pass
        if any(b"sumo/bin/sumo" in c for c in commands):
            return pids
        time.sleep(0.2)
    pytest.fail(f"no SUMO run of flow run {flow_run_id} in {timeout_s:.0f} s")


def test_a_run_killed_mid_spsa_ends_crashed_and_its_retry_leaves_nothing_running(client, deployed, tmp_path):
    from prefect import get_client
    from prefect.client.schemas.objects import StateType

    from tasks.run_states import UNFINISHED

    # a perturbation of its own: SPSA's evaluations are new, the demand comes from the cache
    run_id = _run(deployed, {"overrides": {"output_dir": str(tmp_path / "run"), "supply": {"c": 0.06}}})
    # A task's states reach the server as events: kill once one shows Running there, SUMO going.
    with get_client(sync_client=True) as api:
        deadline = time.monotonic() + 300
        while not any(t.state.type == StateType.RUNNING and t.name.startswith("evaluate")
                      for t in _task_runs(api, run_id)):
            assert time.monotonic() < deadline, "no SPSA evaluation showed Running in 300 s"
            time.sleep(0.5)
    for pid in _processes_when_sumo_runs(run_id):  # the machine goes down under the run
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    with get_client(sync_client=True) as api:
        (crashed,), _ = _wait(api, [run_id], timeout_s=60)
        assert crashed.state.name == "Crashed", crashed.state
        stale = {t.name for t in _task_runs(api, crashed.id) if t.state.type in UNFINISHED}
        assert stale, "the killed attempt left no task run unfinished: the test shows nothing"
        # The worker reports a crash twice (its process watcher, then its submission): a retry
        # before the second report would be marked Crashed by it. Retry once both are in.
        deadline = time.monotonic() + 60
        while (sum(s.type == StateType.CRASHED for s in api.read_flow_run_states(crashed.id)) < 2
               and time.monotonic() < deadline):
            time.sleep(0.5)
        _retry(api, crashed.id)
        (done,), _ = _wait(api, [run_id])
        assert done.state.name == "Completed", done.state
        after = {t.name: t.state.name for t in _task_runs(api, done.id)}
    left = {n: s for n, s in after.items() if s in ("Running", "Pending", "Scheduled")}
    assert not left, left
    assert all(after[n] == "Crashed" for n in stale), {n: after[n] for n in stale}


def test_a_weekly_run_on_a_worker_calibrates_its_week_and_makes_it_current(client, deployed, small_twin, tmp_path):
    from prefect.deployments import run_deployment

    from calibration import io, weekly

    weekly.write_partitions(io.read_trips(small_twin / "input" / "trips.parquet"), tmp_path / "partitions")
    # the city's deployment, a few settings changed for this run
    overrides = {"partitions_dir": str(tmp_path / "partitions"), "root_dir": str(tmp_path / "weeks"),
                 "week": "2024-W10", "weeks": 1, "weekdays": ["mon", "tue"]}
    flow_run = run_deployment("trajcal-weekly/trajcal-weekly", parameters={"overrides": overrides}, timeout=600)
    assert flow_run.state.name == "Completed", flow_run.state
    assert flow_run.name == "weekly-twin-small"
    city = tmp_path / "weeks" / "twin-small"
    assert json.loads((city / "current.json").read_text())["week"] == "2024-W10"
    assert (city / "2024-W10" / "changes.md").exists()


def test_make_stop_mid_run_ends_every_process_of_the_run_and_leaves_it_cancelled(client, deployed, tmp_path):
    """Last in the module: it stops the workers and the server (and starts the server again to look)."""
    from prefect import get_client

    from flows.stop import processes_of
    from tasks.run_states import UNFINISHED

    run_id = _run(deployed, {"overrides": {"output_dir": str(tmp_path / "run"), "supply": {"c": 0.07}}})
    _processes_when_sumo_runs(run_id)
    started = time.monotonic()
    _make("stop", deployed)
    stop_s = time.monotonic() - started
    assert not processes_of(run_id), "a process of the run outlived make stop"
    _make("server", deployed)
    with get_client(sync_client=True) as api:
        stopped = api.read_flow_run(run_id)
        assert stopped.state.name in ("Cancelled", "Crashed"), stopped.state
        left = {t.name: t.state.name for t in _task_runs(api, stopped.id) if t.state.type in UNFINISHED}
    assert not left, left
    assert stop_s < 90, f"make stop took {stop_s:.0f} s"
