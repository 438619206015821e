"""The supply section of the configuration: who chooses the parameters SPSA calibrates."""

from __future__ import annotations

import pytest

from calibration._errors import ConfigError
from calibration.config import SupplyConfig, validate_config
from calibration.parameters import DEFAULT_PARAMETERS, PARAMETER_SPACE, screening_contexts


def _run(supply: dict) -> dict:
    return {"trips": "t.parquet", "counts": "c.parquet", "network": "n.net.xml", "supply": supply}


def test_by_default_the_screening_chooses_from_the_whole_space_but_rerouting():
    supply = validate_config(_run({})).supply
    assert supply.parameters is None and supply.screened
    rerouting = [n for n in PARAMETER_SPACE if n.startswith("rerouting_")]
    assert supply.calibrated_names() == [n for n in PARAMETER_SPACE if n not in rerouting]
    assert len(rerouting) == 3 and "speed_factor" in supply.calibrated_names()
    listed = validate_config(_run({"screening": {"parameters": ["meso_tauff", "rerouting_probability"]}})).supply
    assert listed.calibrated_names() == ["meso_tauff", "rerouting_probability"]
    assert supply.screening.method == "oat" and supply.screening.noise_replicates == 2


def test_a_listed_set_skips_the_screening_as_before():
    supply = validate_config(_run({"parameters": ["meso_tauff", "min_gap"]})).supply
    assert not supply.screened and supply.calibrated_names() == ["meso_tauff", "min_gap"]


def test_screening_switched_off_calibrates_the_papers_seven():
    supply = SupplyConfig(screening={"enabled": False})
    assert not supply.screened and supply.calibrated_names() == list(DEFAULT_PARAMETERS)


def test_screening_settings_are_checked_by_key():
    with pytest.raises(ConfigError, match=r"supply.screening.parameters: .*unknown supply parameter"):
        validate_config(_run({"screening": {"parameters": ["meso_tau"]}}))
    with pytest.raises(ConfigError, match="supply.screening.levels: .*even number of levels"):
        validate_config(_run({"screening": {"method": "morris", "levels": 5}}))
    with pytest.raises(ConfigError, match="supply.screening.method"):
        validate_config(_run({"screening": {"method": "sobol"}}))


def test_rerouting_details_are_screened_with_devices_fitted_only_when_the_probability_is_screened():
    names = ["rerouting_probability", "rerouting_period", "rerouting_adaptation_steps", "min_gap"]
    contexts = screening_contexts(names, {"rerouting_probability": 0.0})
    assert contexts == {"rerouting_period": {"rerouting_probability": 0.5},
                        "rerouting_adaptation_steps": {"rerouting_probability": 0.5}}
    assert screening_contexts(names, {"rerouting_probability": 0.3}) == {}  # devices already fitted
    assert screening_contexts(["rerouting_period"], {}) == {}  # the probability stays 0: nothing to screen at


def test_max_pair_ratio_is_off_by_default_and_needs_the_log_loss():
    assert validate_config(_run({})).supply.max_pair_ratio is None
    assert validate_config(_run({"max_pair_ratio": 2.0})).supply.max_pair_ratio == 2.0
    with pytest.raises(ConfigError, match="max_pair_ratio"):
        validate_config(_run({"max_pair_ratio": 2.0, "log_loss": False}))
    with pytest.raises(ConfigError, match="max_pair_ratio"):
        validate_config(_run({"max_pair_ratio": 1.0}))
