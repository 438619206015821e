"""The access correction after SPSA: the calibrated model's waits to get on against the probes'."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd

from calibration.access_demand import AccessCorrection, correct_access_demand
from calibration.config import AccessDemandConfig, SimulationConfig
from tasks import access_demand, evaluation
from tasks.evaluation import ScenarioCase


def correct_access(case: ScenarioCase, vehicles: pd.DataFrame, reference_date: object, probes: pd.DataFrame,
                   probes_hourly: pd.DataFrame | None, access_edges: pd.DataFrame, counts: pd.DataFrame,
                   intervals_s: list[tuple[float, float]], simulation: SimulationConfig, config: AccessDemandConfig,
                   out_dir: Path) -> tuple[ScenarioCase, AccessCorrection]:
    """Return the calibrated scenario with its access departures corrected, and what moved.

    ``probes`` and ``probes_hourly`` are the probes' waits to get on by interval and by hour
    (`calibration.access_waits.access_waits`). Called inside a flow. Every run is the
    evaluation's scenario task, ``simulation.workers`` at a time; the first, at the case's
    seed, is the evaluation's run of the calibrated model.
    """
    out_dir = Path(out_dir)
    seeds = [case.seed + r for r in range(config.seeds)]

    def run(cases: dict[str, ScenarioCase]) -> list[pd.DataFrame]:
        fits = evaluation.evaluate_scenarios(cases, counts=counts, intervals_s=intervals_s, simulation=simulation,
                                             required=tuple(cases), access_edges=access_edges)
        return [fits[name].access_waits for name in cases]

    def run_waits(batch):
        # one folder per demand: a strength's runs on every seed share its route file
        folders: dict[int, dict[str, Path]] = {}
        cases = {}
        for frame, seed in batch:
            if id(frame) not in folders:
                folders[id(frame)] = access_demand.write_access_demand(frame, reference_date,
                                                                       out_dir / "tried" / f"{len(folders) + 1}")
            files = folders[id(frame)]
            cases[f"access-{len(folders)}-seed{seed}"] = dataclasses.replace(
                case, route_file=files["routes"], vehicles_file=files["vehicles"], seed=seed)
        return run(cases)

    base = run({f"access-0-seed{seed}": dataclasses.replace(case, seed=seed) for seed in seeds})
    correction = correct_access_demand(vehicles, probes, run_waits, seeds=seeds, base_waits=base,
                                       strengths=config.strengths, over_s=config.over_s,
                                       probes_hourly=probes_hourly, seed=case.seed)
    access_demand.write_access_correction(correction, intervals_s, out_dir / "access_correction.csv")
    if not correction.moved:
        return case, correction
    files = access_demand.write_access_demand(correction.vehicles, reference_date, out_dir)
    return dataclasses.replace(case, route_file=files["routes"], vehicles_file=files["vehicles"]), correction
