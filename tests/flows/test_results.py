"""The flows' typed results: frozen, importable (Prefect pickles them into its result storage), and the manifest."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import pytest

from calibration import io
from flows.demand import DemandFiles, DemandStages
from flows.weekly import WeeklyRun
from tasks.run_folder import RunManifest, RunOutputs


def _outputs(root: Path) -> RunOutputs:
    return RunOutputs(network=root / "network" / "network.net.xml", zones={"taz": root / "zones" / "zones.taz.xml"},
                      demand={"routes": root / "demand" / "demand.rou.xml"}, supply={}, evaluation={},
                      scenario=root / "scenario" / "scenario.sumocfg", report=root / "report.html")


@pytest.mark.parametrize("cls", [DemandFiles, DemandStages, RunOutputs, RunManifest, WeeklyRun])
def test_results_are_frozen_dataclasses_of_importable_modules(cls):
    assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen
    assert "<locals>" not in cls.__qualname__  # pickle finds the class by module and name


def test_results_round_trip_through_pickle_and_cannot_be_changed(tmp_path):
    manifest = RunManifest(city="lyon", finished_at="2024-03-11T03:00:00+00:00", code_version="abc",
                           network={"edges": 3, "file": "net.xml"}, trips={"observed": 10, "days": 1},
                           counts={"rows": 4, "links": 2}, outputs=_outputs(tmp_path))
    week = WeeklyRun(week="2024-W10", output_dir=tmp_path, changes={"json": tmp_path / "changes.json"},
                     current={"week": "2024-W10"})
    for result in (manifest, week, DemandFiles(tmp_path / "net.xml", {}, {})):
        assert pickle.loads(pickle.dumps(result)) == result
    with pytest.raises(dataclasses.FrozenInstanceError):
        manifest.city = "paris"  # type: ignore[misc]


def test_the_manifest_record_is_the_json_document(tmp_path):
    manifest = RunManifest(city="lyon", finished_at="now", code_version="abc", network={"edges": 3, "file": "n"},
                           trips={"observed": 10, "days": 1}, counts={"rows": 4, "links": 2},
                           outputs=_outputs(tmp_path))
    written = json.loads(io.write_json(tmp_path / "manifest.json", manifest.record()).read_text())
    assert list(written) == ["city", "finished_at", "code_version", "network", "trips", "counts", "outputs"]
    assert list(written["outputs"]) == ["network", "zones", "demand", "supply", "evaluation", "scenario", "report"]
    assert written["outputs"]["demand"]["routes"] == str(tmp_path / "demand" / "demand.rou.xml")
    assert dataclasses.replace(manifest, outputs=None).record()["outputs"] == {}
