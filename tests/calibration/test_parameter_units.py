"""Parameters as a modeller reads them: physical values with units, and why SPSA stopped."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from calibration import parameters as param_space
from calibration.supply import stop_reason


def test_values_print_in_their_units_not_as_spsas_normalised_position():
    names = ["meso_tauff", "min_gap", "speed_factor"]
    u = param_space.to_unit({"meso_tauff": 1.379, "min_gap": 2.31, "speed_factor": 0.9}, names)
    assert u[0] < 0.4  # SPSA's position, which the log used to print under the name
    text = param_space.format_values(param_space.from_unit(np.asarray(u), names))
    assert text == "meso_tauff=1.38 s, min_gap=2.31 m, speed_factor=0.9"
    assert param_space.format_values({"depart_lane": "best", "rerouting_adaptation_steps": 180}) == (
        "depart_lane=best, rerouting_adaptation_steps=180")


def test_the_stop_reason_says_early_or_at_max_iter():
    early = SimpleNamespace(status=0, nit=9, fun=1234.4, message="…")
    assert stop_reason(early, max_iter=25, tol=0.002, patience=3) == (
        "stopped after 9 of 25 iterations, converged: total travel time changed by less than 0.20% "
        "in 3 iteration(s) in a row (supply.tol, supply.patience, supply.min_iter); lowest loss L = 1,234 s²")
    at_max = SimpleNamespace(status=1, nit=25, fun=99.0, message="…")
    assert "reached supply.max_iter (25)" in stop_reason(at_max, max_iter=25)
