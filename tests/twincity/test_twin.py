"""The twin city at the small preset, with real SUMO: inputs follow the contracts, truth adds up."""

from __future__ import annotations

import json
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter

import numpy as np
import pandas as pd
import pytest

from calibration import io
from calibration._errors import SimulationError
from calibration.cleaning import IMPLAUSIBLE_REASONS, clean_trips
from calibration.network import read_network
from calibration.simulation import sumo_binary
from twincity.spec import FAST_LIMIT_MPS, SLOW_LIMIT_MPS, TwinSpec
from twincity.twin import _cached_day_holds, build_twin

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def spec() -> TwinSpec:
    return TwinSpec.small()


@pytest.fixture(scope="module")
def twin(spec, tmp_path_factory):
    messages: list[str] = []
    result = build_twin(spec, tmp_path_factory.mktemp("twin"), progress=messages.append, workers=2)
    return result, messages


@pytest.fixture(scope="module")
def network(twin):
    return read_network(twin[0].network_file)


@pytest.fixture(scope="module")
def truth(twin) -> pd.DataFrame:
    return pd.read_parquet(twin[0].truth_dir / "trips.parquet")


def test_inputs_pass_the_contracts(twin, network):
    result, _ = twin
    known = set(network.edges.index)
    trips = io.read_trips(result.trips_file, known_edges=known)
    counts = io.read_counts(result.counts_file, known_edges=known)
    assert len(trips) == result.n_probes > 0
    assert trips["trip_id"].is_unique
    assert sorted(trips["date"].unique()) == result.spec.dates()
    assert {"origin_lon", "origin_lat", "destination_lon", "destination_lat"} <= set(trips.columns)
    assert counts["edge_id"].nunique() == result.spec.n_count_links
    assert (counts["weight"] == 1.0).all()
    assert set(counts["end_s"] - counts["begin_s"]) == {3600.0}


def test_probe_share_is_the_penetration_rate(twin, truth):
    result, _ = twin
    eligible = truth["arrived"] & (truth["depart_s"] < 86_400)
    share = truth.loc[eligible, "is_probe"].mean()
    n = int(eligible.sum())
    rate = result.spec.penetration_rate
    assert abs(share - rate) < 4 * np.sqrt(rate * (1 - rate) / n)
    assert not truth.loc[~eligible, "is_probe"].any()


def test_a_probe_trip_starts_at_its_scheduled_departure_and_holds_the_wait(twin, truth):
    # a GPS trace starts when the trip does, also while the car waits for room on its first edge
    result, _ = twin
    trips = pd.read_parquet(result.trips_file).set_index("trip_id")
    normal = truth[truth["is_probe"] & (truth["abnormal"] == "")].set_index("trip_id")
    probe = trips.loc[normal.index]
    assert np.allclose(probe["depart_s"], normal["scheduled_depart_s"])
    assert np.allclose(normal["depart_s"] - normal["scheduled_depart_s"], normal["depart_delay_s"], atol=0.01)
    waited = normal["depart_delay_s"] > 1.0
    assert waited.any()
    held = probe.loc[waited, "arrival_s"] - probe.loc[waited, "depart_s"]
    assert np.allclose(held, normal.loc[waited, "travel_time_s"] + normal.loc[waited, "depart_delay_s"], atol=0.01)


def test_origins_lie_near_the_first_edge(twin, network):
    trips = io.read_trips(twin[0].trips_file)
    first = trips["edges"].map(lambda e: e[0])
    shapes = network.edges["shape_lonlat"]
    lon0 = np.array([np.mean([p[0] for p in shapes[e]]) for e in first])
    lat0 = np.array([np.mean([p[1] for p in shapes[e]]) for e in first])
    metres = np.hypot((trips["origin_lon"] - lon0) * 68_000, (trips["origin_lat"] - lat0) * 111_000)
    assert np.quantile(metres, 0.95) < network.edges["length_m"].max()


def test_abnormal_trips_are_data_errors_cleaning_drops(twin, truth, network):
    result, _ = twin
    trips = io.read_trips(result.trips_file).merge(
        truth[["trip_id", "abnormal", "route_length_m"]], on="trip_id")
    abnormal = trips[trips["abnormal"] != ""]
    assert len(abnormal) == result.n_abnormal >= result.spec.min_abnormal
    assert set(abnormal["abnormal"]) == {"clock", "fast"}
    fast = abnormal[abnormal["abnormal"] == "fast"]
    edge_sum = fast["edges"].map(lambda e: network.edges.loc[e, "length_m"].sum())
    for length in (edge_sum, fast["route_length_m"]):
        assert (length / (fast["arrival_s"] - fast["depart_s"]) > FAST_LIMIT_MPS).all()
    # GPS drift moves the exit times with the trip; a clock that runs back leaves one edge too late
    assert fast["exit_times_s"].map(lambda t: bool(np.all(np.diff(t) >= 0))).all()
    assert np.allclose(fast["exit_times_s"].map(lambda t: t[-1]), fast["arrival_s"])
    clock = abnormal[abnormal["abnormal"] == "clock"]
    assert clock["exit_times_s"].map(lambda t: bool(np.any(np.diff(t) < -1.0))).all()
    # cleaning drops exactly the abnormal trips as implausible; the slow ones it keeps are queued
    cleaned = clean_trips(trips, network.edges, network.successors)
    implausible = cleaned.dropped[cleaned.dropped["reason"].isin(IMPLAUSIBLE_REASONS)]
    assert set(implausible["trip_id"]) == set(abnormal["trip_id"])
    assert set(cleaned.slow["trip_id"]).isdisjoint(abnormal["trip_id"])
    # The truth marks every probe the 5/100 mph rule flags, abnormal or merely congested.
    observed = io.read_trips(result.trips_file)
    speed = (observed["edges"].map(lambda e: network.edges.loc[e, "length_m"].sum())
             / (observed["arrival_s"] - observed["depart_s"]).clip(lower=1e-9))
    outside = (speed < SLOW_LIMIT_MPS) | (speed > FAST_LIMIT_MPS)
    marked = observed[["trip_id"]].merge(truth[["trip_id", "outside_speed_limits"]], on="trip_id")
    assert (marked["outside_speed_limits"].to_numpy() == outside.to_numpy()).all()
    assert truth.loc[truth["abnormal"] == "fast", "outside_speed_limits"].all()


def test_counts_are_the_true_entry_counts(twin):
    result, _ = twin
    n_days = result.spec.n_days
    counts = io.read_counts(result.counts_file)
    link_flow = pd.read_parquet(result.truth_dir / "link_flow.parquet")
    within_day = link_flow[link_flow["begin_s"] < 86_400]
    day_total = within_day.groupby(["edge_id", "begin_s"])["entries"].sum()
    windows = pd.MultiIndex.from_frame(counts[["edge_id", "begin_s"]])
    expected = day_total.reindex(windows, fill_value=0)
    assert np.allclose(counts["count"].to_numpy(), expected.to_numpy() / n_days)
    assert counts["count"].sum() > 0

    # Every vehicle of the route files enters each edge of its route once (no rerouting).
    in_routes: Counter[str] = Counter()
    for day in range(n_days):
        for route in ET.parse(result.truth_dir / "routes" / f"day{day}.rou.xml").iter("route"):
            in_routes.update(route.get("edges").split())
    all_hours = link_flow.groupby("edge_id")["entries"].sum()
    for edge in counts["edge_id"].unique():
        assert all_hours[edge] == in_routes[edge]

    # The probes' own (unaltered) entries never exceed the true counts.
    probes = io.read_trips(result.trips_file)
    true_trips = pd.read_parquet(result.truth_dir / "trips.parquet")
    probes = probes[~probes["trip_id"].isin(true_trips.query("abnormal != ''")["trip_id"])]
    # a probe's trip starts at its scheduled departure; it entered its first edge at the insertion
    inserted = probes["trip_id"].map(true_trips.dropna(subset=["trip_id"]).set_index("trip_id")["depart_s"])
    for edge, group in counts.groupby("edge_id"):
        entries = []
        for edges, exits, depart in zip(probes["edges"], probes["exit_times_s"], inserted,
                                        strict=True):
            entry = [depart, *exits[:-1]]
            entries += [entry[i] for i, e in enumerate(edges) if e == edge]
        hours = np.bincount((np.asarray(entries) // 3600).astype(int), minlength=25)[:24]
        assert (hours <= group["count"].to_numpy() * n_days + 1e-9).all()


def test_path_flows_sum_to_od_flows(twin, spec):
    truth_dir = twin[0].truth_dir
    path_flow = pd.read_parquet(truth_dir / "path_flow.parquet")
    od_flow = pd.read_parquet(truth_dir / "od_flow.parquet")
    keys = ["interval", "origin_zone", "destination_zone"]
    summed = path_flow.groupby(keys)[["trips", "trips_realised"]].sum()
    joined = od_flow.set_index(keys)[["trips", "trips_realised"]].join(summed, rsuffix="_paths")
    assert np.allclose(joined["trips"], joined["trips_paths"])
    assert np.allclose(joined["trips_realised"], joined["trips_realised_paths"])
    assert od_flow["trips"].sum() == pytest.approx(spec.trips_per_day)
    assert (od_flow["origin_zone"] != od_flow["destination_zone"]).all()
    # Realised trips per day are the truth trip table's, path by path.
    truth = pd.read_parquet(truth_dir / "trips.parquet")
    per_path = truth.groupby("path_id").size() / spec.n_days
    realised = path_flow.groupby("path_id")["trips_realised"].sum()
    assert np.allclose(realised.reindex(per_path.index), per_path)
    # Each OD edge pair has 1-3 distinct routes whose shares within the pair add up.
    pairs = path_flow.drop_duplicates("path_id").groupby(["origin_edge", "destination_edge"])
    assert pairs.size().between(1, spec.max_routes_per_pair).all()
    assert pairs["edges"].apply(lambda r: len({tuple(x) for x in r}) == len(r)).all()


def test_truth_tables(twin, truth, spec):
    result, messages = twin
    assert len(truth) == result.n_vehicles
    assert truth["arrived"].mean() >= 0.99
    assert sorted(truth["date"].unique()) == spec.dates()
    assert all(d.weekday() < 5 for d in spec.dates())
    zones = pd.read_parquet(result.truth_dir / "zones.parquet")
    assert zones["zone"].nunique() == spec.n_zones
    assert zones["is_access"].sum() <= spec.n_zones * spec.access_edges_per_zone
    congestion = result.congestion
    assert [i["begin_h"] for i in congestion["intervals"]] == [0, 7, 10, 15, 19, 22]
    assert congestion["ratio_am_peak_to_midday"] > 0
    assert len(congestion["days"]) == spec.n_days
    assert any("day 2/2" in m for m in messages)


def test_route_files_load_in_sumo(twin):
    result = twin[0]
    route_file = result.truth_dir / "routes" / "day0.rou.xml"
    vehicles = list(ET.parse(route_file).getroot().iter("vehicle"))
    departs = [float(v.get("depart")) for v in vehicles]
    assert departs == sorted(departs)
    assert all(v.get("type") is None for v in vehicles)
    out = subprocess.run(
        [sumo_binary(), "--net-file", str(result.network_file), "--route-files", str(route_file),
         "--mesosim", "true", "--end", "3600", "--no-step-log", "true", "--no-warnings", "true"],
        capture_output=True, text=True, timeout=60, check=False,
    )
    assert out.returncode == 0, out.stderr
    assert "Error" not in out.stderr


def test_same_seed_same_twin(twin, spec, tmp_path):
    result, _ = twin
    build_twin(spec, tmp_path)
    for name in ["input/trips.parquet", "input/counts.parquet", "truth/trips.parquet",
                 "truth/path_flow.parquet", "truth/link_flow.parquet"]:
        pd.testing.assert_frame_equal(pd.read_parquet(result.out_dir / name),
                                      pd.read_parquet(tmp_path / name))
    for day in range(spec.n_days):
        route = f"truth/routes/day{day}.rou.xml"
        assert (result.out_dir / route).read_bytes() == (tmp_path / route).read_bytes()


def test_spec_rejects_parameters_outside_their_bounds():
    with pytest.raises(ValueError, match="outside its bounds"):
        TwinSpec.small(true_parameters={"meso_tauff": 9.0})
    with pytest.raises(ValueError):
        TwinSpec.small(n_days=0)


def test_dates_skip_weekends():
    import datetime as dt

    dates = TwinSpec.small(n_days=6, start_date=dt.date(2024, 3, 7)).dates()
    assert [d.isoformat() for d in dates] == [
        "2024-03-07", "2024-03-08", "2024-03-11", "2024-03-12", "2024-03-13", "2024-03-14"]


def test_probe_probability_over_represents_long_trips_and_keeps_the_rate():
    import numpy as np

    from twincity.twin import probe_probability

    rng = np.random.default_rng(0)
    length = rng.lognormal(7.0, 0.6, 5000)
    eligible = np.ones(length.size, dtype=bool)
    eligible[:50] = False
    uniform = probe_probability(length, eligible, 0.075)
    assert (uniform[eligible] == 0.075).all() and (uniform[~eligible] == 0).all()
    for bias in (1.0, 2.0):
        chance = probe_probability(length, eligible, 0.075, bias)
        assert chance[eligible].mean() == pytest.approx(0.075)
        assert (chance[~eligible] == 0).all() and chance.max() <= 1.0
        longest, shortest = np.argmax(np.where(eligible, length, 0)), np.argmin(np.where(eligible, length, np.inf))
        assert chance[longest] > 10 * chance[shortest]
    # a rate so high that long trips are certain: capped at 1, the rest share the remainder
    capped = probe_probability(length, eligible, 0.6, 3.0)
    assert capped.max() == 1.0 and capped[eligible].mean() == pytest.approx(0.6)


def test_probe_seed_draws_other_probes_from_the_same_city(twin, spec, tmp_path):
    result, _ = twin
    other_spec = spec.model_copy(update={"probe_seed": spec.seed + 1})
    build_twin(other_spec, tmp_path, day_cache=tmp_path / "days")
    # The same city: every vehicle drove the same trip on every day, and the counts agree.
    columns = ["day", "vehicle_id", "path_id", "depart_s", "arrival_s", "arrived"]
    pd.testing.assert_frame_equal(pd.read_parquet(result.out_dir / "truth/trips.parquet", columns=columns),
                                  pd.read_parquet(tmp_path / "truth/trips.parquet", columns=columns))
    pd.testing.assert_frame_equal(pd.read_parquet(result.out_dir / "input/counts.parquet"),
                                  pd.read_parquet(tmp_path / "input/counts.parquet"))
    # Other probes, at the same rate.
    first = pd.read_parquet(result.out_dir / "input/trips.parquet")
    other = pd.read_parquet(tmp_path / "input/trips.parquet")
    shared = set(first["trip_id"]) & set(other["trip_id"])
    assert len(shared) < 0.5 * len(first)
    assert len(other) == pytest.approx(len(first), rel=0.15)
    # Built again from the day cache: no SUMO run, the same twin file for file.
    messages: list[str] = []
    build_twin(other_spec, tmp_path / "again", day_cache=tmp_path / "days", progress=messages.append)
    assert sum("from the day cache" in m for m in messages) == spec.n_days
    for name in ("truth/trips.parquet", "input/trips.parquet", "input/counts.parquet"):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / name).read_bytes(), name


# A small city near its cliff: the heaviest headways, signal and minor-road penalties. At
# 14,000 trips its weekdays 1-6 have 32, 21, 38, 36, 28 and 29 teleports.
_CLIFF = {"meso_tauff": 2.5, "meso_taufj": 2.5, "meso_taujf": 3.5, "meso_taujj": 3.0, "meso_tls_penalty": 2.0,
          "meso_minor_penalty": 10.0, "meso_junction_control": 1.0}


def _cliff_spec(max_teleports: int) -> TwinSpec:
    base = TwinSpec.small()
    return TwinSpec.small(trips_per_day=14_000.0, n_days=3, timeout_s=400.0, max_teleports=max_teleports,
                          true_parameters=dict(base.true_parameters) | _CLIFF)


def test_a_gridlocked_day_is_replaced_by_the_next_weekday(tmp_path):
    spec = _cliff_spec(37)  # the third weekday (38 teleports) is stopped as gridlocked
    messages: list[str] = []
    result = build_twin(spec, tmp_path, progress=messages.append, workers=2, day_cache=tmp_path / "days")
    calendar = spec.dates(4)
    dropped = result.congestion["dropped_days"]
    assert [(d["weekday"], d["date"]) for d in dropped] == [(2, calendar[2].isoformat())]
    assert dropped[0]["teleports"] > 37 and dropped[0]["not_arrived"] > 0
    assert any("gridlocked" in m and "weekday 4" in m for m in messages)
    # Three days kept, in weekday order, the fourth weekday in the third's place.
    truth = pd.read_parquet(tmp_path / "truth/trips.parquet", columns=["day", "date", "teleports"])
    kept = [calendar[0], calendar[1], calendar[3]]
    assert sorted(truth["date"].unique()) == kept
    assert truth.groupby("day")["date"].first().tolist() == kept
    assert json.loads((tmp_path / "truth/parameters.json").read_text())["dates"] == [d.isoformat() for d in kept]
    assert (truth.groupby("day")["teleports"].sum() <= 37).all()
    assert sorted(p.name for p in (tmp_path / "truth/routes").iterdir()) == [f"day{d}.rou.xml" for d in range(3)]
    # The third route file is the fourth weekday's demand (what the floors replay).
    vehicles = sum(1 for _ in ET.parse(tmp_path / "truth/routes/day2.rou.xml").getroot().iter("vehicle"))
    assert vehicles == (truth["day"] == 2).sum()
    # Again from the day cache, the gridlocked day included: no SUMO run, the same twin.
    again: list[str] = []
    build_twin(spec, tmp_path / "again", progress=again.append, day_cache=tmp_path / "days")
    assert sum("from the day cache" in m for m in again) == 4
    assert ((tmp_path / "again/truth/trips.parquet").read_bytes() == (tmp_path / "truth/trips.parquet").read_bytes())


def test_too_many_gridlocked_days_fail_with_what_to_change(tmp_path):
    spec = _cliff_spec(30)  # weekdays 1 and 3 (32 and 38 teleports): two of three, one may drop
    with pytest.raises(SimulationError, match=r"2 twin days gridlocked.*lower trips_per_day \(14,000\)"):
        build_twin(spec, tmp_path, workers=2)


def test_a_cached_day_holds_only_under_the_limit_it_ran_with():
    trips = pd.DataFrame({"teleports": [3, 2]})
    assert _cached_day_holds(trips, {"gridlocked": 0.0}, None)
    assert _cached_day_holds(trips, {"gridlocked": 0.0}, 5)
    assert not _cached_day_holds(trips, {"gridlocked": 0.0}, 4)  # a run with this limit would have stopped
    assert _cached_day_holds(trips, {"gridlocked": 1.0, "max_teleports": 4}, 4)
    assert not _cached_day_holds(trips, {"gridlocked": 1.0, "max_teleports": 4}, 10)
    assert not _cached_day_holds(trips, {"gridlocked": 1.0, "max_teleports": 4}, None)
