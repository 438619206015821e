"""The command line end to end, as `make demo` runs it, in separate processes like separate runs.

A calibration killed in the middle of SPSA and run again takes every finished step —
demand stages and finished SUMO evaluations — from the cache, runs only the rest, and
ends with the same parameters as a run that was never interrupted.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import geopandas
import pandas as pd
import pytest
import yaml

from calibration.scenario import read_route_vehicles

pytestmark = pytest.mark.sumo

TRAJCAL = [sys.executable, "-m", "flows.cli"]
ROOT = Path(__file__).resolve().parents[2]


def _env(tmp_path: Path) -> dict:
    env = dict(os.environ)
    env.pop("PREFECT_API_URL", None)  # ephemeral mode, as on a fresh machine
    env["PREFECT_HOME"] = str(tmp_path / "prefect-home")
    env["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    # what a user sees: the session's Prefect harness (conftest) sets WARNING for this process
    env["PREFECT_LOGGING_LEVEL"] = "INFO"
    env["PYTHONPATH"] = str(ROOT)
    env["PYTHONUNBUFFERED"] = "1"  # each log line reaches the test when it is written
    # SUMO's work folders in a temporary directory of this test's own, to see what is left there
    (tmp_path / "tmp").mkdir(exist_ok=True)
    env["TMPDIR"] = str(tmp_path / "tmp")
    # every process trajcal starts inherits this mark: the test finds them by it
    env["TRAJCAL_TEST_MARK"] = str(tmp_path)
    return env


def _marked_processes(mark: str) -> list[int]:
    """Return the ids of live processes whose environment carries ``TRAJCAL_TEST_MARK=mark``."""
    found = []
    needle = f"TRAJCAL_TEST_MARK={mark}".encode()
    for proc_dir in Path("/proc").iterdir():
        if not proc_dir.name.isdigit():
            continue
        try:
            environ = (proc_dir / "environ").read_bytes()
            state = (proc_dir / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if needle in environ.split(b"\0") and state != "Z":
            found.append(int(proc_dir.name))
    return found


def _calibrate(config: Path, tmp_path: Path, *, kill_after: str | None = None) -> str:
    """Run `trajcal calibrate`; with ``kill_after``, SIGKILL it (the trajcal process only) at that text."""
    proc = subprocess.Popen([*TRAJCAL, "calibrate", "--config", str(config)], cwd=ROOT, env=_env(tmp_path),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        if kill_after and kill_after in line:
            # once a SUMO run is under way (its work folder exists), trajcal alone: its SUMO runs
            # and its temporary Prefect server must end with it
            deadline = time.monotonic() + 60
            while not list((tmp_path / "tmp").glob("trajcal-sumo-*")) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert _marked_processes(str(tmp_path)), "no child process was running"
            proc.kill()
            break
    proc.wait(timeout=600)
    log = "".join(lines)
    if kill_after:
        deadline = time.monotonic() + 5
        while (left := _marked_processes(str(tmp_path))) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, f"processes left 5 s after trajcal was killed: {left}"
    else:
        assert proc.returncode == 0, log[-4000:]
    return log


def _states(log: str) -> dict[str, str]:
    """Return task-run name (without Prefect's suffix) → final state, from a run's log."""
    found = re.findall(r"Task run '([\w.-]+?)(?:-[0-9a-f]{3})?' - Finished in state (\w+)", log)
    return dict(found)


def _check_outputs(run: Path, log: str) -> None:
    """The run folder holds what the README promises: metrics.json, the report, the scenario."""
    metrics = json.loads((run / "metrics.json").read_text())
    scenarios = metrics["scenarios"]
    assert set(scenarios) == {"Baseline 1", "Baseline 2", "Calibrated", "Floor", "Floor (typical day)"}
    calibrated = scenarios["Calibrated"]
    assert 0.9 <= calibrated["throughput"] <= 1.0 and calibrated["n_compared"] > 50
    assert calibrated["mse_s2"] > 0 and [row["label"] for row in calibrated["by_interval"]][1] == "07:00-10:00"
    # the small twin has two days: the typical-day floor is the other one
    assert list(metrics["typical_day_floor_mse_by_day"]) in (["0"], ["1"])
    floor_days = metrics["typical_day_floor_mse_by_day"]
    assert scenarios["Floor (typical day)"]["mse_s2"] == pytest.approx(next(iter(floor_days.values())))
    html = (run / "report.html").read_text()
    # the screening chose what SPSA calibrates: the signal penalty moves the loss, the rerouting
    # period without rerouting devices cannot
    screening = json.loads((run / "supply" / "screening.json").read_text())
    assert screening["sumo_runs"] == 5 and "meso_tls_penalty" in screening["kept"], screening
    assert "rerouting_period" in screening["dropped"]
    assert "<h2>Parameter screening</h2>" in html and 'id="screening"' in html
    assert html.count("<img") >= 11 and "Floor (typical day)" in html and 'id="edge-errors"' in html
    # the probes against the counts, per counted link (the twin's agree: nothing named)
    assert "<h2>Probes against counts</h2>" in html and "No counted link or interval is far off." in html
    # where the error sits: every scenario's table, and the calibrated one as map lines for QGIS
    edges = pd.read_parquet(run / "evaluation" / "edge_errors.parquet")
    assert set(edges["scenario"]) == set(scenarios) and edges["n_trips"].gt(0).all()
    calibrated_edges = edges[edges["scenario"] == "Calibrated"]
    assert calibrated_edges["counted"].any() and calibrated_edges["excess_share"].is_monotonic_decreasing
    lines = geopandas.read_file(run / "evaluation" / "edge_errors.geojson")
    assert lines.crs.to_epsg() == 4326 and (lines.geom_type == "LineString").all()
    assert list(lines["edge_id"]) == list(calibrated_edges["edge_id"])
    # where cars waited to get on: the probes' every day beside each scenario's one weekday, the
    # calibrated one as map lines too
    access = pd.read_csv(run / "evaluation" / "access_waits.csv")
    assert set(access["scenario"]) == set(scenarios)
    probes_waits = pd.read_csv(run / "supply" / "access_waits.csv")
    calibrated_access = access[access["scenario"] == "Calibrated"]
    assert list(calibrated_access["edge_id"]) == list(probes_waits["edge_id"])
    assert calibrated_access["vehicles"].gt(0).mean() > 0.9 and calibrated_access["mean_wait_s"].dropna().ge(0).all()
    access_lines = geopandas.read_file(run / "evaluation" / "access_waits.geojson")
    assert len(access_lines) == len(calibrated_access) and access_lines.crs.to_epsg() == 4326
    assert "<h2>Where cars waited to get on</h2>" in html and 'id="access-waits"' in html
    assert json.loads((run / "manifest.json").read_text())["outputs"]["evaluation"]["access_waits_csv"]
    # each edge's time in the probes beside each scenario's, the calibrated one as map lines too
    edge_times = pd.read_csv(run / "evaluation" / "edge_times.csv")
    assert set(edge_times["scenario"]) == set(scenarios)
    calibrated_times = edge_times[edge_times["scenario"] == "Calibrated"]
    assert calibrated_times["vehicles"].gt(0).mean() > 0.9 and calibrated_times["probe_mean_time_s"].ge(0).all()
    assert (calibrated_times["difference_s"].dropna().abs() < 600).all()
    time_lines = geopandas.read_file(run / "evaluation" / "edge_times.geojson")
    assert len(time_lines) == len(calibrated_times) and time_lines.crs.to_epsg() == 4326
    assert "edge by edge</h2>" in html and 'id="edge-times"' in html
    assert json.loads((run / "manifest.json").read_text())["outputs"]["evaluation"]["edge_times_csv"]
    # the access correction ran after SPSA and says what it moved (on the small twin's light queues, maybe nothing)
    correction = pd.read_csv(run / "demand" / "access" / "access_correction.csv")
    assert set(correction.columns) >= {"edge_id", "interval", "probe_mean_wait_s", "mean_wait_s", "strength", "moved"}
    manifest_demand = json.loads((run / "manifest.json").read_text())["outputs"]["demand"]
    assert manifest_demand["access_correction_csv"] and "<h3>Access correction</h3>" in html
    assert ("routes_access" in manifest_demand) == bool(correction["moved"].ne(0).any())
    assert "access waits: " in log
    assert "edge times: the calibrated model is off the probes" in log
    assert (run / "scenario" / "scenario.sumocfg").exists()
    # the weekday's second draw (departures.draws: 2) tags the other day's probes and is scored on them
    draw1 = read_route_vehicles(run / "demand" / "draws" / "demand.draw1.rou.xml")
    observed = [pd.read_parquet(run / "supply" / sub / "observed_travel_times.parquet")["vehicle_id"]
                for sub in (".", "draws/draw1")]
    assert len(observed[1]) > 50 and observed[1].isin(set(draw1["vehicle_id"])).all()
    assert not set(observed[0]) & set(observed[1])
    # the typical weekday the interval terms fit: both days' trips, the reference day's beside them
    targets = pd.read_csv(run / "supply" / "interval_targets.csv")
    assert targets["interval"].tolist()[1:5] == ["07:00-10:00", "10:00-15:00", "15:00-19:00", "19:00-22:00"]
    assert (targets["days"] == 2).all() and (targets["mean_s"] > 0).all()
    assert (targets["trips"] > len(observed[0]) / len(targets)).any()  # more than one day's tagged trips
    assert (targets["mean_s"] != targets["reference_day_mean_s"]).any()
    # where the probes waited to get on, both days: one row per access edge and interval, the longest first
    waits = pd.read_csv(run / "supply" / "access_waits.csv")
    assert len(waits) and set(waits["interval"]) <= set(targets["interval"])
    assert (waits["days"] <= 2).all() and (waits["probes"] >= 20).all() and (waits["mean_wait_s"] >= 0).all()
    assert waits["probe_wait_h"].is_monotonic_decreasing
    assert json.loads((run / "manifest.json").read_text())["outputs"]["supply"]["access_waits_csv"]
    # speed_factor and its spread are measured from the probes, not calibrated, and the scenario drives with them
    supply_result = json.loads((run / "supply" / "calibrated_parameters.json").read_text())
    assert supply_result["measured"] == ["meso_minor_penalty", "speed_dev", "speed_factor"]
    # the minor-link penalty too, and SUMO runs the scenario with it
    minor = supply_result["parameters"]["meso_minor_penalty"]
    assert 0.0 <= minor <= 10.0 and "minor links: the probes' off-peak traversals show" in log
    written = re.search(r'<meso-minor-penalty value="([^"]+)"', (run / "scenario" / "scenario.sumocfg").read_text())
    assert (minor == 0.0 and written is None) or float(written.group(1)) == pytest.approx(minor, abs=1e-3)
    speed_factor, speed_dev = supply_result["parameters"]["speed_factor"], supply_result["parameters"]["speed_dev"]
    assert 0.7 <= speed_factor <= 1.3 and speed_factor != 1.0
    assert 0.0 < speed_dev <= 0.3 and speed_dev != 0.1
    vtype = (run / "scenario" / "vtype.add.xml").read_text()
    assert f'speedFactor="{speed_factor:g}"' in vtype and f'speedDev="{speed_dev:g}"' in vtype
    assert "Floor (typical day)" in log and str(run / "report.html") in log
    assert "where the calibrated model's travel-time error sits" in log and "of the squared error on" in log


def _check_profile(run: Path, log: str, *, cached: bool = False) -> dict:
    """profile.json names every task run the log names, with its wall time, memory and SUMO runs."""
    profile = json.loads((run / "profile.json").read_text())
    runs = {re.sub(r"-[0-9a-f]{3}$", "", r["run"]): r for r in profile["runs"]}
    logged = _states(log)
    assert set(logged) <= set(runs), set(logged) - set(runs)
    assert all(runs[name]["state"] == state for name, state in logged.items())
    assert profile["wall_s"] > 0 and profile["peak_rss_mb"] > 0
    assert all(r["peak_rss_mb"] > 0 and r["wall_s"] >= 0 for r in profile["runs"])
    if not cached:
        assert all(r["wall_s"] > 0 for r in profile["runs"] if r["state"] == "Completed")
        # every SUMO run of the calibration is charged to a task: screening, SPSA, the scenarios
        evaluations = profile["stages"]["evaluate_theta"]
        assert evaluations["sumo_runs"] == evaluations["runs"] and evaluations["sumo_peak_rss_mb"] > 20
        assert profile["stages"]["simulate_scenario"]["sumo_cpu_s"] > 0 and profile["sumo_runs_outside_tasks"] == 0
    assert set(profile["stages_s"]) == set(profile["stages"])
    assert "| evaluate_theta |" in (run / "profile.md").read_text()
    return profile


@pytest.fixture(scope="module")
def twin_config(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli-twin")
    done = subprocess.run([*TRAJCAL, "twin", "--preset", "small", "--out", str(out / "twin")], cwd=ROOT,
                          env=_env(out), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "twin city written to" in done.stdout
    config = out / "twin" / "config.yaml"
    raw = yaml.safe_load(config.read_text())
    assert raw["truth_dir"] == "truth"  # the floors find the truth by this entry alone
    raw["supply"]["max_iter"] = 3
    raw["supply"]["tol"] = 0.0
    # the screening as the default runs it, over six parameters (speed_factor, speed_dev and
    # the minor penalty measured): 5 runs
    assert raw["supply"]["parameters"] is None and raw["supply"]["screening"]["enabled"]
    raw["supply"]["screening"] |= {"parameters": ["meso_tls_penalty", "speed_factor", "speed_dev", "min_gap",
                                                  "meso_minor_penalty", "rerouting_period"],
                                   "noise_replicates": 1}
    # the speed spread and the minor penalty are measured by default (their reads tested here in SUMO);
    # one replication keeps the test short (two, at their own seeds: tests/flows/test_supply.py)
    assert raw["supply"]["speed_dev_from_probes"] and raw["supply"]["minor_penalty_from_probes"]
    raw["supply"]["replications"] = 1
    # two draws of the weekday: SPSA's iterations alternate between the reference day and the next (resumed too)
    raw["departures"]["draws"] = 2
    # the interval terms fit both probe days' trip times (the typical weekday)
    raw["supply"]["interval_targets"] = "all_days"
    config.write_text(yaml.safe_dump(raw))
    return config


def test_killed_run_resumes_from_cache_and_matches_an_uninterrupted_run(twin_config, tmp_path, uncached_tasks):
    # an uninterrupted reference, in a cache of its own
    reference_cfg = twin_config.with_name("reference.yaml")
    raw = yaml.safe_load(twin_config.read_text())
    reference_cfg.write_text(yaml.safe_dump(raw | {"output_dir": "reference-run", "result_storage": "reference-cache"}))
    reference_log = _calibrate(reference_cfg, tmp_path)
    assert "calibration finished" in reference_log
    reference_dir = twin_config.parent / "reference-run"
    reference = json.loads((reference_dir / "supply" / "calibrated_parameters.json").read_text())
    _check_outputs(reference_dir, reference_log)
    _check_profile(reference_dir, reference_log)

    # killed while SPSA's second iteration runs: iteration 1's two evaluations are finished;
    # no process is left (checked in _calibrate), SUMO's work folders are (nothing could remove them)
    killed_log = _calibrate(twin_config, tmp_path, kill_after="SPSA iteration 1/3")
    assert "calibration finished" not in killed_log, "the run was never killed:\n" + killed_log[-6000:]
    assert list((tmp_path / "tmp").glob("trajcal-sumo-*")), "SPSA's SUMO runs left no work folder to sweep"

    resumed_log = _calibrate(twin_config, tmp_path)
    # the next start swept the killed run's work folders; its own removed theirs
    assert not list((tmp_path / "tmp").glob("trajcal-sumo-*"))
    resumed = _states(resumed_log)
    assert resumed["evaluate-k0-plus0"] == "Cached" and resumed["evaluate-k0-minus0"] == "Cached", resumed
    assert resumed["evaluate-screen-0-r0"] == "Cached" and resumed["evaluate-screen-4-r1"] == "Cached", resumed
    for k in (1, 2):
        assert resumed[f"evaluate-k{k}-plus0"] == "Completed", resumed
    for name in ("build_network", "load_trips", "clean_trips", "fit_zones", "build_path_set", "build_demand"):
        assert resumed[name] == "Cached", (name, resumed)
    result = json.loads((twin_config.parent / "run" / "supply" / "calibrated_parameters.json").read_text())
    assert result["parameters"] == reference["parameters"]

    # and a run with nothing changed takes every step from the cache, as a second `make demo` does
    again_log = _calibrate(twin_config, tmp_path)
    again = _states(again_log)
    _check_profile(twin_config.parent / "run", again_log, cached=True)
    uncached = uncached_tasks
    assert "publish_artifacts" in uncached and "write_demand" not in uncached
    computed = {n: s for n, s in again.items() if s != "Cached" and n not in uncached}
    assert not computed, computed
    # the writers too, while their files are as they left them; a deleted one is written again
    assert again["write_demand"] == again["write_report_task"] == "Cached", again


def test_a_server_that_does_not_start_in_time_says_what_to_do(tmp_path):
    # Prefect's real temporary server, given no time at all to answer (a machine too busy for it)
    env = _env(tmp_path) | {"PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "0"}
    code = ("import sys\nfrom calibration._errors import TrajcalError\nfrom flows import _lifetime\n"
            "try:\n    _lifetime.start_temporary_server()\nexcept TrajcalError as exc:\n"
            "    print(exc)\n    sys.exit(2)\n")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "did not answer within 0 s" in done.stdout
    assert "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=600" in done.stdout and "PREFECT_API_URL" in done.stdout
