"""Bad input stops `trajcal validate` and `trajcal calibrate` before anything is written.

Each case is one kind of bad input on the small twin. Both commands must end with exit
code 2 and one line naming the user's file (and the row or column where there is one)
as the last line on stderr, print no traceback, and leave neither the output folder nor
the cache folder behind. Most cases run the command line in this process (the checks
come before Prefect starts, so a case costs milliseconds); a few run it as a real
process, the way a modeller does.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from flows.cli import main

pytestmark = pytest.mark.sumo  # the small twin is simulated once per session

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Case:
    """One kind of bad input: what is changed, which file the error must name, what it must say."""

    id: str
    names: str  # "config", "trips", "counts", "network", "output_dir" or "result_storage"
    expect: str  # a regular expression the last stderr line must match
    config: dict = field(default_factory=dict)  # keys merged into the twin's configuration
    trips: Callable[[pd.DataFrame], pd.DataFrame] | None = None
    counts: Callable[[pd.DataFrame], pd.DataFrame] | None = None
    network: Callable[[Path, Path], None] | None = None  # (twin network, bad file to write)
    config_text: str | None = None  # the YAML file's text as it stands (replaces the config)
    setup: Callable[[Path], dict] | None = None  # (case folder) → configuration keys


def _at(df: pd.DataFrame, column: str, value, row: int = 0) -> pd.DataFrame:
    df = df.copy()
    df[column] = df[column].astype(object)
    df.at[row, column] = value
    return df


def _exits(df: pd.DataFrame, change: Callable[[np.ndarray], np.ndarray], row: int = 0) -> pd.DataFrame:
    df = df.copy()
    df["exit_times_s"] = df["exit_times_s"].astype(object)
    df.at[row, "exit_times_s"] = list(change(np.asarray(df.at[row, "exit_times_s"], dtype=float)))
    return df


def _file_in_way(name: str) -> Callable[[Path], dict]:
    def setup(folder: Path) -> dict:
        (folder / "a-file").write_text("not a folder\n")
        return {name: str(folder / "a-file" / "sub")}
    return setup


def _output_is_file(folder: Path) -> dict:
    (folder / "run").write_text("a file where the output folder goes\n")
    return {}


def _network_text(text: str, *, gz: bool = False) -> Callable[[Path, Path], None]:
    def write(_: Path, bad: Path) -> None:
        data = text.encode()
        bad.write_bytes(gzip.compress(data) if gz else data)
    return write


def _truncated(net: Path, bad: Path) -> None:
    bad.write_bytes(net.read_bytes()[: net.stat().st_size // 3])


def _random_bytes(_: Path, bad: Path) -> None:
    bad.write_bytes(np.random.default_rng(0).bytes(200_000))


def _folder(_: Path, bad: Path) -> None:
    bad.mkdir()


def _gzip_junk(_: Path, bad: Path) -> None:
    bad.write_bytes(b"\x1f\x8b" + np.random.default_rng(1).bytes(5000))


ROW0 = r"row 0 \(trip_id='[^']+'\)"
COUNT_ROW = r"row \d+ \(edge_id='[^']+'\)"

CASES = [
    # --- the configuration file -------------------------------------------------------------
    Case("config-yaml-syntax", "config", r"is not valid YAML", config_text="trips: [unclosed\n"),
    Case("config-not-a-mapping", "config", r"must be a mapping", config_text="- trips\n- counts\n"),
    Case("config-unknown-key", "config", r"trip_file: unknown key", config={"trip_file": "x.parquet"}),
    Case("config-misspelt-section-key", "config", r"zoning\.n_zone: unknown key", config={"zoning": {"n_zone": 4}}),
    Case("config-penetration-zero", "config", r"penetration_rate", config={"penetration_rate": 0}),
    Case("config-penetration-above-one", "config", r"penetration_rate", config={"penetration_rate": 1.5}),
    Case("config-rates-per-interval-length", "config", r"penetration_rate has 2 values",
         config={"penetration_rate": [0.1, 0.1]}),
    Case("config-intervals-gap", "config", r"intervals_h\[1\]",
         config={"intervals_h": [[0, 7], [8, 10], [10, 24]]}),
    Case("config-intervals-short-of-24", "config", r"must end at 24",
         config={"intervals_h": [[0, 7], [7, 10], [10, 20]]}),
    Case("config-zones-min-above-max", "config", r"n_zones_min \(9\) is greater than n_zones_max \(3\)",
         config={"zoning": {"n_zones_min": 9, "n_zones_max": 3}}),
    Case("config-negative-time-to-teleport", "config", r"simulation\.time_to_teleport_s",
         config={"simulation": {"time_to_teleport_s": -1}}),
    Case("config-speed-bounds-crossed", "config", r"min_speed_mph \(50\) must be below max_speed_mph \(20\)",
         config={"cleaning": {"min_speed_mph": 50, "max_speed_mph": 20}}),
    Case("config-unknown-supply-parameter", "config", r"unknown supply parameter",
         config={"supply": {"parameters": ["meso_tauff", "warp_speed"]}}),
    Case("config-zero-iterations", "config", r"supply\.max_iter", config={"supply": {"max_iter": 0}}),
    Case("config-dask-without-address", "config", r"dask_address", config={"simulation": {"task_runner": "dask"}}),
    Case("config-city-with-slash", "config", r"city", config={"city": "berlin/adlershof"}),
    # --- the network --------------------------------------------------------------------------
    Case("network-missing", "network", r"does not exist", config={"network": "no-such.net.xml"}),
    Case("network-is-a-folder", "network", r"is not a file", network=_folder),
    Case("network-random-bytes", "network", r"not readable XML", network=_random_bytes),
    Case("network-gzip-junk", "network", r"not readable XML", network=_gzip_junk),
    Case("network-empty-file", "network", r"not readable XML|no XML element", network=_network_text("")),
    Case("network-xml-not-a-network", "network", r"root element is <routes>, expected <net>",
         network=_network_text('<?xml version="1.0"?>\n<routes><vehicle id="v"/></routes>\n')),
    Case("network-osm-named-net", "network", r"root element is <osm>.*\.osm",
         network=_network_text('<?xml version="1.0"?><osm version="0.6"><node id="1"/></osm>')),
    Case("network-gzipped-not-a-network", "network", r"root element is <additional>",
         network=_network_text("<additional/>", gz=True)),
    Case("network-net-without-location", "network", r"not a readable SUMO network",
         network=_network_text('<?xml version="1.0"?><net version="1.20"><edge id="e"/></net>')),
    Case("network-truncated", "network", r"not a readable SUMO network", network=_truncated),
    # --- the trips ----------------------------------------------------------------------------
    Case("trips-missing", "trips", r"does not exist", config={"trips": "no-such-trips.parquet"}),
    Case("trips-not-parquet", "trips", r"not a readable Parquet file",
         setup=lambda f: ((f / "trips.csv.parquet").write_text("trip_id,date\n"),
                          {"trips": str(f / "trips.csv.parquet")})[1]),
    Case("trips-missing-column", "trips", r"missing column\(s\) \['arrival_s'\]",
         trips=lambda df: df.drop(columns="arrival_s")),
    Case("trips-wrong-type", "trips", r"column 'depart_s' has type", trips=lambda df: df.assign(
        depart_s=df["depart_s"].astype(str))),
    Case("trips-empty", "trips", r"trips table is empty", trips=lambda df: df.iloc[:0]),
    Case("trips-duplicate-id", "trips", r"duplicate trip_id: row 1", trips=lambda df: df.assign(
        trip_id=[df["trip_id"].iloc[0]] * len(df))),
    Case("trips-null-arrival", "trips", r"column 'arrival_s' has missing values: " + ROW0,
         trips=lambda df: _at(df, "arrival_s", None)),
    Case("trips-arrival-before-departure", "trips", r"arrival_s before depart_s: " + ROW0,
         trips=lambda df: _at(df, "arrival_s", float(df["depart_s"].iloc[0]) - 60)),
    Case("trips-infinite-departure", "trips", r"'depart_s' must hold finite seconds since midnight: " + ROW0,
         trips=lambda df: _at(df, "depart_s", -np.inf)),
    Case("trips-infinite-arrival", "trips", r"'arrival_s' must hold finite seconds since midnight: " + ROW0,
         trips=lambda df: _at(df, "arrival_s", np.inf)),
    Case("trips-arrival-1e9", "trips", r"arrival_s at or after 172800 s.*" + ROW0,
         trips=lambda df: _at(df, "arrival_s", 1e9)),
    Case("trips-departure-after-midnight", "trips", r"depart_s outside \[0, 86400\).*" + ROW0,
         trips=lambda df: _at(_at(df, "arrival_s", 91_000.0), "depart_s", 90_000.0)),
    Case("trips-unknown-edge", "trips", ROW0 + r" uses edge 'no-such-edge'",
         trips=lambda df: _at(df, "edges", ["no-such-edge"])),
    Case("trips-empty-route", "trips", r"empty 'edges' list: " + ROW0, trips=lambda df: _at(df, "edges", [])),
    Case("trips-exit-times-length", "trips", r"'exit_times_s' must hold one time per edge: " + ROW0,
         trips=lambda df: _exits(df, lambda t: t[:1])),
    # in reverse driving order (one trip's step back is cleaning's to drop, not an input error)
    Case("trips-exit-times-reversed", "trips", r"'exit_times_s' decrease along the route in \d+% of the trips.*: "
         + r"row \d+ \(trip_id='[^']+'\)", trips=lambda df: df.assign(exit_times_s=df["exit_times_s"].map(
             lambda t: list(reversed(t))))),
    Case("trips-exit-times-infinite", "trips", r"'exit_times_s' must hold finite seconds.*" + ROW0,
         trips=lambda df: _exits(df, lambda t: np.r_[t[:-1], np.inf])),
    Case("trips-latitude-1000", "trips", r"'origin_lat' must be a latitude in \[-90, 90\].*" + ROW0,
         trips=lambda df: _at(df, "origin_lat", 1000.0)),
    Case("trips-longitude-off-earth", "trips", r"'destination_lon' must be a longitude.*" + ROW0,
         trips=lambda df: _at(df, "destination_lon", -540.0)),
    Case("trips-lon-lat-swapped", "trips", r"origin_lon/origin_lat lie more than 0.1° outside the network.*swapped",
         trips=lambda df: df.assign(origin_lon=df["origin_lat"], origin_lat=df["origin_lon"])),
    # --- the counts ---------------------------------------------------------------------------
    Case("counts-missing", "counts", r"does not exist", config={"counts": "no-such-counts.parquet"}),
    Case("counts-missing-column", "counts", r"missing column\(s\) \['count'\]",
         counts=lambda df: df.drop(columns="count")),
    Case("counts-empty", "counts", r"counts table is empty", counts=lambda df: df.iloc[:0]),
    Case("counts-negative", "counts", r"negative count: row 0 \(edge_id=", counts=lambda df: _at(df, "count", -5.0)),
    Case("counts-infinite", "counts", r"column 'count' must hold finite numbers: row 0",
         counts=lambda df: _at(df, "count", np.inf)),
    Case("counts-end-before-begin", "counts", r"end_s not after begin_s: row 0",
         counts=lambda df: _at(df, "end_s", 0.0)),
    Case("counts-window-beyond-day", "counts", r"window outside the day .*row 0",
         counts=lambda df: _at(df, "end_s", 100_000.0)),
    Case("counts-unknown-edge", "counts", r"edge_id is not a drivable edge of the network: row 0",
         counts=lambda df: _at(df, "edge_id", "no-such-edge")),
    Case("counts-overlapping-windows", "counts", r"count window overlaps an earlier window.*" + COUNT_ROW,
         counts=lambda df: _at(df, "begin_s", float(df["begin_s"].iloc[1]) - 1800, row=1)),
    Case("counts-negative-weight", "counts", r"negative weight: row 0", counts=lambda df: _at(df, "weight", -1.0)),
    # --- folders ------------------------------------------------------------------------------
    Case("output-dir-under-a-file", "output_dir", r"lies under .*a-file, which is a file, not a folder",
         setup=_file_in_way("output_dir")),
    Case("result-storage-under-a-file", "result_storage", r"result_storage .* which is a file, not a folder",
         setup=_file_in_way("result_storage")),
    Case("output-dir-is-a-file", "output_dir", r"output_dir .*run is a file, not a folder", setup=_output_is_file),
]


@pytest.fixture(scope="session")
def twin_tables(small_twin):
    """The small twin's inputs, read once: (trips, counts, network file)."""
    # plain Python lists in the list columns, so that a case can replace one cell
    table = pq.read_table(small_twin / "input" / "trips.parquet")
    trips = pd.DataFrame(table.to_pylist(), columns=table.column_names)
    counts = pq.read_table(small_twin / "input" / "counts.parquet").to_pandas()
    return trips, counts, small_twin / "input" / "network.net.xml"


@pytest.fixture(scope="session")
def bad_inputs(tmp_path_factory, small_twin, twin_tables):
    """Every case's bad files, written once: case id → folder holding them and its configuration."""
    trips, counts, net = twin_tables
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    base = {"penetration_rate": spec["penetration_rate"], "seed": spec["seed"], "city": "adlershof-twin"}
    root = tmp_path_factory.mktemp("bad-inputs")
    made = {}
    for case in CASES:
        folder = root / case.id
        folder.mkdir()
        raw = dict(base) | {"trips": str(small_twin / "input" / "trips.parquet"),
                            "counts": str(small_twin / "input" / "counts.parquet"), "network": str(net),
                            "output_dir": str(folder / "run"), "result_storage": str(folder / "cache")}
        if case.trips is not None:
            pq.write_table(pa.Table.from_pandas(case.trips(trips), preserve_index=False), folder / "trips.parquet")
            raw["trips"] = str(folder / "trips.parquet")
        if case.counts is not None:
            pq.write_table(pa.Table.from_pandas(case.counts(counts), preserve_index=False),
                           folder / "counts.parquet")
            raw["counts"] = str(folder / "counts.parquet")
        if case.network is not None:
            suffix = ".net.xml.gz" if "gz" in case.id else ".net.xml"
            case.network(net, folder / f"network{suffix}")
            raw["network"] = str(folder / f"network{suffix}")
        if case.setup is not None:
            raw |= case.setup(folder)
        for key, value in case.config.items():
            raw[key] = (raw.get(key) or {}) | value if isinstance(value, dict) else value
        config = folder / "config.yaml"
        config.write_text(case.config_text if case.config_text is not None else yaml.safe_dump(raw))
        made[case.id] = (folder, config, raw)
    return made


def _named_path(case: Case, folder: Path, config: Path, raw: dict) -> str:
    """The user's path the error must name."""
    if case.names == "config":
        return str(config) if case.config_text is None else config.name
    if case.names in ("trips", "counts", "network"):
        value = Path(raw[case.names])
        return str(value if value.is_absolute() else (config.parent / value).resolve())
    return str(Path(raw[case.names]).resolve())


def _assert_stopped_clean(case: Case, folder: Path, config: Path, raw: dict, rc: int, stderr: str) -> None:
    assert rc == 2, stderr
    assert "Traceback" not in stderr, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("trajcal: error: "), stderr
    assert _named_path(case, folder, config, raw) in last, last
    assert re.search(case.expect, last), (case.expect, last)
    assert not (folder / "cache").exists(), "the cache folder was created"
    run = folder / "run"
    assert not run.is_dir() or not any(run.iterdir()), "something was written into output_dir"
    if case.setup is not _output_is_file:
        assert not run.exists(), "the output folder was created"


def test_at_least_forty_kinds_of_bad_input():
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("command", ["validate", "calibrate"])
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_stops_before_anything_is_written(case, command, bad_inputs, capfd, monkeypatch):
    folder, config, raw = bad_inputs[case.id]
    monkeypatch.chdir(folder)  # a configuration given by a relative path is named as given
    argv = [command, "--config", str(config) if case.config_text is None else config.name]
    rc = main(argv)
    _assert_stopped_clean(case, folder, config, raw, rc, capfd.readouterr().err)


def test_debug_shows_the_traceback(bad_inputs, capfd):
    folder, config, _ = bad_inputs["network-xml-not-a-network"]
    with pytest.raises(Exception, match="root element is <routes>"):
        main(["--debug", "validate", "--config", str(config)])


REAL_PROCESS_CASES = ["network-xml-not-a-network", "trips-exit-times-reversed", "output-dir-under-a-file"]


@pytest.mark.parametrize("case_id", REAL_PROCESS_CASES)
def test_bad_input_in_a_real_process(case_id, bad_inputs, tmp_path):
    """As a modeller runs it: `trajcal calibrate` in a process of its own, Prefect imported and all."""
    case = next(c for c in CASES if c.id == case_id)
    folder, config, raw = bad_inputs[case_id]
    env = dict(os.environ, PREFECT_HOME=str(tmp_path / "prefect-home"), PYTHONPATH=str(ROOT))
    env.pop("PREFECT_API_URL", None)
    done = subprocess.run([sys.executable, "-m", "flows.cli", "calibrate", "--config", str(config)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    _assert_stopped_clean(case, folder, config, raw, done.returncode, done.stderr)
    assert not done.stdout.strip(), done.stdout


def test_validate_warns_of_a_link_counted_ten_times_too_high(small_twin, twin_tables, tmp_path, capfd):
    """Not an error (the run can go on) but a warning naming the link, before anything runs."""
    trips, counts, net = twin_tables
    edge = counts.groupby("edge_id")["count"].sum().idxmax()
    counts = counts.assign(count=counts["count"].where(counts["edge_id"] != edge, counts["count"] * 10))
    pq.write_table(pa.Table.from_pandas(counts, preserve_index=False), tmp_path / "counts.parquet")
    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump({
        "trips": str(small_twin / "input" / "trips.parquet"), "counts": str(tmp_path / "counts.parquet"),
        "network": str(net), "output_dir": str(tmp_path / "run"), "penetration_rate": spec["penetration_rate"]}))
    assert main(["validate", "--config", str(config)]) == 0
    captured = capfd.readouterr()
    warnings = [line for line in captured.err.splitlines() if line.startswith("trajcal: warning:")]
    assert len(warnings) == 1 and f"counted link {edge}:" in warnings[0], captured.err
    assert "1 warning(s) above" in captured.out
