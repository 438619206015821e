"""The demand flow end to end on the small twin, with real OSQP and real SUMO."""

from __future__ import annotations

import geopandas as gpd
import pandas as pd
import pytest

from calibration.simulation import run_simulation

pytestmark = pytest.mark.sumo


def test_demand_flow_writes_a_route_file_sumo_runs_and_totals_near_truth(
        prefect_harness, small_twin, small_twin_config):
    from flows.demand import estimate_demand

    out = estimate_demand(small_twin_config)
    routes, net = out["demand"]["routes"], out["network"]
    taz = out["zones"]["taz"]
    # the route file and the TAZ file load in SUMO without errors; nearly every trip completes
    sim = run_simulation(net, [routes], additional_files=[taz], record_routes=False)
    assert sim.summary["loaded"] > 0 and sim.throughput > 0.98

    vehicles = pd.read_parquet(out["demand"]["vehicles"])
    truth = pd.read_parquet(small_twin / "truth" / "od_flow.parquet")
    # truth is hourly: fold it into the run's time-of-day intervals
    ends = [e for _, e in small_twin_config.intervals_s]
    true_total = truth.groupby(truth["begin_s"].map(lambda b: next(i for i, e in enumerate(ends) if b < e)))["trips"].sum()
    estimated = vehicles.groupby("interval").size()
    # main intervals: within 15% at the small preset (2 days of probes; the demo checks 5%)
    for interval in (1, 2, 3, 4):
        assert abs(estimated[interval] / true_total[interval] - 1) < 0.15, (interval, estimated, true_total)
    assert vehicles["is_probe"].sum() > 100
    assert vehicles.loc[vehicles["is_probe"], "vehicle_id"].str.startswith("probe_").all()

    zones = gpd.read_parquet(out["zones"]["geoparquet"])
    assert zones.crs.to_epsg() == 4326 and zones.is_valid.all()
    assert gpd.read_file(out["zones"]["geojson"]).shape[0] == len(zones)
