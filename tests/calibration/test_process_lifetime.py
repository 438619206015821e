"""Child processes end with trajcal whatever kills it; a killed run's work folders are swept at the next start."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from calibration.simulation import WORK_DIR_PREFIX, ending_with_parent, sweep_stale_work_dirs

ROOT = Path(__file__).resolve().parents[2]

# A parent that starts a long child the way the SUMO adapter does (from a thread of its own,
# which waits for it), prints the child's id, and waits.
PARENT = """
import subprocess, sys, threading, time
from calibration.simulation import ending_with_parent
def run():
    child = subprocess.Popen(ending_with_parent(["sleep", "60"]), start_new_session=True)
    print(child.pid, flush=True)
    child.wait()
threading.Thread(target=run, daemon=True).start()
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_child_dies_with_its_sigkilled_parent():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child), "the child outlived its killed parent"


def test_sweep_removes_the_work_folders_of_dead_processes_only(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f"{WORK_DIR_PREFIX}{dead.pid}-abc123"
    mine = tmp_path / f"{WORK_DIR_PREFIX}{os.getpid()}-def456"
    unnamed = tmp_path / f"{WORK_DIR_PREFIX}k2j4h5"  # another program's, or an older trajcal's
    for folder in (stale, mine, unnamed):
        folder.mkdir()
        (folder / "tripinfo.xml").write_text("<tripinfos/>")
    assert sweep_stale_work_dirs(tmp_path) == [stale]
    assert not stale.exists() and mine.exists() and unnamed.exists()


def test_the_wrapped_command_keeps_its_process_id_output_and_exit_code():
    # The wrapper execs the command in its place: a timeout's killpg and the caller's
    # return-code checks see the command itself.
    done = subprocess.run(ending_with_parent(["sh", "-c", "echo $$; exit 3"]), capture_output=True, text=True)
    assert done.returncode == 3
    assert done.stdout.strip().isdigit()
    child = subprocess.Popen(ending_with_parent(["sh", "-c", "echo $$"]), stdout=subprocess.PIPE, text=True)
    out, _ = child.communicate()
    assert int(out) == child.pid
