"""Input contracts: every bad input gets a clear error, nothing half-written is left behind."""

from __future__ import annotations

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
        (lambda df: df.assign(depart_s=df["depart_s"].astype(str)), r"column 'depart_s' has type (large_)?string, expected double"),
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
