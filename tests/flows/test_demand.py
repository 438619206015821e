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
    routes, net = out.demand["routes"], out.network
    taz = out.zones["taz"]
    # the route file and the TAZ file load in SUMO without errors; nearly every trip completes
    sim = run_simulation(net, [routes], additional_files=[taz], record_routes=False)
    assert sim.summary["loaded"] > 0 and sim.throughput > 0.98

    vehicles = pd.read_parquet(out.demand["vehicles"])
    truth = pd.read_parquet(small_twin / "truth" / "od_flow.parquet")
    # truth is hourly: fold it into the run's time-of-day intervals
    ends = [e for _, e in small_twin_config.intervals_s]
    interval = truth["begin_s"].map(lambda b: next(i for i, e in enumerate(ends) if b < e))
    true_total = truth.groupby(interval)["trips"].sum()
    estimated = vehicles.groupby("interval").size()
    # main intervals: within 15% at the small preset (2 days of probes; the demo checks 5%)
    for interval in (1, 2, 3, 4):
        assert abs(estimated[interval] / true_total[interval] - 1) < 0.15, (interval, estimated, true_total)
    assert vehicles["is_probe"].sum() > 100
    assert vehicles.loc[vehicles["is_probe"], "vehicle_id"].str.startswith("probe_").all()

    zones = gpd.read_parquet(out.zones["geoparquet"])
    assert zones.crs.to_epsg() == 4326 and zones.is_valid.all()
    assert gpd.read_file(out.zones["geojson"]).shape[0] == len(zones)


def _hourly_profile_error(vehicles: pd.DataFrame, counts: pd.DataFrame, intervals_s) -> float:
    """Mean |share of a counted link's vehicles in an hour − the counts' share| over the main intervals."""
    errors = []
    counted = set(counts["edge_id"])
    uses = vehicles.explode("edges")
    uses = uses[uses["edges"].isin(counted)].assign(hour=lambda d: (d["depart_s"] // 3600).astype(int))
    for begin_s, end_s in intervals_s[1:-1]:
        hours = range(int(begin_s // 3600), int(end_s // 3600))
        inside = counts[(counts["begin_s"] >= begin_s) & (counts["end_s"] <= end_s)]
        for edge_id, rows in inside.groupby("edge_id"):
            want = rows.set_index((rows["begin_s"] // 3600).astype(int))["count"].reindex(hours, fill_value=0)
            got = uses[uses["edges"] == edge_id]["hour"].value_counts().reindex(hours, fill_value=0)
            if want.sum() > 0 and got.sum() > 0:
                errors.extend((got / got.sum() - want / want.sum()).abs().tolist())
    return float(sum(errors) / len(errors))


def test_departures_follow_the_hourly_counts_on_the_counted_links(prefect_harness, small_twin, small_twin_config):
    from flows.demand import estimate_demand

    counts = pd.read_parquet(small_twin / "input" / "counts.parquet")
    errors, totals = {}, {}
    for follow in (False, True):
        config = small_twin_config.model_copy(update={
            "output_dir": small_twin_config.output_dir / f"follow_{follow}",
            "departures": small_twin_config.departures.model_copy(update={"follow_counts": follow})})
        out = estimate_demand(config)
        vehicles = pd.read_parquet(out.demand["vehicles"])
        errors[follow] = _hourly_profile_error(vehicles[~vehicles["is_probe"]], counts, config.intervals_s)
        totals[follow] = vehicles.groupby("interval").size().to_dict()
    # The interval totals are the QP's either way.
    assert totals[True] == totals[False]
    # Weighted by the count windows, the vehicles' hourly profile on the counted links moves towards the
    # counts'. Only a little at the small preset (0.081 against 0.085): most of its paths have one or two
    # probes, whose weights a path's fixed total normalises away; the demo twin moves more (benchmarks).
    assert errors[True] < 0.97 * errors[False], errors


def test_each_draw_of_the_weekday_tags_another_days_probes_and_sumo_runs_it(
        prefect_harness, small_twin, small_twin_config):
    from calibration.demand import probe_days
    from calibration.scenario import read_route_vehicles
    from flows.demand import estimate_demand

    # the typical probe day as the reference: draw 0 tags it, the draws the next nearest days
    config = small_twin_config.model_copy(update={"departures": small_twin_config.departures.model_copy(
        update={"draws": 3, "reference_day": "typical"})})
    out = estimate_demand(config)
    draws = out.route_draws()
    assert [p.name for p in draws] == ["demand.draw1.rou.xml", "demand.draw2.rou.xml"]
    trips = pd.read_parquet(small_twin / "input" / "trips.parquet")
    days = probe_days(trips, reference="typical", intervals_s=config.intervals_s)
    # (of two days the busier is always nearer the pooled means: the unit tests tell the rules apart)
    first = read_route_vehicles(out.demand["routes"])
    tagged = [set(first.loc[first["vehicle_id"].str.startswith("probe_"), "vehicle_id"])]
    reference = set(trips.loc[trips["date"] == days[0], "trip_id"])
    assert {v.removeprefix("probe_") for v in tagged[0]} <= reference and len(tagged[0]) > 100
    for j, path in enumerate(draws, start=1):
        other = read_route_vehicles(path)
        # the QP's vehicles again (a day's probes stand in for some of them)
        assert abs(len(other) / len(first) - 1) < 0.02
        probes = other[other["vehicle_id"].str.startswith("probe_")]
        day = trips[trips["date"] == days[j % len(days)]].set_index("trip_id")
        ids = probes["vehicle_id"].str.removeprefix("probe_")
        assert len(probes) > 100 and ids.isin(day.index).all()  # draw j replays day j's probes ...
        assert probes["depart_s"].to_numpy() == pytest.approx(day.loc[ids, "depart_s"].to_numpy(), abs=0.01)
        tagged.append(set(probes["vehicle_id"]))
    assert not tagged[0] & tagged[1] and not tagged[1] & tagged[2]  # ... each another day's
    sim = run_simulation(out.network, [draws[-1]], record_routes=False)
    assert sim.summary["loaded"] == len(read_route_vehicles(draws[-1])) and sim.throughput > 0.98
