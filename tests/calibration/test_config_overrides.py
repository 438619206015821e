"""Overrides laid over a configuration, and the deployments' parameters read from a city's file."""

from __future__ import annotations

import pytest
import yaml

from calibration._errors import ConfigError
from calibration.config import RunConfig, merge_settings, with_overrides


def _city(tmp_path, **settings):
    city = {"trips": "input/trips.parquet", "counts": "input/counts.parquet", "network": "input/network.net.xml",
            "city": "lyon", "penetration_rate": 0.15, "supply": {"max_iter": 3, "c": 0.04}, **settings}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(city))
    return tmp_path / "config.yaml"


def test_an_override_changes_one_key_and_keeps_the_rest_of_its_section(tmp_path):
    config = RunConfig(trips=tmp_path / "t", counts=tmp_path / "c", network=tmp_path / "n", penetration_rate=0.15,
                       supply={"max_iter": 3, "c": 0.04})
    changed = with_overrides(config, {"supply": {"max_iter": 5}})
    assert changed.supply.max_iter == 5 and changed.supply.c == 0.04 and changed.penetration_rate == 0.15
    assert with_overrides(config, {"penetration_rate": 0.2}).supply == config.supply
    assert with_overrides(config, None) is config
    with pytest.raises(ConfigError, match=r"supply\.max_iters: unknown key"):
        with_overrides(config, {"supply": {"max_iters": 5}})
    assert merge_settings({"a": {"b": 1, "c": 2}, "d": 1}, {"a": {"b": 3}, "d": {"x": 1}}) == {
        "a": {"b": 3, "c": 2}, "d": {"x": 1}}


def test_the_deployments_parameters_are_the_citys_file_with_absolute_paths(tmp_path):
    from flows.deploy import calibrate_parameters, weekly_parameters

    config = calibrate_parameters(_city(tmp_path))["config"]
    assert config["trips"] == str(tmp_path / "input" / "trips.parquet")
    assert config["output_dir"] == str(tmp_path / "run")  # not the repository's runs/latest
    assert config["result_storage"] == str(tmp_path / ".trajcal-cache")
    assert config["penetration_rate"] == 0.15 and config["supply"] == {"max_iter": 3, "c": 0.04}
    assert "seed" not in config  # not in the file: the form shows trajcal's default
    RunConfig.model_validate(config)
    week = weekly_parameters(_city(tmp_path), timezone="Europe/Paris", weeks=2)["config"]
    assert week["partitions_dir"] == str(tmp_path / "input" / "partitions")
    assert week["root_dir"] == str(tmp_path / "weeks") and week["weeks"] == 2
    assert week["supply"] == config["supply"] and week["city"] == "lyon"
    with pytest.raises(ConfigError, match="timezone"):
        weekly_parameters(_city(tmp_path), timezone="Europe/Lyon")
