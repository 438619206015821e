"""Tasks of the access correction (`calibration.access_demand`): its demand's files and its table.

The SUMO runs are the evaluation's own task (`tasks.evaluation.simulate_scenario`, cached
under its inputs): the unmoved demand's run at the run's seed is the evaluation's run of
the calibrated model, and the chosen strength's is too when every gap chose it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd
from prefect import get_run_logger

from calibration import io
from calibration.access_demand import AccessCorrection
from calibration.demand import Demand, write_route_file
from calibration.evaluation import interval_label
from tasks.writing import writer


@writer()
def write_access_demand(vehicles: pd.DataFrame, reference_date: object, out_dir: Path) -> dict[str, Path]:
    """Write a demand the access correction runs as a route file and a vehicle table."""
    out_dir = Path(out_dir)
    return {"routes": write_route_file(Demand(vehicles, reference_date), out_dir / "demand.rou.xml"),
            "vehicles": io.write_table(out_dir / "vehicles.parquet", vehicles)}


@writer(outputs=("out_file",))
def write_access_correction(correction: AccessCorrection, intervals_s: Sequence[tuple[float, float]],
                            out_file: Path) -> Path:
    """Write what the access correction did, one row per gap (`AccessCorrection.gaps`); log it; return the file."""
    labels = [interval_label(b, e) for b, e in intervals_s]
    gaps = correction.gaps
    io.write_text(out_file, gaps.assign(interval=[labels[k] for k in gaps["interval"]]).round(4).to_csv(index=False))
    logger = get_run_logger()
    if not len(gaps):
        logger.info("access waits: the calibrated model's waits to get on are within a minute (or the noise of "
                    "both means) of the probes' everywhere; no departure moved")
    for gap in gaps.itertuples():
        logger.info("access waits: %s %s the probes waited %.0f s, the calibrated model %.0f s; %s", gap.edge_id,
                    labels[gap.interval], gap.probe_mean_wait_s, gap.mean_wait_s,
                    f"{gap.moved:+d} departures ({gap.strength:g} × the probes' sampling error {gap.sampling_se:.1%})"
                    f" → {getattr(gap, f'wait_s_{gap.strength:g}'):.0f} s" if gap.moved else
                    "left: no strength came nearer")
    return Path(out_file)
