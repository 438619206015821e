"""Tasks that open and close a run folder: the configuration used, a manifest of outputs."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any, TypeVar

import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from calibration import io
from calibration.config import MethodSettings, RunConfig, dump_config, with_overrides
from calibration.network import Network
from tasks.caching import code_version

C = TypeVar("C", bound=MethodSettings)


@task(cache_policy=NO_CACHE)
def apply_overrides(config: C, overrides: dict[str, Any]) -> C:
    """Return the configuration with the run's overrides laid over it (sections merge key by key)."""
    changed = with_overrides(config, overrides, source="the run's overrides")
    before, after = config.model_dump(mode="json"), changed.model_dump(mode="json")
    get_run_logger().info("overrides: %s", "; ".join(
        f"{key} {before[key]} → {after[key]}" for key in overrides if before.get(key) != after.get(key)) or "none")
    return changed


@task(cache_policy=NO_CACHE)
def start_run(config: RunConfig) -> Path:
    """Create the run folder and record the configuration it runs with."""
    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    io.write_text(out / "config.yaml", dump_config(config))
    return out


@task(cache_policy=NO_CACHE)
def finish_run(config: RunConfig, network: Network, trips: pd.DataFrame, counts: pd.DataFrame,
               outputs: dict | None = None) -> dict:
    """Write the run manifest and return it."""
    manifest = {
        "city": config.city,
        "finished_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "code_version": code_version()[:12],
        "network": {"edges": len(network.edges), "file": str(network.net_file)},
        "trips": {"observed": len(trips), "days": int(trips["date"].nunique())},
        "counts": {"rows": len(counts), "links": int(counts["edge_id"].nunique())},
        "outputs": outputs or {},
    }
    io.write_json(Path(config.output_dir) / "manifest.json", manifest)
    return manifest
