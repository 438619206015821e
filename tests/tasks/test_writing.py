"""Writers come from the cache only while what they wrote is still there, unchanged; real Prefect runs."""

from __future__ import annotations

from pathlib import Path

import pytest
from prefect import flow

from calibration.config import RunConfig
from tasks.writing import RECEIPTS, output_key, writer

RUNS: list[str] = []  # one entry per time the writer's body ran


@writer()
def write_pair(value: str, out_dir: Path) -> dict[str, Path]:
    """Write two files, one of them in a subfolder and not returned."""
    RUNS.append(value)
    (out_dir / "sub").mkdir(parents=True, exist_ok=True)
    (out_dir / "sub" / "extra.txt").write_text(value * 2)
    main = out_dir / "main.txt"
    main.write_text(value)
    return {"main": main}


@pytest.fixture()
def run(prefect_harness, tmp_path):
    @flow(result_storage=tmp_path / "cache", persist_result=True)
    def writes(value: str, out_dir: Path) -> dict[str, Path]:
        return write_pair(value, out_dir)

    def call(value: str, out_dir: Path) -> int:
        before = len(RUNS)
        assert writes(value, out_dir) == {"main": out_dir / "main.txt"}
        assert (out_dir / "main.txt").read_text() == value
        assert (out_dir / "sub" / "extra.txt").read_text() == value * 2
        return len(RUNS) - before

    return call


def test_a_writer_is_cached_while_its_files_are_unchanged(run, tmp_path):
    out = tmp_path / "run"
    assert run("a", out) == 1
    assert (out / RECEIPTS / "write_pair.json").exists()
    assert run("a", out) == 0  # unchanged inputs and outputs: from the cache

    (out / "sub" / "extra.txt").unlink()  # a file it wrote but did not return, deleted
    assert run("a", out) == 1
    assert run("a", out) == 0

    (out / "main.txt").write_text("edited by hand")
    assert run("a", out) == 1  # an edited output is written again

    assert run("b", out) == 1  # other inputs
    assert run("a", out) == 1  # the first inputs again: the folder holds b's files, not a's
    assert run("a", tmp_path / "elsewhere") == 1  # another output folder

    for child in sorted(out.rglob("*"), reverse=True):  # the whole folder deleted, receipt and all
        child.unlink() if child.is_file() else child.rmdir()
    assert run("a", out) == 1


def test_output_locations_and_folders_count_by_path(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    config = RunConfig(trips=tmp_path / "t.parquet", counts=tmp_path / "c", network=tmp_path / "n",
                       output_dir=out)
    key = output_key("w", {"config": config, "out_dir": out}, ["out_dir"])
    (out / "report.html").write_text("written by the run")
    assert output_key("w", {"config": config, "out_dir": out}, ["out_dir"]) == key
    (tmp_path / "t.parquet").write_text("an input file counts by content")
    assert output_key("w", {"config": config, "out_dir": out}, ["out_dir"]) != key


def test_unkeyed_fields_leave_the_key_alone():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Screening:
        kept: tuple[str, ...]
        wall_time_s: float

    def key(screening: Screening) -> str:
        return output_key("w", {"screening": screening, "out_file": Path("r.html")}, ["out_file"],
                          unkeyed=["screening.wall_time_s"])

    assert key(Screening(("tauff",), 753.0)) == key(Screening(("tauff",), 0.4))
    assert key(Screening(("tauff",), 753.0)) != key(Screening(("tauff", "tls_penalty"), 753.0))


def test_a_writer_says_why_it_writes_again(run, tmp_path, caplog):
    import logging

    from tasks.writing import receipt_problem

    out = tmp_path / "run"
    receipt = out / RECEIPTS / "write_pair.json"
    key = output_key("write_pair", {"value": "a", "out_dir": out}, ["out_dir"])
    assert receipt_problem(receipt, key) == "it has not run on these outputs before"
    caplog.set_level(logging.INFO, logger="prefect.flow_runs")
    assert run("a", out) == 1
    assert "write_pair writes its outputs: it has not run on these outputs before" in caplog.text
    assert receipt_problem(receipt, key) is None
    assert receipt_problem(receipt, "another key") == "its inputs or trajcal's code changed since the last run"
    (out / "main.txt").write_text("edited by hand")
    assert receipt_problem(receipt, key) == f"{(out / 'main.txt').resolve()} changed since it was written"
    (out / "main.txt").write_text("a")
    (out / "sub" / "extra.txt").unlink()
    assert receipt_problem(receipt, key) == f"{(out / 'sub' / 'extra.txt').resolve()} is gone"
    receipt.write_text("{not json")
    assert "unreadable" in receipt_problem(receipt, key)
