"""A full disk: exit 2 naming the folder, and no half-written file, record or folder.

A small tmpfs stands for the full disk. Mounting one needs root (or a user namespace
that allows it); where the test cannot mount, it is skipped and says why.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from calibration import io
from calibration._errors import DiskFullError
from calibration.network import bundled_network
from calibration.scenario import write_scenario
from flows.cli import main
from tasks.caching import AtomicLocalFileSystem

ROOT = Path(__file__).resolve().parents[2]


@contextlib.contextmanager
def _tmpfs(path: Path, size_bytes: int) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs as a full disk here (`mount -t tmpfs` needs root): "
                    f"{done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, check=False)


@pytest.fixture()
def tmpfs(tmp_path):
    """Mount a tmpfs of the given size at a fresh folder; unmount it after the test."""
    with contextlib.ExitStack() as stack:
        yield lambda size_bytes, name="disk": stack.enter_context(_tmpfs(tmp_path / name, size_bytes))


def test_an_atomic_write_on_a_full_disk_names_the_folder_and_leaves_nothing(tmpfs):
    disk = tmpfs(256 * 1024)
    table = pd.DataFrame({"x": np.random.default_rng(0).random(200_000)})
    with pytest.raises(DiskFullError, match=f"no space left on the disk of {disk / 'out'}"):
        io.write_table(disk / "out" / "table.parquet", table)
    assert list((disk / "out").iterdir()) == []


def test_a_cache_record_on_a_full_disk_is_whole_or_absent(tmpfs):
    disk = tmpfs(256 * 1024)
    storage = AtomicLocalFileSystem(basepath=str(disk / "cache"))
    storage.write_path("small-record", b"x" * 1000)
    with pytest.raises(DiskFullError, match=str(disk / "cache")):
        storage.write_path("big-record", b"x" * 1_000_000)
    # no truncated or zero-byte record (Prefect's own writer left one per failed write)
    assert sorted(p.name for p in (disk / "cache").iterdir()) == ["small-record"]
    assert storage.read_path("small-record") == b"x" * 1000


@pytest.mark.sumo
def test_a_scenario_folder_on_a_full_disk_is_absent_not_half_written(tmpfs, route_file_factory):
    disk = tmpfs(3 * 1024 * 1024)  # less than the 5.4 MB network it copies
    with pytest.raises(DiskFullError, match=f"no space left on the disk of {disk}"):
        write_scenario(disk / "scenario", bundled_network(), route_file_factory(20), {})
    assert list(disk.iterdir()) == []  # no scenario folder, no network without its sumocfg, no .part


@pytest.mark.sumo
def test_calibrate_refuses_a_disk_too_small_before_writing(tmpfs, small_twin_config, capfd, tmp_path):
    disk = tmpfs(1024 * 1024)
    raw = small_twin_config.model_dump(mode="json") | {"output_dir": str(disk / "run"),
                                                      "result_storage": str(disk / "cache")}
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(raw))
    rc = main(["calibrate", "--config", str(config)])
    err = capfd.readouterr().err
    assert rc == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert f"not enough free disk for {disk / 'run'} and {disk / 'cache'}" in last, last
    assert list(disk.iterdir()) == []


@pytest.mark.slow
@pytest.mark.sumo
def test_calibrate_on_a_disk_that_fills_mid_run(tmpfs, small_twin_config, tmp_path):
    """The run passes the free-disk check, then fills the disk: exit 2 naming the folder, no half folder."""
    # The check asks for the known outputs (three network copies, the trips): ~19 MB here;
    # the run writes ~30 MB in all.
    disk = tmpfs(22 * 1024 * 1024)
    raw = small_twin_config.model_dump(mode="json") | {"output_dir": str(disk / "run"),
                                                      "result_storage": str(disk / "cache")}
    # SPSA as short as it goes: the disk fills after it, in the evaluation and scenario writes
    raw["supply"] |= {"parameters": ["meso_tauff"], "max_iter": 1, "tol": 0.0, "gain_replications": 1,
                      "replications": 1, "verify_replications": 0}
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(raw))
    env = dict(os.environ, PREFECT_HOME=str(tmp_path / "prefect-home"), PYTHONPATH=str(ROOT))
    env.pop("PREFECT_API_URL", None)
    done = subprocess.run([sys.executable, "-m", "flows.cli", "calibrate", "--config", str(config)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    last = done.stderr.strip().splitlines()[-1]
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "no space left on the disk of " + str(disk) in last, done.stderr[-3000:]
    # every file is whole or absent: no .part left, no scenario without its sumocfg
    assert not [p for p in disk.rglob("*.part")], list(disk.rglob("*.part"))
    scenario = disk / "run" / "scenario"
    assert not scenario.exists() or (scenario / "scenario.sumocfg").exists()
