"""Known-answer tests for rounding path flows to whole vehicles (hierarchical largest remainder)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.rounding import round_path_flows


def test_single_od_known_answer():
    # Total 1.0 → one vehicle, to the largest remainder; the tie 0.4/0.4 goes to the earlier path.
    result = round_path_flows(np.array([0.4, 0.4, 0.2]), np.array([7, 7, 7]))

    assert result.vehicles.tolist() == [1, 0, 0]
    assert result.od_vehicles.to_dict() == {7: 1}
    assert result.rounding_error.max_abs_path_veh == pytest.approx(0.6)
    assert result.rounding_error.l1_veh == pytest.approx(0.6 + 0.4 + 0.2)
    assert result.rounding_error.total_change_veh == pytest.approx(0.0)


def test_interval_total_wins_over_rounding_each_od():
    # Three OD pairs at 0.5: rounding each gives 0 or 3, the interval total is round(1.5) = 2.
    result = round_path_flows(np.array([0.5, 0.5, 0.5]), np.array([0, 1, 2]))

    assert result.vehicles.sum() == 2
    assert result.vehicles.tolist() == [1, 1, 0]


def test_od_totals_follow_largest_remainders():
    flow = np.array([2.7, 0.2, 1.6, 0.45, 0.45, 3.0])
    od = np.array([0, 0, 1, 2, 2, 3])
    # OD totals 2.9, 1.6, 0.9, 3.0 → Σ = 8.4 → 8 vehicles: floors 2 + 1 + 0 + 3 = 6, the two
    # extra go to the largest fractional parts 0.9 (OD 0) and 0.9 (OD 2).
    result = round_path_flows(flow, od)

    assert result.od_vehicles.tolist() == [3, 1, 1, 3]
    assert result.vehicles.tolist() == [3, 0, 1, 1, 0, 3]


@pytest.mark.parametrize("seed", range(5))
def test_random_flows_keep_totals_within_one_vehicle(seed):
    rng = np.random.default_rng(seed)
    od = np.sort(rng.integers(0, 400, 1500))
    flow = rng.exponential(1.5, 1500) * (rng.random(1500) < 0.8)

    result = round_path_flows(flow, od)

    od_flow = pd.Series(flow).groupby(od).sum()
    assert result.vehicles.dtype.kind == "i"
    assert result.vehicles.sum() == int(np.floor(flow.sum() + 0.5))
    assert (np.abs(result.vehicles - flow) < 1.0).all()
    assert (result.od_vehicles.to_numpy() >= np.floor(od_flow.to_numpy())).all()
    assert (result.od_vehicles.to_numpy() <= np.ceil(od_flow.to_numpy())).all()
    np.testing.assert_array_equal(pd.Series(result.vehicles).groupby(od).sum().to_numpy(), result.od_vehicles)
    assert abs(result.rounding_error.total_change_veh) <= 0.5
    assert result.rounding_error.max_abs_path_veh < 1.0


def test_caller_targets_are_met():
    flow = np.array([1.2, 0.8, 2.5])
    od = np.array(["x", "x", "y"])

    result = round_path_flows(flow, od, od_totals={"x": 4, "y": 2})

    assert result.od_vehicles.to_dict() == {"x": 4, "y": 2}
    # 4 vehicles in proportion 1.2 : 0.8 → 2.4, 1.6 → 2 + 2.
    assert result.vehicles.tolist() == [2, 2, 2]


def test_interval_total_and_even_split_of_empty_od():
    result = round_path_flows(np.array([0.0, 0.0]), np.array([1, 1]), interval_total=3)

    assert result.vehicles.tolist() == [2, 1]


def test_tiny_negative_is_zero_but_negative_raises():
    assert round_path_flows(np.array([-1e-9, 1.0]), np.array([0, 0])).vehicles.tolist() == [0, 1]

    with pytest.raises(InputError, match="position 0 is -0.5"):
        round_path_flows(np.array([-0.5, 1.0]), np.array([0, 0]))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"od_totals": {0: 1, 1: 1}, "interval_total": 3}, "add up to 2"),
        ({"od_totals": {0: 1}}, r"no value for OD pairs \[1\]"),
        ({"od_totals": {0: 1.5, 1: 1}}, "whole number"),
        ({"interval_total": -1}, "whole number"),
    ],
)
def test_inconsistent_targets_raise(options, message):
    with pytest.raises(InputError, match=message):
        round_path_flows(np.array([1.0, 1.0]), np.array([0, 1]), **options)


def test_shape_mismatch_raises():
    with pytest.raises(InputError, match="equal length"):
        round_path_flows(np.array([1.0, 2.0]), np.array([0]))
