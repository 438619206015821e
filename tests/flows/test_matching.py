"""The flow from raw GPS on the small twin: matched, then the demand stages, as from the true edge lists."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from flows.demand import estimate_demand


@pytest.mark.sumo
def test_the_demand_flow_runs_from_the_twins_raw_gps(prefect_harness, small_twin, small_twin_config):
    gps_file = small_twin / "input" / "gps_points.parquet"
    # chunks of 600 trips: the 1,700-odd trips are matched on both workers, as a city's are
    config = small_twin_config.model_copy(update={
        "trips": gps_file, "matching": small_twin_config.matching.model_copy(update={"chunk_trips": 600})})

    out = estimate_demand(config)

    matching = config.output_dir / "matching"
    matched = pd.read_parquet(matching / "matched_trips.parquet")
    truth = pd.read_parquet(small_twin / "input" / "trips.parquet").set_index("trip_id")
    summary = json.loads((matching / "matching.json").read_text())
    # every trip is accounted for: matched, or rejected with its reason
    rejected = pd.read_parquet(matching / "rejected_trips.parquet")
    assert len(matched) + len(rejected) == len(truth)
    assert (rejected["reason"].str.len() > 0).all()
    assert len(matched) >= 0.97 * len(truth)
    assert summary["trips_matched"] == len(matched)
    # routes: most exactly the true one, and nearly all of the true length found
    same = [list(r) == list(truth.at[t, "edges"]) for t, r in zip(matched["trip_id"], matched["edges"], strict=True)]
    assert sum(same) / len(same) > 0.5
    tt_error = ((matched["arrival_s"] - matched["depart_s"]).to_numpy()
                / (truth.loc[matched["trip_id"], "arrival_s"] - truth.loc[matched["trip_id"], "depart_s"]).to_numpy())
    assert abs(pd.Series(tt_error).median() - 1.0) < 0.01
    quality = pd.read_parquet(matching / "match_quality.parquet")
    assert set(quality["status"]) <= {"matched", "rejected"} and len(quality) == summary["trips_valid"]
    # the demand stages ran on the matched trips
    assert (config.output_dir / "demand" / "demand.rou.xml").exists()
    assert out.demand["routes"] == config.output_dir / "demand" / "demand.rou.xml"
