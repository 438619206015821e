"""Screening on analytic functions: exact effects, the noise from replicates, the keep rule."""

from __future__ import annotations

import numpy as np
import pytest

from calibration._errors import InputError
from calibration.screening import morris_design, oat_design, screen, screen_parameters

NAMES = ("quadratic", "linear", "inert")
# seed noise: replicate r shifts every run of that seed by the same amount (a seed's stream)
SEED_SHIFT = {0: 0.0, 1: 3.0, 2: -3.0}


def loss(u: np.ndarray) -> float:
    """L depends on the first two parameters only."""
    return 100.0 * (u[0] - 0.2) ** 2 + 40.0 * u[1] + 500.0


def batch(points, replicates):
    return [loss(u) + SEED_SHIFT[r] for u, r in zip(points, replicates, strict=True)]


def test_oat_measures_each_effect_exactly_and_keeps_what_the_loss_depends_on():
    x0 = np.array([0.2, 0.5, 0.0])
    result = screen_parameters(batch, x0, names=NAMES, method="oat", step=0.25, noise_replicates=2,
                               keep_ratio=2.0)
    # p + 1 design runs and two noise replicates
    assert result.nfev == 4 + 2
    # quadratic moves up (farther end), 0.2 → 0.45: 100 × 0.25²; linear 0.5 → 0.75 (ties go up): 40 × 0.25
    np.testing.assert_allclose(result.effect_s2, [6.25, 10.0, 0.0])
    # noise: standard deviation of (0, 3, -3) = 3; threshold 2 × √2 × 3
    assert result.noise_s2 == pytest.approx(3.0)
    assert result.threshold_s2 == pytest.approx(2 * np.sqrt(2) * 3.0)
    assert result.kept == ("linear",) and result.dropped == ("quadratic", "inert")
    # a lower ratio keeps the quadratic one too, never the inert one
    again = screen(result.design, result.losses, keep_ratio=0.5)
    assert again.kept == ("quadratic", "linear") and not again.fallback
    table = again.report()
    assert list(table["parameter"]) == ["linear", "quadratic", "inert"]
    assert list(table["kept"]) == [True, True, False]
    assert table.loc[0, "effect_to_threshold"] == pytest.approx(10.0 / (0.5 * np.sqrt(2) * 3.0))


def test_oat_moves_a_parameter_at_a_bound_inward_and_a_dependent_one_from_its_context():
    x0 = np.array([1.0, 0.0, 0.3])
    design = oat_design(x0, names=NAMES, step=0.5, contexts={"inert": {"linear": 0.6}}, noise_replicates=1)
    points = design.points
    move = {NAMES[m.index]: m for m in design.moves}
    assert points[move["quadratic"].end][0] == 0.5 and points[move["linear"].end][1] == 0.5
    # inert moves from a context run with linear at 0.6, toward its farther end (0.3 → 0.8)
    start = points[move["inert"].start]
    np.testing.assert_allclose(start, [1.0, 0.6, 0.3])
    np.testing.assert_allclose(points[move["inert"].end], [1.0, 0.6, 0.8])
    assert design.roles == ("base", "move-quadratic", "move-linear", "context", "move-inert", "noise-1")
    assert list(design.replicates) == [0, 0, 0, 0, 0, 1]


def test_morris_finds_the_same_parameters_with_its_mean_absolute_effects():
    x0 = np.array([0.5, 0.5, 0.5])
    result = screen_parameters(batch, x0, names=NAMES, method="morris", trajectories=6, levels=4,
                               noise_replicates=2, keep_ratio=2.0, random_state=3)
    assert result.nfev == 1 + 6 * 4 + 2 and result.design.step == pytest.approx(2 / 3)
    # every trajectory moves each parameter once, by ±Δ on the grid
    for move in result.design.moves:
        change = result.design.points[move.end] - result.design.points[move.start]
        assert np.count_nonzero(change) == 1 and abs(change[move.index]) == pytest.approx(2 / 3)
    assert result.kept == ("quadratic", "linear")
    mu_star = result.abs_effect_s2
    assert mu_star[1] == pytest.approx(40 * 2 / 3) and mu_star[2] == 0.0
    assert result.sigma_s2[1] == pytest.approx(0.0) and result.sigma_s2[0] > 0  # the quadratic is not linear


def test_when_nothing_exceeds_the_noise_the_largest_effect_is_kept_and_said():
    design = oat_design(np.array([0.5, 0.5, 0.5]), names=NAMES, step=0.1, noise_replicates=2)
    losses = [10.0, 10.5, 10.2, 10.0, 20.0, 0.0]  # replicates spread by 10
    result = screen(design, losses)
    assert result.fallback and result.kept == ("quadratic",)
    assert "No parameter moved the loss more than" in result.message
    # with one kept regardless SPSA has a parameter: that one alone, no fallback
    queued = screen(design, losses, keep=("inert",), keep_reason="queues")
    assert not queued.fallback and queued.kept == ("inert",)
    assert queued.message.endswith("Kept whatever their effect (queues): inert.")


def test_bad_inputs_are_named():
    with pytest.raises(InputError, match="one value per name"):
        oat_design(np.array([0.5]), names=NAMES)
    with pytest.raises(InputError, match="unit box"):
        oat_design(np.array([0.5, 2.0, 0.1]), names=NAMES)
    with pytest.raises(InputError, match="even number of levels"):
        morris_design(np.array([0.5, 0.5, 0.5]), names=NAMES, levels=3)
    design = oat_design(np.array([0.5, 0.5, 0.5]), names=NAMES)
    with pytest.raises(InputError, match="has 6 runs but"):
        screen(design, [1.0, 2.0])
    with pytest.raises(InputError, match="unknown screening method"):
        screen_parameters(batch, np.array([0.5, 0.5, 0.5]), names=NAMES, method="sobol")


def test_a_parameter_kept_regardless_is_kept_whatever_its_effect_and_the_reason_said():
    result = screen_parameters(batch, np.array([0.2, 0.5, 0.0]), names=NAMES, method="oat", step=0.25,
                               noise_replicates=2, keep=("inert",), keep_reason="the probes show queues")
    # the inert one moved the loss by exactly nothing, and is kept all the same
    assert result.abs_effect_s2[2] == 0.0
    assert result.kept == ("linear", "inert") and result.dropped == ("quadratic",)
    assert "Kept whatever their effect (the probes show queues): inert." in result.message
    why = result.report().set_index("parameter")["kept_because"]
    assert why.to_dict() == {"linear": "effect", "quadratic": "", "inert": "the probes show queues"}
    # a parameter to keep that moved the loss anyway is kept for its effect
    again = screen(result.design, result.losses, keep=("linear",), keep_reason="queues")
    assert again.kept == ("linear",) and "Kept whatever" not in again.message
    with pytest.raises(InputError, match="not screened"):
        screen(result.design, result.losses, keep=("tauff",))


def test_the_jam_headways_are_kept_when_the_probes_show_queues():
    from calibration.parameters import JAM_HEADWAYS
    from calibration.screening import kept_for_queues

    names = ("meso_tauff", "meso_taujf", "meso_taujj", "min_gap")
    keep, why = kept_for_queues(names, 0.032, queue_parameters=JAM_HEADWAYS, queue_share=0.02)
    # meso_taufj is not screened here, so it is not kept either
    assert keep == ("meso_taujf", "meso_taujj") and why == "the probes show queues: 3.2% of trips slow, ≥ 2.0%"
    assert kept_for_queues(names, 0.019, queue_parameters=JAM_HEADWAYS, queue_share=0.02) == ((), "")
    assert kept_for_queues(names, 0.5, queue_parameters=JAM_HEADWAYS, queue_share=None) == ((), "")
    assert kept_for_queues(names, float("nan"), queue_parameters=JAM_HEADWAYS, queue_share=0.02) == ((), "")
    assert kept_for_queues(("min_gap",), 0.5, queue_parameters=JAM_HEADWAYS, queue_share=0.02) == ((), "")
