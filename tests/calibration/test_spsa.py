"""Known-answer tests for SPSA on cheap analytic losses: convergence, bounds, determinism, resume."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

from calibration._errors import EstimationError, InputError
from calibration.spsa import (
    Evaluation,
    SPSAIteration,
    SPSAResult,
    final_candidates,
    spsa_minimize,
    spsa_points,
    with_verification,
)

MINIMUM = np.array([0.3, 0.7, 0.45, 0.6])
WEIGHTS = np.array([1.0, 2.0, 0.5, 1.5])
X0 = np.full(4, 0.9)

Batch = Callable[[list[np.ndarray]], list[Evaluation]]


def noisy_quadratic(
    *, noise_sd: float = 0.01, noise_seed: int = 100, minimum: np.ndarray = MINIMUM
) -> Batch:
    """Return a batch evaluator of a weighted quadratic plus Gaussian noise, minimum at ``minimum``."""
    rng = np.random.default_rng(noise_seed)

    def evaluate(points: list[np.ndarray]) -> list[Evaluation]:
        return [
            Evaluation(loss=float(WEIGHTS @ (point - minimum) ** 2 + rng.normal(0.0, noise_sd)))
            for point in points
        ]

    return evaluate


def recording(evaluate: Batch) -> tuple[Batch, list[list[np.ndarray]]]:
    """Return ``evaluate`` wrapped to keep every batch it is handed, and that list of batches."""
    batches: list[list[np.ndarray]] = []

    def wrapped(points: list[np.ndarray]) -> list[Evaluation]:
        batches.append([point.copy() for point in points])
        return evaluate(points)

    return wrapped, batches


def assert_same_history(first: SPSAResult, second: SPSAResult) -> None:
    """Assert two results went through bit-identical iterations."""
    assert first.nit == second.nit
    for one, other in zip(first.history, second.history, strict=True):
        for f in dataclasses.fields(SPSAIteration):
            left, right = getattr(one, f.name), getattr(other, f.name)
            if f.name == "relative_change":
                np.testing.assert_equal(left, right)  # NaN == NaN for the first iteration
            elif f.name in {"theta_plus", "theta_minus"}:
                assert all(np.array_equal(a, b) for a, b in zip(left, right, strict=True))
            elif isinstance(left, np.ndarray):
                assert np.array_equal(left, right), f.name
            else:
                assert left == right, f.name
    assert np.array_equal(first.x, second.x)


# --- convergence -------------------------------------------------------------------------------


def test_converges_to_known_minimum_with_fixed_seed() -> None:
    result = spsa_minimize(noisy_quadratic(), X0, max_iter=200, tol=0, seed=0)

    assert result.nit == 200
    assert np.max(np.abs(result.x - MINIMUM)) < 0.03
    assert np.max(np.abs(result.x_best - MINIMUM)) < 0.05
    assert result.fun < 0.01  # started at a loss of about 0.7


def test_converges_on_average_over_seeds() -> None:
    finals = [
        spsa_minimize(noisy_quadratic(noise_seed=100 + s), X0, max_iter=200, tol=0, seed=s).x
        for s in range(10)
    ]
    errors = [np.max(np.abs(x - MINIMUM)) for x in finals]

    assert np.mean(errors) < 0.03
    assert max(errors) < 0.06


def test_replications_converge_and_cost_2q_evaluations_each() -> None:
    evaluate, batches = recording(noisy_quadratic())
    result = spsa_minimize(evaluate, X0, q=2, max_iter=150, tol=0, seed=1)

    assert np.max(np.abs(result.x - MINIMUM)) < 0.03
    assert result.nfev == 2 * 2 * result.nit == sum(len(batch) for batch in batches)
    assert all(len(record.loss_plus) == len(record.theta_minus) == 2 for record in result.history)


# --- bounds ------------------------------------------------------------------------------------


def test_minimum_outside_box_converges_to_boundary_and_never_leaves_it() -> None:
    outside = np.array([1.3, -0.2, 0.5, 1.5])
    evaluate, batches = recording(noisy_quadratic(minimum=outside))
    result = spsa_minimize(evaluate, np.full(4, 0.5), max_iter=300, tol=0, seed=3)

    points = np.array([point for batch in batches for point in batch])
    iterates = np.array([record.theta_next for record in result.history])
    for array in (points, iterates):
        assert np.all(array >= 0.0)
        assert np.all(array <= 1.0)
    # The gradient does not vanish at a boundary optimum, so each coordinate's estimate keeps
    # the others' cross-terms as noise: iterates hover near the bound, closing in as a_k decays.
    np.testing.assert_allclose(result.x[[0, 1, 3]], [1.0, 0.0, 1.0], atol=0.05)
    assert abs(result.x[2] - 0.5) < 0.15  # interior coordinate, slowed by that same noise


def test_general_bounds_are_respected_and_gradient_uses_projected_difference() -> None:
    lower, upper = np.array([0.0, -1.0]), np.array([2.0, 0.0])
    evaluate, batches = recording(
        lambda pts: [Evaluation(loss=float(np.sum((p - 5.0) ** 2))) for p in pts]
    )
    result = spsa_minimize(
        evaluate, np.array([1.0, -0.5]), lower=lower, upper=upper, max_iter=200, tol=0
    )

    points = np.array([point for batch in batches for point in batch])
    assert np.all(points >= lower)
    assert np.all(points <= upper)
    np.testing.assert_allclose(result.x, upper, atol=0.05)


def test_gradient_divides_by_the_projected_difference() -> None:
    # In one dimension a linear loss has an exact difference quotient. At the bound one point
    # is clipped, so the points are c_k apart: dividing by 2 c_k would halve the slope.
    def linear(points: list[np.ndarray]) -> list[Evaluation]:
        return [Evaluation(loss=3.0 * point[0]) for point in points]

    result = spsa_minimize(linear, np.array([1.0]), max_iter=3, tol=0)

    first = result.history[0]
    np.testing.assert_allclose(abs(first.theta_plus[0][0] - first.theta_minus[0][0]), first.c_k)
    np.testing.assert_allclose([record.gradient[0] for record in result.history], 3.0)


def test_x0_on_the_boundary_still_gets_a_gradient() -> None:
    [plus, minus] = spsa_points(np.array([0.0, 1.0, 0.5]), 0)

    assert np.all(np.abs(plus - minus) > 0)
    assert np.all((plus >= 0) & (plus <= 1) & (minus >= 0) & (minus <= 1))


# --- determinism and resume --------------------------------------------------------------------


def test_same_seed_gives_identical_history_and_other_seed_does_not() -> None:
    first = spsa_minimize(noisy_quadratic(), X0, max_iter=30, tol=0, seed=7)
    second = spsa_minimize(noisy_quadratic(), X0, max_iter=30, tol=0, seed=7)
    other = spsa_minimize(noisy_quadratic(), X0, max_iter=30, tol=0, seed=8)

    assert_same_history(first, second)
    assert not np.array_equal(first.x, other.x)


def test_spsa_points_reproduce_every_recorded_iteration() -> None:
    result = spsa_minimize(noisy_quadratic(), X0, q=2, max_iter=10, tol=0, seed=4, c=0.05)

    for record in result.history:
        points = spsa_points(record.theta, record.k, c=0.05, q=2, seed=4)
        assert all(np.array_equal(a, b) for a, b in zip(points[0::2], record.theta_plus, strict=True))
        assert all(np.array_equal(a, b) for a, b in zip(points[1::2], record.theta_minus, strict=True))


def test_resume_after_interruption_matches_uninterrupted_run() -> None:
    options = {"max_iter": 30, "tol": 0, "seed": 5, "q": 2}
    uninterrupted = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, **options)
    interrupted = spsa_minimize(
        noisy_quadratic(noise_sd=0.0), X0, callback=lambda rec: rec.k == 9, **options
    )
    resumed = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, resume_from=interrupted, **options)

    assert interrupted.nit == 10
    assert interrupted.status == 2
    assert not interrupted.success
    assert resumed.nit == 30
    assert resumed.nfev == 2 * 2 * 30
    assert_same_history(uninterrupted, resumed)


def test_extending_a_run_reuses_its_gains() -> None:
    # A defaults to 10% of max_iter; an extension inherits the first run's A (and calibrated a),
    # so it equals an uninterrupted run with that A.
    short = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, max_iter=10, tol=0)
    extended = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, max_iter=25, tol=0, resume_from=short)
    uninterrupted = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, max_iter=25, tol=0, A=1.0)

    assert extended.options.A == short.options.A == 1.0
    assert extended.options.a == short.options.a
    assert_same_history(uninterrupted, extended)


def test_resume_with_other_settings_is_refused() -> None:
    first = spsa_minimize(noisy_quadratic(), X0, max_iter=5, tol=0, seed=0)

    with pytest.raises(InputError, match="seed"):
        spsa_minimize(noisy_quadratic(), X0, max_iter=10, tol=0, seed=1, resume_from=first)
    with pytest.raises(InputError, match="x0"):
        spsa_minimize(noisy_quadratic(), np.full(4, 0.2), max_iter=10, tol=0, resume_from=first)


def test_resuming_a_finished_run_evaluates_nothing() -> None:
    def flat(points: list[np.ndarray]) -> list[Evaluation]:
        return [Evaluation(loss=float(np.sum(p)), total_travel_time_s=1000.0) for p in points]

    def forbidden(points: list[np.ndarray]) -> list[Evaluation]:
        raise AssertionError("a converged run must not be evaluated again")

    converged = spsa_minimize(flat, X0, max_iter=10)
    again = spsa_minimize(forbidden, X0, max_iter=10, resume_from=converged)
    capped = spsa_minimize(flat, X0, max_iter=3, tol=0)

    assert converged.status == again.status == 0
    assert again.nit == converged.nit == 2
    assert spsa_minimize(forbidden, X0, max_iter=3, tol=0, resume_from=capped).status == 1


# --- stopping, counting, interface -------------------------------------------------------------


def test_stops_when_total_travel_time_stops_changing() -> None:
    calls = []

    def evaluate(points: list[np.ndarray]) -> list[Evaluation]:
        calls.append(None)
        # Travel time settles geometrically, while the loss keeps moving: the travel time rules.
        travel_time_s = 1000.0 * (1.0 + 0.5 ** len(calls))
        return [Evaluation(loss=float(len(calls)), total_travel_time_s=travel_time_s) for _ in points]

    result = spsa_minimize(evaluate, X0, max_iter=50, tol=0.01)

    # relative change at iteration k is 0.5**(k+1) / (1 + 0.5**k): 0.0152 at k=5, 0.0077 at k=6
    assert result.success
    assert result.status == 0
    assert result.nit == 7
    assert result.history[-1].relative_change < 0.01 <= result.history[-2].relative_change
    assert result.message.startswith("Relative change in total travel time")


def test_patience_needs_the_rule_to_hold_several_iterations_in_a_row() -> None:
    # Total travel time: 1000, 1000.5 (a chance small change), 1100, then flat from k = 3 on.
    series = [1000.0, 1000.5, 1100.0] + [1100.0] * 20
    calls = []

    def evaluate(points: list[np.ndarray]) -> list[Evaluation]:
        calls.append(None)
        return [Evaluation(loss=1.0, total_travel_time_s=series[len(calls) - 1]) for _ in points]

    one = spsa_minimize(evaluate, X0, max_iter=20, tol=0.01)
    assert one.nit == 2  # the chance change at k = 1 stops the paper's rule
    calls.clear()
    three = spsa_minimize(evaluate, X0, max_iter=20, tol=0.01, patience=3)
    assert three.success and three.nit == 6  # k = 3, 4, 5 below tol in a row
    assert [rec.relative_change < 0.01 for rec in three.history[1:]] == [True, False, True, True, True]


def test_min_iter_holds_the_tol_rule_off_and_resuming_goes_on_past_an_early_stop() -> None:
    # Total travel time flat from the start while the loss falls: the rule fires at once.
    calls = []

    def evaluate(points: list[np.ndarray]) -> list[Evaluation]:
        calls.append(None)
        return [Evaluation(loss=100.0 / len(calls), total_travel_time_s=1000.0) for _ in points]

    early = spsa_minimize(evaluate, X0, max_iter=20, tol=0.01, patience=3)
    assert early.success and early.nit == 4  # k = 1, 2, 3 below tol
    held = spsa_minimize(evaluate, X0, max_iter=20, tol=0.01, patience=3, min_iter=10)
    assert held.success and held.nit == 10
    # A run that stopped early is continued, not returned, once min_iter asks for more.
    calls.clear()
    resumed = spsa_minimize(evaluate, X0, max_iter=20, tol=0.01, patience=3, min_iter=8, resume_from=early)
    assert resumed.nit == 8 and len(calls) == 4
    assert resumed.history[:4] == early.history
    # min_iter beyond max_iter: the rule never fires.
    capped = spsa_minimize(evaluate, X0, max_iter=6, tol=0.01, patience=3, min_iter=30)
    assert not capped.success and capped.status == 1 and capped.nit == 6


def band_plateau(points: list[np.ndarray]) -> list[Evaluation]:
    """A quadratic with its minimum at u0 = 0.9 behind a flat band 0.45 ≤ u0 ≤ 0.8 (a queue on both sides)."""
    return [Evaluation(loss=1.0 if 0.45 <= u[0] <= 0.8 else float((u[0] - 0.9) ** 2 + (u[1] - 0.5) ** 2) + 0.01)
            for u in points]


def test_blocking_leaves_a_plateau_that_the_tol_rule_would_take_for_convergence() -> None:
    settings = {"max_iter": 25, "tol": 0.002, "patience": 2, "c": 0.05, "max_step": 0.3,
                "initial_step": 0.3, "seed": 2}
    x0 = np.array([0.3, 0.5])
    stuck = spsa_minimize(band_plateau, x0, **settings)
    # The first step lands inside the band: L+ = L− = 1, no step, the rule fires.
    assert stuck.success and stuck.nit == 4
    assert all(rec.loss_plus + rec.loss_minus == (1.0, 1.0) for rec in stuck.history[1:])
    assert band_plateau([stuck.x])[0].loss == 1.0

    blocked = spsa_minimize(band_plateau, x0, block_ratio=1.5, **settings)
    assert not blocked.success and blocked.nit == 25  # the standstill on the band is never convergence
    sent_back = [rec for rec in blocked.history if rec.blocked]
    assert sent_back
    for rec in sent_back:
        earlier = blocked.history[:rec.k]
        best = min(earlier, key=lambda r: r.loss)
        assert min(rec.loss_plus + rec.loss_minus) > 1.5 * best.loss
        np.testing.assert_array_equal(rec.theta_next, best.theta)
        np.testing.assert_array_equal(blocked.history[rec.k + 1].theta, best.theta)
    # A record with one side on the band is not blocked: its difference quotient steps off it.
    half = [rec for rec in blocked.history if 1.0 in rec.loss_plus + rec.loss_minus and min(rec.loss_plus
            + rec.loss_minus) < 1.0]
    assert half and not any(rec.blocked for rec in half)
    assert all(rec.step[0] < 0 for rec in half if rec.theta[0] < 0.45)
    assert blocked.fun < stuck.fun and band_plateau([blocked.x])[0].loss < 1.0
    assert blocked.history_frame()["blocked"].sum() == len(sent_back)


def test_blocking_changes_nothing_on_a_run_without_plateaus() -> None:
    plain = spsa_minimize(noisy_quadratic(), X0, max_iter=30, tol=0.0, seed=4)
    with_blocking = spsa_minimize(noisy_quadratic(), X0, max_iter=30, tol=0.0, seed=4, block_ratio=1.5)
    assert not any(rec.blocked for rec in with_blocking.history)
    np.testing.assert_array_equal(plain.x, with_blocking.x)


def fixed_losses(*batches: list[float]) -> Batch:
    """Return a batch evaluator that hands out ``batches`` in turn, whatever the points."""
    queue = iter(batches)
    return lambda points: [Evaluation(loss=v) for v in next(queue)]


def test_max_pair_ratio_clips_a_gridlocked_pair_to_the_ratio() -> None:
    # Pair 1's plus side gridlocked (1,000 × its minus side); pair 2's plus side lost 2 ×.
    batch = [1000.0, 1.0, 2.0, 1.0]
    settings = {"q": 2, "a": 0.01, "max_iter": 1, "log_loss": True, "seed": 3}

    def slopes(rec: SPSAIteration, differences: tuple[float, float]) -> np.ndarray:
        plus, minus = np.array(rec.theta_plus), np.array(rec.theta_minus)
        return np.mean([d / (plus[r] - minus[r]) for r, d in enumerate(differences)], axis=0)

    raw = spsa_minimize(fixed_losses(batch), X0, **settings).history[0]
    np.testing.assert_allclose(raw.gradient, slopes(raw, (np.log(1000.0), np.log(2.0))))
    clipped = spsa_minimize(fixed_losses(batch), X0, max_pair_ratio=2.0, **settings).history[0]
    np.testing.assert_allclose(clipped.gradient, slopes(clipped, (np.log(2.0), np.log(2.0))))
    # A pair within the ratio keeps its difference; the raw losses are recorded as they came.
    wide = spsa_minimize(fixed_losses(batch), X0, max_pair_ratio=10.0, **settings).history[0]
    np.testing.assert_allclose(wide.gradient, slopes(wide, (np.log(10.0), np.log(2.0))))
    assert wide.loss_plus == (1000.0, 2.0) and wide.loss_minus == (1.0, 1.0)


def test_max_pair_ratio_changes_nothing_when_no_pair_reaches_it() -> None:
    settings = {"max_iter": 20, "tol": 0.0, "seed": 4, "q": 2, "log_loss": True}
    plain = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, **settings)
    largest = max(max(lp / lm, lm / lp) for rec in plain.history
                  for lp, lm in zip(rec.loss_plus, rec.loss_minus, strict=True))
    clipped = spsa_minimize(noisy_quadratic(noise_sd=0.0), X0, max_pair_ratio=2 * largest, **settings)
    assert_same_history(plain, clipped)


def test_max_pair_ratio_needs_the_log_loss() -> None:
    with pytest.raises(InputError, match="log_loss"):
        spsa_minimize(noisy_quadratic(), X0, max_pair_ratio=2.0)


def test_stopping_falls_back_to_loss_without_travel_time() -> None:
    result = spsa_minimize(lambda pts: [Evaluation(loss=3.0) for _ in pts], X0, max_iter=50, tol=1e-6)

    assert result.success
    assert result.nit == 2
    assert result.history[-1].total_travel_time_s is None


def test_max_iter_is_respected_and_nfev_counts_every_point() -> None:
    evaluate, batches = recording(noisy_quadratic())
    result = spsa_minimize(evaluate, X0, q=3, max_iter=12, tol=0)

    assert result.nit == 12
    assert result.status == 1
    assert not result.success
    assert result.nfev == 2 * 3 * result.nit
    assert [len(batch) for batch in batches] == [6] * 12


def test_callback_sees_every_iteration() -> None:
    seen: list[int] = []
    spsa_minimize(noisy_quadratic(), X0, max_iter=8, tol=0, callback=lambda rec: seen.append(rec.k))

    assert seen == list(range(8))


def test_first_step_is_calibrated_to_initial_step_and_steps_are_capped() -> None:
    calibrated = spsa_minimize(noisy_quadratic(), X0, max_iter=5, tol=0, initial_step=0.05)
    first = calibrated.history[0]
    np.testing.assert_allclose(np.max(np.abs(first.step)), 0.05)
    np.testing.assert_allclose(calibrated.options.a, first.a_k * (1 + calibrated.options.A) ** 0.602)

    given = spsa_minimize(noisy_quadratic(), X0, max_iter=20, tol=0, a=50.0, A=2.0, max_step=0.1)
    np.testing.assert_allclose(given.history[3].a_k, 50.0 / (3 + 1 + 2.0) ** 0.602)
    assert all(np.max(np.abs(record.step)) <= 0.1 + 1e-12 for record in given.history)


def test_gain_replications_size_a_from_several_estimates_at_the_start() -> None:
    evaluate = noisy_quadratic()
    one = spsa_minimize(evaluate, X0, max_iter=4, tol=0, seed=2)
    four = spsa_minimize(noisy_quadratic(), X0, max_iter=4, tol=0, seed=2, gain_replications=4)
    assert [len(rec.loss_plus) for rec in four.history] == [4, 1, 1, 1]  # 8 points, then 2 a time
    assert four.nfev == 8 + 3 * 2 and one.nfev == 4 * 2
    first = four.history[0]
    estimates = [(lp - lm) / (tp - tm) for lp, lm, tp, tm in
                 zip(first.loss_plus, first.loss_minus, first.theta_plus, first.theta_minus, strict=True)]
    mean_largest = np.mean([np.max(np.abs(g)) for g in estimates])
    assert first.a_k == pytest.approx(0.1 / mean_largest)  # initial_step over the mean estimate
    assert four.options.a == pytest.approx(first.a_k * (1 + four.options.A) ** 0.602)
    # the replicated start is the points spsa_points gives with q = 4
    np.testing.assert_array_equal(first.theta_plus[3], spsa_points(X0, 0, q=4, seed=2)[6])


def test_history_frame_has_one_row_per_iteration_with_named_columns() -> None:
    names = ["meso_tauff", "meso_taufj", "speed_factor", "min_gap_m"]
    result = spsa_minimize(noisy_quadratic(), X0, names=names, max_iter=6, tol=0)
    frame = result.history_frame()

    assert len(frame) == 6
    assert list(frame["k"]) == list(range(6))
    assert set(names) | {f"gradient_{n}" for n in names} | {"loss", "a_k", "c_k"} <= set(frame.columns)
    np.testing.assert_allclose(frame[names].to_numpy(), [record.theta for record in result.history])


def test_records_are_read_only() -> None:
    result = spsa_minimize(noisy_quadratic(), X0, max_iter=2, tol=0)

    with pytest.raises(ValueError, match="read-only"):
        result.x[0] = 0.0


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes",
    [
        {"x0": np.array([0.5, 1.2, 0.5, 0.5])},
        {"x0": np.array([0.5, np.nan, 0.5, 0.5])},
        {"q": 0},
        {"max_iter": 0},
        {"seed": -1},
        {"c": 0.0},
        {"tol": -1.0},
        {"patience": 0},
        {"min_iter": -1},
        {"min_iter": 2.5},
        {"block_ratio": 1.0},
        {"max_pair_ratio": 1.0, "log_loss": True},
        {"lower": np.ones(4)},
        {"upper": np.ones(3)},
        {"names": ["a", "a", "b", "c"]},
    ],
)
def test_bad_arguments_raise_value_error(changes: dict) -> None:
    arguments = {"x0": X0} | changes
    x0 = arguments.pop("x0")

    with pytest.raises(ValueError):  # noqa: PT011 - the type is the contract; messages vary
        spsa_minimize(noisy_quadratic(), x0, **arguments)


def test_bad_batch_results_raise() -> None:
    with pytest.raises(InputError, match="2 Evaluation"):
        spsa_minimize(lambda pts: [Evaluation(loss=1.0)], X0)
    with pytest.raises(EstimationError, match="non-finite"):
        spsa_minimize(lambda pts: [Evaluation(loss=float("nan")) for _ in pts], X0)


def test_log_loss_descends_the_same_minimum_and_ignores_gridlock_outliers():
    """With log L, a run that 'gridlocks' (loss × 1e5) no longer throws θ away from the minimum."""
    target = np.array([0.3, 0.7])

    def batch(points):
        out = []
        for p in points:
            loss = 100.0 + 1000.0 * float(np.sum((p - target) ** 2))
            if p[0] < 0.05:  # a corner of the box where the network gridlocks
                loss *= 1e5
            out.append(Evaluation(loss=loss))
        return out

    result = spsa_minimize(batch, np.array([0.5, 0.5]), max_iter=60, tol=0.0, seed=3, log_loss=True,
                           max_step=0.1)
    assert np.abs(result.x - target).max() < 0.08
    assert all(r.loss_plus[0] > 0 for r in result.history)  # raw losses recorded


def test_step_cap_shrinks_with_the_gain() -> None:
    # a far too large: every step hits the cap, which follows the gain's decay
    result = spsa_minimize(noisy_quadratic(), np.full(4, 0.5), a=1e6, A=2.0, max_step=0.1, max_iter=8, tol=0)
    caps = [0.1 * (3.0 / (k + 3.0)) ** 0.602 for k in range(8)]
    steps = [float(np.max(np.abs(rec.theta_next - rec.theta))) for rec in result.history]
    inside = [not (np.isin(rec.theta_next, [0.0, 1.0]).any()) for rec in result.history]
    for step, cap, free in zip(steps, caps, inside, strict=True):
        assert step <= cap + 1e-12
        if free:
            assert step == pytest.approx(cap)


def test_history_frame_aggregates_the_evaluations_info() -> None:
    def evaluate(points: list[np.ndarray]) -> list[Evaluation]:
        return [Evaluation(loss=1.0 + i, info={"throughput": 1.0 - 0.1 * i, "gridlocked": float(i == 1)})
                for i, _ in enumerate(points)]

    frame = spsa_minimize(evaluate, X0, max_iter=2, tol=0).history_frame(
        info={"throughput": "min", "gridlocked": "sum", "teleports": "max"})
    assert frame["throughput_min"].tolist() == pytest.approx([0.9, 0.9])
    assert frame["gridlocked_sum"].tolist() == [1.0, 1.0]
    assert frame["teleports_max"].isna().all()  # not in info: NaN, not an error


def test_final_candidates_and_the_verified_choice():
    target = np.array([0.3, 0.7])

    def batch(points):
        return [Evaluation(loss=float(np.sum((p - target) ** 2)) + 1e-3) for p in points]

    result = spsa_minimize(batch, np.array([0.5, 0.5]), max_iter=6, tol=0.0, seed=0)
    candidates = final_candidates(result)
    assert list(candidates)[0] == "final iterate"
    assert np.allclose(candidates["final iterate"], result.x)
    evaluated = {tuple(p): loss for rec in result.history
                 for p, loss in zip(rec.theta_plus + rec.theta_minus, rec.loss_plus + rec.loss_minus, strict=True)}
    if "best point" in candidates:
        assert evaluated[tuple(candidates["best point"])] == min(evaluated.values())
    half = np.mean([rec.theta for rec in result.history[3:]], axis=0)
    assert any(np.allclose(half, point) for point in candidates.values())
    # the choice is the lowest mean re-simulated loss; without one, the final iterate
    assert result.chosen == "final iterate" and np.array_equal(result.calibrated, result.x)
    losses = {name: [1.0, 3.0] for name in candidates}
    losses[list(candidates)[-1]] = [0.5, 1.0]
    chosen = with_verification(result, candidates, losses)
    assert chosen.chosen == list(candidates)[-1] and chosen.verification[chosen.chosen] == 0.75
    assert np.array_equal(chosen.calibrated, candidates[chosen.chosen])
    assert np.array_equal(chosen.x, result.x)  # the final iterate stays where a resume continues
    with pytest.raises(InputError, match="every candidate"):
        with_verification(result, candidates, {"final iterate": [1.0]})
