"""Input contracts: every bad input gets a clear error, nothing half-written is left behind."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from calibration import io
from calibration._errors import ConfigError, InputError
from calibration.config import load_config


@pytest.fixture()
def known(adlershof):
    return set(adlershof.edges.index)


def write(tmp_path, df, name="trips.parquet"):
    path = tmp_path / name
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), path)
    return path


def test_valid_trips_round_trip(tmp_path, trips_frame, known):
    path = io.write_trips(tmp_path / "trips.parquet", trips_frame)
    trips = io.read_trips(path, known_edges=known)
    assert len(trips) == len(trips_frame)
    assert pq.read_schema(path).field("date").type == pa.date32()
    assert list(trips["edges"].iloc[0]) == trips_frame["edges"].iloc[0]


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda df: df.drop(columns="arrival_s"), r"missing column\(s\) \['arrival_s'\]"),
        (lambda df: df.assign(depart_s=df["depart_s"].astype(str)),
         r"column 'depart_s' has type (large_)?string, expected double"),
        (lambda df: df.assign(arrival_s=df["depart_s"] - 10), r"arrival_s before depart_s: row 0 \(trip_id='t0'\)"),
        (lambda df: df.assign(trip_id=["t0"] * len(df)), r"duplicate trip_id: row 1 \(trip_id='t0'\)"),
        (lambda df: df.iloc[:0], r"trips table is empty"),
        (lambda df: df.assign(edges=[["no-such-edge"]] + list(df["edges"].iloc[1:])),
         r"row 0 \(trip_id='t0'\) uses edge 'no-such-edge', which is not a drivable edge"),
        (lambda df: df.assign(exit_times_s=[[1.0]] * len(df)), r"'exit_times_s' must hold one time per edge"),
        (lambda df: df.assign(edges=[[]] + list(df["edges"].iloc[1:])), r"empty 'edges' list: row 0"),
    ],
    ids=["missing-column", "wrong-type", "arrival-before-departure", "duplicate-id", "empty",
         "unknown-edge", "exit-times-length", "empty-route"],
)
def test_bad_trips_are_rejected_with_file_row_and_column(tmp_path, trips_frame, known, mutate, expected):
    path = write(tmp_path, mutate(trips_frame.copy()))
    with pytest.raises(InputError, match=expected) as info:
        io.read_trips(path, known_edges=known)
    assert str(path) in str(info.value)


def test_not_parquet_and_missing_file(tmp_path):
    bad = tmp_path / "trips.parquet"
    bad.write_text("trip_id,date\n")
    with pytest.raises(InputError, match="not a readable Parquet file"):
        io.read_trips(bad)
    with pytest.raises(InputError, match="does not exist"):
        io.read_trips(tmp_path / "nope.parquet")


def test_counts_contract(tmp_path, counts_frame, known):
    counts = io.read_counts(io.write_counts(tmp_path / "c.parquet", counts_frame), known_edges=known)
    assert (counts["weight"] == 1.0).all()
    unknown = counts_frame.assign(edge_id=["zzz"] + list(counts_frame["edge_id"].iloc[1:]))
    with pytest.raises(InputError, match=r"edge_id is not a drivable edge of the network: row 0 \(edge_id='zzz'\)"):
        io.read_counts(write(tmp_path, unknown, "c2.parquet"), known_edges=known)
    backwards = counts_frame.assign(end_s=counts_frame["begin_s"])
    with pytest.raises(InputError, match="end_s not after begin_s"):
        io.read_counts(write(tmp_path, backwards, "c3.parquet"))
    with pytest.raises(InputError, match="counts table is empty"):
        io.read_counts(write(tmp_path, counts_frame.iloc[:0], "c4.parquet"))


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out" / "table.parquet"
    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(target.parent.iterdir()) == []


def test_config_rejects_unknown_key_and_names_it(tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text("trips: t.parquet\ncounts: c.parquet\nnetwork: n.net.xml\nzoning:\n  n_zone: 5\n")
    with pytest.raises(ConfigError, match=r"zoning\.n_zone: unknown key"):
        load_config(cfg)


def test_config_resolves_relative_paths_and_checks_values(tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text("trips: input/t.parquet\ncounts: c.parquet\nnetwork: n.net.xml\npenetration_rate: 0.05\n")
    config = load_config(cfg)
    assert config.trips == (tmp_path / "input" / "t.parquet").resolve()
    assert config.penetration_rates() == [0.05] * 6
    cfg.write_text("trips: t\ncounts: c\nnetwork: n\npenetration_rate: 1.5\n")
    with pytest.raises(ConfigError, match="penetration_rate"):
        load_config(cfg)
    cfg.write_text("trips: t\ncounts: c\nnetwork: n\nintervals_h: [[0, 7], [8, 24]]\n")
    with pytest.raises(ConfigError, match="intervals_h"):
        load_config(cfg)
    cfg.write_text("trips: t\ncounts: c\nnetwork: n\nsupply:\n  parameters: [meso_tau]\n")
    with pytest.raises(ConfigError, match="unknown supply parameter"):
        load_config(cfg)


def test_trips_keep_arrow_backed_lists_and_every_stage_reads_them_as_lists(tmp_path, trips_frame, adlershof):
    """read_trips keeps edges and exit times in Arrow (memory, fast pickling); stages see no difference."""
    from calibration import cleaning, demand, network_update, paths, zoning
    from calibration.network import fill_trip_end_points
    from tasks.caching import stable_value

    arrow = io.read_trips(io.write_trips(tmp_path / "trips.parquet", trips_frame))
    assert isinstance(arrow["edges"].dtype, pd.ArrowDtype)
    assert isinstance(arrow["exit_times_s"].dtype, pd.ArrowDtype)
    lists = arrow.assign(edges=[list(v) for v in arrow["edges"]],
                         exit_times_s=[list(v) for v in arrow["exit_times_s"]])
    assert lists["edges"].tolist() == trips_frame["edges"].tolist()

    def stages(trips):
        kept = cleaning.clean_trips(trips, adlershof.edges, adlershof.successors, min_speed_mph=5,
                                    max_speed_mph=100).trips
        speeds = network_update.free_flow_speed_limits(kept, adlershof.edges, percentile=80,
                                                       min_observations=1).speeds
        ends = fill_trip_end_points(kept.drop(columns=[c for c in kept.columns if c.startswith(("origin", "dest"))]),
                                    adlershof)
        points = np.concatenate([ends[["origin_lon", "origin_lat"]].to_numpy(float),
                                 ends[["destination_lon", "destination_lat"]].to_numpy(float)])
        model = zoning.ZoneModel(3, random_state=0).fit(points)
        edge_zone = zoning.assign_edge_zones(adlershof.edges, ends, model)
        with_zones = ends.merge(zoning.trip_zones(ends, edge_zone), on="trip_id")
        path_set = paths.build_path_set(with_zones, adlershof.edges["length_m"])
        upsampled = demand.upsample_probes(kept, penetration_rates=[0.1], intervals_s=[(0.0, 86_400.0)])
        return kept, speeds, ends, edge_zone, path_set, upsampled

    a, b = stages(arrow), stages(lists)
    pd.testing.assert_frame_equal(a[0].drop(columns=["edges", "exit_times_s"]),
                                  b[0].drop(columns=["edges", "exit_times_s"]))
    pd.testing.assert_frame_equal(a[1], b[1])
    pd.testing.assert_frame_equal(a[2][["origin_lon", "origin_lat", "destination_lon", "destination_lat"]],
                                  b[2][["origin_lon", "origin_lat", "destination_lon", "destination_lat"]])
    pd.testing.assert_series_equal(a[3], b[3])
    pd.testing.assert_frame_equal(a[4].paths, b[4].paths)
    pd.testing.assert_series_equal(a[4].trip_path, b[4].trip_path)
    pd.testing.assert_frame_equal(a[5].vehicles, b[5].vehicles)
    assert all(isinstance(e, list) for e in a[5].vehicles["edges"])
    # cache keys follow the contents, not how Arrow happens to chunk them
    rechunked = arrow.assign(edges=pd.concat([arrow["edges"].iloc[:7], arrow["edges"].iloc[7:]]))
    assert stable_value(rechunked) == stable_value(arrow)
    assert stable_value(arrow) != stable_value(arrow.iloc[1:])
