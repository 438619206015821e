"""Register trajcal's two deployments for one city, their form defaults read from the city's file.

``deployments/prefect.yaml`` says how the deployments run (entrypoints, the work pool,
one run at a time, the weekly schedule); the city's ``config.yaml`` — the same file
``trajcal calibrate --config`` reads — says what they run on. A deployment's parameters
are that file's values with its paths made absolute, so the Prefect form opens with the
city's settings, and a run started with ``--param overrides='{"penetration_rate": 0.15}'``
changes that one setting and keeps the rest.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from calibration._errors import ConfigError
from calibration.config import MethodSettings, RunConfig, load_config, validate_config
from calibration.weekly import WEEKDAYS, WeeklyConfig

ROOT = Path(__file__).resolve().parent.parent
PREFECT_FILE = ROOT / "deployments" / "prefect.yaml"
CALIBRATE = "trajcal-calibrate"
WEEKLY = "trajcal-weekly"


def _file_settings(config: RunConfig) -> dict[str, Any]:
    """Return the method settings the city's file sets (the rest keep trajcal's defaults)."""
    given = config.model_dump(mode="json", exclude_unset=True)
    return {k: v for k, v in given.items() if k in MethodSettings.model_fields}


def calibrate_parameters(config_file: Path) -> dict[str, Any]:
    """Return the ``trajcal-calibrate`` parameters of a city: its file's values, paths absolute.

    A file without ``output_dir`` writes its runs to ``run/`` beside it (the flow runs in
    the repository, where ``runs/latest`` would mean nothing to the city).
    """
    config_file = Path(config_file).resolve()
    config = load_config(config_file)
    output_dir = config.output_dir if "output_dir" in config.model_fields_set else config_file.parent / "run"
    run = config.model_copy(update={"output_dir": output_dir})
    files = {"trips": str(run.trips), "counts": str(run.counts), "network": str(run.network),
             "output_dir": str(run.output_dir), "result_storage": str(Path(run.cache_dir).resolve()),
             "city": run.city}
    if run.result_storage_block:
        files["result_storage_block"] = run.result_storage_block
    return {"config": files | _file_settings(config)}


def weekly_parameters(config_file: Path, *, timezone: str, weeks: int = 4,
                      weekdays: Sequence[str] = WEEKDAYS[:5], max_missing_days: int = 0) -> dict[str, Any]:
    """Return the ``trajcal-weekly`` parameters of a city: its file's settings and files, its weeks.

    The daily feed is ``partitions/`` beside the trips file (``input/partitions/date=…/``), the
    weeks go to ``weeks/`` beside the city's file; both share the city's cache.
    """
    config_file = Path(config_file).resolve()
    calibrate = calibrate_parameters(config_file)["config"]
    raw = {
        "city": calibrate["city"], "timezone": timezone,
        "partitions_dir": str(Path(calibrate["trips"]).parent / "partitions"),
        "counts": calibrate["counts"], "network": calibrate["network"],
        "root_dir": str(config_file.parent / "weeks"), "result_storage": calibrate["result_storage"],
        "weeks": weeks, "weekdays": list(weekdays), "max_missing_days": max_missing_days,
    } | _file_settings(load_config(config_file))
    # Checked here, so that a wrong time zone or weekday fails the deploy, not Monday's run.
    validate_config(raw, source=f"the weekly settings of {config_file}", model=WeeklyConfig)
    return {"config": raw}


def register(config_file: Path, *, timezone: str, cron: str, weeks: int = 4,
             weekdays: Sequence[str] = WEEKDAYS[:5], max_missing_days: int = 0,
             prefect_file: Path = PREFECT_FILE) -> dict[str, dict[str, Any]]:
    """Register (or update) both deployments for the city of ``config_file``; return their parameters.

    Runs ``prefect deploy`` on ``prefect_file`` with each deployment's parameters filled in,
    from the repository root (where the workers start runs), against ``PREFECT_API_URL``.
    """
    if not os.environ.get("PREFECT_API_URL"):
        msg = ("PREFECT_API_URL is not set: deployments live on a Prefect server "
               "(`make server`, then `make deploy`, or export PREFECT_API_URL=http://127.0.0.1:4200/api).")
        raise ConfigError(msg)
    parameters = {
        CALIBRATE: calibrate_parameters(config_file),
        WEEKLY: weekly_parameters(config_file, timezone=timezone, weeks=weeks, weekdays=weekdays,
                                  max_missing_days=max_missing_days),
    }
    city = parameters[CALIBRATE]["config"]["city"]
    env = os.environ | {"TRAJCAL_CITY": city, "TRAJCAL_TIMEZONE": timezone, "TRAJCAL_WEEKLY_CRON": cron}
    # One `prefect deploy` for both (each start of the Prefect CLI costs seconds): the
    # deployments file with each deployment's parameters filled in.
    spec = yaml.safe_load(Path(prefect_file).read_text())
    for deployment in spec["deployments"]:
        deployment["parameters"] = parameters[deployment["name"]]
    prefect = Path(sys.executable).parent / "prefect"
    with tempfile.TemporaryDirectory(prefix="trajcal-deploy-") as tmp:
        filled = Path(tmp) / "prefect.yaml"
        filled.write_text(yaml.safe_dump(spec, sort_keys=False))
        command = [str(prefect), "--no-prompt", "deploy", "--all", "--prefect-file", str(filled)]
        done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        msg = f"prefect deploy failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
        raise ConfigError(msg)
    return parameters
