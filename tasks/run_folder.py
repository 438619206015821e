"""Tasks that open and close a run folder: the configuration used, a manifest of outputs."""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass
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


@dataclass(frozen=True)
class RunOutputs:
    """The files a calibration run wrote, stage by stage (each group: name → file).

    Attributes
    ----------
    network : the network file the simulations run on.
    zones, demand : the demand stages' files (``flows.demand.DemandFiles``).
    supply : the screening's and SPSA's tables and the calibrated parameters.
    evaluation : the comparison of the calibrated model with the baselines, tables and figures.
    scenario : the calibrated SUMO scenario (``.sumocfg``), for sumo-gui.
    report : the one-file HTML report.
    """

    network: Path
    zones: dict[str, Path]
    demand: dict[str, Path]
    supply: dict[str, Path]
    evaluation: dict[str, Path]
    scenario: Path
    report: Path


@dataclass(frozen=True)
class RunManifest:
    """What a finished run records in ``manifest.json``: its inputs' sizes, code version and outputs."""

    city: str
    finished_at: str
    code_version: str
    network: dict[str, int | str]
    trips: dict[str, int]
    counts: dict[str, int]
    outputs: RunOutputs | None = None

    def record(self) -> dict:
        """Return the manifest as the JSON document it is written as (no outputs: an empty object)."""
        record = dataclasses.asdict(self)
        record["outputs"] = record["outputs"] or {}
        return record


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
               outputs: RunOutputs | None = None) -> RunManifest:
    """Write the run manifest and return it."""
    manifest = RunManifest(
        city=config.city,
        finished_at=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        code_version=code_version()[:12],
        network={"edges": len(network.edges), "file": str(network.net_file)},
        trips={"observed": len(trips), "days": int(trips["date"].nunique())},
        counts={"rows": len(counts), "links": int(counts["edge_id"].nunique())},
        outputs=outputs,
    )
    io.write_json(Path(config.output_dir) / "manifest.json", manifest.record())
    return manifest
