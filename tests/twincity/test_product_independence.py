"""The twin city is test data: the product neither imports it nor carries it in its cache keys.

An edit to ``twincity/`` must leave a real city's cached stages valid, so the code version
a cache key carries does not hash it, and calibrating a real city never imports it. The
edits are made to a copy of the source tree, never to the package in place.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from calibration._errors import InputError
from calibration.config import RunConfig, load_config
from calibration.preflight import check_run
from tasks.caching import code_version, source_digest

ROOT = Path(__file__).resolve().parents[2]

# Run in the copied tree: load every module of the product, as `trajcal calibrate` and the
# deployments do; print the code version, the cache key of a demand stage as a run computes
# it, and which twin modules got imported.
_KEY_SCRIPT = """
import importlib, json, pkgutil, sys
from pathlib import Path
from types import SimpleNamespace

import calibration, flows, tasks
import tasks.caching as caching
from calibration.config import CleaningConfig
from calibration.network import bundled_network

assert Path(caching.__file__).resolve().is_relative_to(Path(sys.argv[1]).resolve()), caching.__file__
for package in (calibration, tasks, flows):
    for module in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{module.name}")
context = SimpleNamespace(task=SimpleNamespace(name="clean_trips"))
key = caching.CONTENT_INPUTS.compute_key(context, {"network": bundled_network(), "config": CleaningConfig()}, {})
twin_modules = sorted(m for m in sys.modules if m.split(".")[0] == "twincity")
print(json.dumps({"code": caching.code_version(), "key": key, "twin_modules": twin_modules}))
"""


def _copy_tree(dest: Path) -> Path:
    for package in ("calibration", "tasks", "flows", "twincity"):
        shutil.copytree(ROOT / package, dest / package, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def _run_in(tree: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", _KEY_SCRIPT, str(tree)], cwd=tree, capture_output=True,
                          text=True, timeout=180, env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin",
                                                       "HOME": str(tree)})
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_an_edit_to_the_twin_package_keeps_a_real_citys_cache_keys(tmp_path):
    tree = _copy_tree(tmp_path / "src")
    before = _run_in(tree)
    assert before["code"] == code_version()  # the copy is the product as installed
    assert before["twin_modules"] == []  # calibrating a real city never imports the twin
    # an edit to the builder and a new module of the twin package
    builder = tree / "twincity" / "twin.py"
    builder.write_text(builder.read_text().replace("DEMO_SEED = 2", "DEMO_SEED = 3") + "\n# edited\n")
    (tree / "twincity" / "extra.py").write_text('"""A new twin helper."""\n')
    assert _run_in(tree) == before
    # the version does follow the product's own code
    core = tree / "calibration" / "cleaning.py"
    core.write_text(core.read_text() + "\n# edited\n")
    assert source_digest(tree) != before["code"]


def test_a_truth_dir_that_does_not_exist_is_an_error_naming_the_entry_and_the_folder(tmp_path):
    # checked before anything else of the run: the inputs need not exist for this
    (tmp_path / "config.yaml").write_text("trips: input/trips.parquet\ncounts: input/counts.parquet\n"
                                          "network: input/network.net.xml\ntruth_dir: truht\n")
    config = load_config(tmp_path / "config.yaml")
    assert config.truth_dir == tmp_path / "truht"  # relative to the configuration file, as the inputs
    with pytest.raises(InputError, match=r"^truth_dir: the folder \S*truht does not exist") as err:
        check_run(config)
    assert str(tmp_path / "truht") in str(err.value) and "remove the entry" in str(err.value)
    (tmp_path / "truht").mkdir()
    with pytest.raises(InputError, match=r"^truth_dir: \S*truht holds no parameters.json"):
        check_run(config)


def test_a_real_citys_configuration_has_no_truth():
    config = RunConfig(trips=Path("t.parquet"), counts=Path("c.parquet"), network=Path("n.net.xml"))
    assert config.truth_dir is None
    assert "truth_dir" in RunConfig.model_json_schema()["properties"]
    assert "no floors" in RunConfig.model_fields["truth_dir"].description
