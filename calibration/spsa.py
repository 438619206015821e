"""SPSA, the supply-calibration optimiser of stage 9, as a pure function of a batch evaluator.

Simultaneous perturbation stochastic approximation (Spall 1992; gains after Spall 1998,
"Implementation of the simultaneous perturbation algorithm for stochastic optimization")
on a normalised parameter vector ``u`` in a box, the unit box by default: the caller maps
``u`` to SUMO options and back. Each iteration hands its ``2 q`` perturbed points to the
caller in one batch, so an iteration's SUMO runs can run at the same time. Every iteration
is a deterministic function of ``(theta_k, k, seed, the losses)``: a re-run that replays
cached evaluations retraces the same path, and ``resume_from`` continues a result.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from calibration._errors import EstimationError, InputError

__all__ = [
    "Evaluation",
    "final_candidates",
    "with_verification",
    "SPSAIteration",
    "SPSAOptions",
    "SPSAResult",
    "spsa_minimize",
    "spsa_points",
]

# Spall's practical exponents: the smallest values that still satisfy the convergence
# conditions, which in finite samples beat the asymptotically optimal 1 and 1/6.
DEFAULT_ALPHA = 0.602
DEFAULT_GAMMA = 0.101
DEFAULT_C = 0.1

_MESSAGES = {
    0: "Relative change in total travel time (or loss, without one) stayed below `tol` for `patience` iterations.",
    1: "Maximum number of iterations reached.",
    2: "Stopped by `callback`.",
}


@dataclass(frozen=True)
class Evaluation:
    """One simulation's outcome at one point: its loss and what the stopping rule needs."""

    loss: float
    total_travel_time_s: float | None = None
    info: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class SPSAIteration:
    """One iteration's record: the points, losses, gradient estimate and step taken.

    Lists over replications are tuples of length ``q``; ``info`` holds the evaluations'
    ``info`` in batch order. ``relative_change`` is the relative change of the stopping
    quantity (mean total travel time, else mean loss) from the previous iteration (NaN for
    the first). ``theta_next = clip(theta + step)``, so ``step`` is the step actually taken;
    ``blocked`` says the iteration's loss was so far above the best that ``theta_next`` is
    the best iterate instead (see ``block_ratio`` of :func:`spsa_minimize`).
    """

    k: int
    theta: np.ndarray
    theta_plus: tuple[np.ndarray, ...]
    theta_minus: tuple[np.ndarray, ...]
    loss_plus: tuple[float, ...]
    loss_minus: tuple[float, ...]
    gradient: np.ndarray
    step: np.ndarray
    theta_next: np.ndarray
    a_k: float
    c_k: float
    loss: float
    total_travel_time_s: float | None
    relative_change: float
    info: tuple[Mapping[str, Any], ...]
    blocked: bool = False


@dataclass(frozen=True, eq=False)
class SPSAOptions:
    """The resolved settings of a run (``a`` as calibrated, ``A`` as defaulted); resumes reuse them."""

    lower: np.ndarray
    upper: np.ndarray
    a: float | None
    A: float
    c: float
    alpha: float
    gamma: float
    q: int
    seed: int
    max_step: float | None
    initial_step: float
    log_loss: bool = False
    gain_replications: int = 1
    block_ratio: float | None = None
    max_pair_ratio: float | None = None


@dataclass(frozen=True, eq=False)
class SPSAResult:
    """SPSA's outcome, scipy-style.

    ``x`` is the final iterate ``theta_nit`` (the paper's output, and where a resumed run
    continues); it has not itself been simulated. ``x_best`` is the iterate whose perturbed
    points had the lowest mean loss, and ``fun`` is that mean loss. ``status`` is 0 when
    the travel-time rule fired (``success``), 1 at ``max_iter``, 2 when ``callback`` stopped it.
    After :func:`with_verification`, ``chosen`` names the candidate (see
    :func:`final_candidates`) that re-simulated best, ``verification`` holds each
    candidate's mean loss, and :attr:`calibrated` is that point; otherwise it is ``x``.
    """

    x: np.ndarray
    x_best: np.ndarray
    fun: float
    success: bool
    status: int
    message: str
    nit: int
    nfev: int
    history: tuple[SPSAIteration, ...]
    names: tuple[str, ...]
    options: SPSAOptions
    x_chosen: np.ndarray | None = None
    chosen: str = "final iterate"
    verification: Mapping[str, float] = field(default_factory=dict)

    @property
    def calibrated(self) -> np.ndarray:
        """Return the answer: the verified choice if there was one, else the final iterate."""
        return self.x if self.x_chosen is None else self.x_chosen

    def history_frame(self, info: Mapping[str, str] | None = None) -> pd.DataFrame:
        """Return the convergence report: one row per iteration, theta columns named by ``names``.

        ``info`` maps a key of the evaluations' ``info`` to ``"min"``, ``"max"`` or ``"sum"``
        over the iteration's evaluations, as column ``<key>_<how>`` (missing keys: NaN).
        """
        how: dict[str, Callable[[list[float]], Any]] = {"min": np.nanmin, "max": np.nanmax, "sum": np.nansum}
        rows = []
        for rec in self.history:
            row: dict[str, Any] = {"k": rec.k}
            row.update(zip(self.names, rec.theta.tolist(), strict=True))
            row |= {
                "loss": rec.loss,
                "loss_plus": float(np.mean(rec.loss_plus)),
                "loss_minus": float(np.mean(rec.loss_minus)),
                "total_travel_time_s": rec.total_travel_time_s,
                "relative_change": rec.relative_change,
                "a_k": rec.a_k,
                "c_k": rec.c_k,
                "step_max": float(np.max(np.abs(rec.step))),
                "blocked": rec.blocked,
            }
            row.update(zip((f"gradient_{n}" for n in self.names), rec.gradient.tolist(), strict=True))
            for key, agg in (info or {}).items():
                values = [float(ev.get(key, np.nan)) for ev in rec.info]
                row[f"{key}_{agg}"] = float(how[agg](values)) if not np.isnan(values).all() else np.nan
            rows.append(row)
        return pd.DataFrame(rows)


def spsa_points(
    theta: np.ndarray,
    k: int,
    *,
    c: float = DEFAULT_C,
    gamma: float = DEFAULT_GAMMA,
    q: int = 1,
    seed: int = 0,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Return iteration ``k``'s ``2 q`` perturbed points ``[plus_0, minus_0, plus_1, ...]``.

    ``theta ± c_k Δ`` with ``c_k = c / (k + 1) ** gamma`` and Bernoulli ±1 ``Δ`` drawn from
    ``default_rng([seed, k, r])`` for replication ``r``, so the points depend on nothing but
    the arguments. Points are projected into ``[lower, upper]`` (default the unit box).
    """
    theta = _vector(theta, "theta")
    lower, upper = _bounds(lower, upper, theta.size)
    _check_inside(theta, lower, upper, "theta")
    if k < 0 or q < 1 or seed < 0 or c <= 0:
        msg = f"Need k >= 0, q >= 1, seed >= 0 and c > 0; got k={k}, q={q}, seed={seed}, c={c}."
        raise InputError(msg)
    c_k = c / (k + 1) ** gamma
    points = []
    for r in range(q):
        delta = np.random.default_rng([seed, k, r]).integers(0, 2, size=theta.size) * 2.0 - 1.0
        # Projection rather than shrinking c_k per coordinate: shrinking would make the
        # perturbation vanish for a coordinate on the boundary, and the optimum is often there.
        points.append(np.clip(theta + c_k * delta, lower, upper))
        points.append(np.clip(theta - c_k * delta, lower, upper))
    return points


def spsa_minimize(
    evaluate_batch: Callable[[list[np.ndarray]], Sequence[Evaluation]],
    x0: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    a: float | None = None,
    c: float = DEFAULT_C,
    A: float | None = None,  # Spall's name for the stability constant
    alpha: float = DEFAULT_ALPHA,
    gamma: float = DEFAULT_GAMMA,
    q: int = 1,
    max_iter: int = 25,
    tol: float = 0.002,
    patience: int = 1,
    min_iter: int = 0,
    max_step: float | None = 0.2,
    initial_step: float = 0.1,
    gain_replications: int = 1,
    seed: int = 0,
    callback: Callable[[SPSAIteration], bool | None] | None = None,
    resume_from: SPSAResult | None = None,
    log_loss: bool = False,
    block_ratio: float | None = None,
    max_pair_ratio: float | None = None,
) -> SPSAResult:
    """Return the SPSA minimiser of a noisy loss over a box, evaluating 2q points per call.

    Parameters
    ----------
    evaluate_batch
        Takes iteration k's points ``[plus_0, minus_0, ..., plus_{q-1}, minus_{q-1}]`` (see
        `spsa_points`) and returns one `Evaluation` per point, in order.
    x0
        Starting point, inside ``[lower, upper]``.
    names
        Parameter names for `SPSAResult.history_frame`; default ``theta_0, theta_1, ...``.
    lower, upper
        Box bounds; default the unit box (``x`` is normalised by the caller).
    a, c, A, alpha, gamma
        Gains ``a_k = a / (k + 1 + A) ** alpha`` and ``c_k = c / (k + 1) ** gamma``. ``A``
        defaults to 10% of ``max_iter``. If ``a`` is None it is calibrated on the first
        non-zero gradient estimate ``g`` so that step moves ``initial_step`` in its largest
        coordinate, ``a = initial_step * (k + 1 + A) ** alpha / max|g|`` (Spall's guideline);
        with ``gain_replications`` > 1, ``max|g|`` is averaged over that many estimates.
    q
        Replications per iteration: q independent perturbations, gradient estimates averaged.
    max_iter
        Iteration cap, counting the iterations of ``resume_from``.
    tol
        Stop when the mean total travel time of an iteration's evaluations (mean loss where
        any evaluation has none) changes by less than ``tol`` relative to the previous
        iteration's; 0 disables the rule. The quantity is measured at the perturbed points,
        since ``theta_k`` itself is never simulated.
    patience
        How many consecutive iterations the ``tol`` rule must hold before it stops the run.
        The paper's rule is ``patience=1``; with a noisy simulation loss one small change
        happens by chance (measured on the demo twin: a stop at iteration 9 of 25, far from
        the optimum), so the supply stage uses 3.
    min_iter
        Iterations that must be done before the ``tol`` rule may stop the run (0: from the
        first). Total travel time is dominated by the trips that flow freely and barely moves
        while the queues change: on the demo twin it held within 0.2 % for three iterations
        in a row at iteration 5 of 25 while the loss was still falling by 5-10 % an iteration.
    max_step
        Cap on the largest coordinate of the first step; larger steps are scaled down,
        keeping their direction. The cap shrinks as the gain does,
        ``max_step * ((1 + A) / (k + 1 + A)) ** alpha``: a constant cap that binds turns SPSA
        into steps of constant size that never settle (seen on the demo twin, where every
        step hit it and θ wandered across the box). None disables it.
    initial_step
        Target size of the first step when ``a`` is calibrated.
    gain_replications
        Gradient estimates at ``x0`` that calibrate ``a`` (iteration 0 then evaluates
        ``2 max(q, gain_replications)`` points, all at once). One estimate is a poor scale:
        on the demo twin its ± losses differed by 1 % where later ones differed by 15-20 %,
        so ``a`` came out ten times too large and every later step hit ``max_step``.
    seed
        Seed of the perturbations; iteration k's replication r uses ``default_rng([seed, k, r])``.
    callback
        Called with each iteration's record; returning True stops the run.
    log_loss
        Estimate the gradient of ``log L`` instead of ``L`` (losses must be positive). The
        minimiser is the same; a simulation loss that jumps by orders of magnitude where
        the network gridlocks then no longer dominates every gradient estimate. Records
        keep the raw losses.
    block_ratio
        Step blocking (after Spall 1998, section 5): when every point of an iteration lost
        more than ``block_ratio`` times the lowest iteration mean so far, the next iterate is
        that best iterate instead of ``theta + step``, and such iterations never count
        towards the ``tol`` rule. Near capacity the loss has high ground where neither side of
        the perturbation forms the queues: L+ ≈ L−, so the gradient and the steps vanish and
        the ``tol`` rule reads the standstill as convergence (measured on the demo twin: stuck at
        2.6 times the best loss from iteration 9, stopped at 13 of 25). None disables it.
    max_pair_ratio
        With ``log_loss``: the largest ratio between the two sides of one ± pair that its
        difference quotient counts (``|log L+ − log L−|`` is clipped at ``log max_pair_ratio``).
        A gridlocked side loses hundreds of times the other; unclipped, that one pair outweighs
        the iteration's other replications twenty to one and throws the step along its random
        direction, away from the queues (jam twin: three such iterations took back
        `meso_taujj`'s climb towards the truth). Clipped, it still says "not that way" as
        strongly as a pair whose one side lost ``max_pair_ratio`` times the other (at 2 on that
        draw `meso_taujj` came no nearer the truth). None: no clip.
    resume_from
        A previous result to continue: its history is kept, its ``x`` is the next ``theta``,
        and its resolved ``a`` and ``A`` are reused when ``a``/``A`` are None. The other gain,
        bound and seed options must match it. A run whose stopping rule already fired returns
        at once, so resuming is idempotent.

    Returns
    -------
    SPSAResult
        Not converging is reported in ``success``/``status``/``message``, never raised.
    """
    x0 = _vector(x0, "x0")
    p = x0.size
    lower, upper = _bounds(lower, upper, p)
    _check_inside(x0, lower, upper, "x0")
    names = tuple(f"theta_{i}" for i in range(p)) if names is None else tuple(names)
    if len(names) != p or len(set(names)) != p:
        msg = f"`names` must be {p} distinct names, one per coordinate of x0; got {names}."
        raise InputError(msg)
    _check_options(a=a, c=c, A=A, q=q, max_iter=max_iter, tol=tol, max_step=max_step,
                   initial_step=initial_step, seed=seed, patience=patience, min_iter=min_iter,
                   gain_replications=gain_replications, block_ratio=block_ratio,
                   max_pair_ratio=max_pair_ratio)
    if max_pair_ratio is not None and not log_loss:
        msg = "`max_pair_ratio` clips the pairs' log-loss differences: it needs `log_loss=True`."
        raise InputError(msg)

    history: list[SPSAIteration] = []
    theta = x0
    if resume_from is not None:
        if A is None:
            A = resume_from.options.A
        if a is None:
            a = resume_from.options.a
        history = list(resume_from.history)
        theta = resume_from.x
    options = SPSAOptions(
        lower=_frozen(lower), upper=_frozen(upper), a=a, A=0.1 * max_iter if A is None else A,
        c=c, alpha=alpha, gamma=gamma, q=q, seed=seed, max_step=max_step, initial_step=initial_step,
        gain_replications=gain_replications,
        log_loss=log_loss, block_ratio=block_ratio, max_pair_ratio=max_pair_ratio,
    )
    if resume_from is not None:
        _check_resume(resume_from, options, x0, names)

    def converged() -> bool:
        recent = history[-patience:]
        # A standstill far above the best loss is a plateau, not convergence.
        best = min((rec.loss for rec in history), default=np.inf)
        return len(history) >= min_iter and len(recent) == patience and all(
            rec.relative_change < tol and not _on_plateau(rec, best, block_ratio) for rec in recent)

    status = 0 if converged() else None
    while status is None:
        k = len(history)
        if k >= max_iter:
            status = 1
            break
        record = _iterate(evaluate_batch, theta, k, options)
        if options.a is None and record.a_k > 0:
            options = dataclasses.replace(options, a=record.a_k * (k + 1 + options.A) ** alpha)
        if history:
            record = _with_relative_change(record, history[-1])
            best = min(history, key=lambda rec: rec.loss)
            if _on_plateau(record, best.loss, block_ratio):  # step blocking: back to the best iterate
                record = dataclasses.replace(record, theta_next=best.theta, blocked=True,
                                             step=_frozen(best.theta - record.theta))
        history.append(record)
        stop_requested = callback(record) if callback is not None else None
        if converged():
            status = 0
        elif stop_requested:
            status = 2
        theta = record.theta_next

    best = min(history, key=lambda rec: rec.loss)
    return SPSAResult(
        x=_frozen(theta), x_best=best.theta, fun=best.loss, success=status == 0, status=status,
        message=_MESSAGES[status], nit=len(history), nfev=sum(2 * len(rec.loss_plus) for rec in history),
        history=tuple(history), names=names, options=options,
    )


def _iterate(
    evaluate_batch: Callable[[list[np.ndarray]], Sequence[Evaluation]],
    theta: np.ndarray,
    k: int,
    options: SPSAOptions,
) -> SPSAIteration:
    """Return iteration k's record: evaluate the perturbed points, estimate, step, project."""
    o = options
    q = max(o.q, o.gain_replications) if o.a is None else o.q  # more estimates while `a` is unknown
    points = spsa_points(
        theta, k, c=o.c, gamma=o.gamma, q=q, seed=o.seed, lower=o.lower, upper=o.upper
    )
    evaluations = list(evaluate_batch([pt.copy() for pt in points]))
    _check_evaluations(evaluations, len(points), k)
    losses = np.array([ev.loss for ev in evaluations], dtype=float)
    descended = np.log(np.maximum(losses, 1e-12)) if o.log_loss else losses
    plus, minus = points[0::2], points[1::2]
    # The actual difference of the projected points, not 2 c_k Δ: after projection the two
    # points may be closer than 2 c_k, and dividing by 2 c_k would understate the slope.
    pairs = zip(descended[0::2], descended[1::2], plus, minus, strict=True)
    pair_cap = np.inf if o.max_pair_ratio is None else np.log(o.max_pair_ratio)
    estimates = np.array([np.clip(lp - lm, -pair_cap, pair_cap) / (tp - tm) for lp, lm, tp, tm in pairs])
    gradient = estimates.mean(axis=0)
    largest_gradient = float(np.mean(np.max(np.abs(estimates), axis=1)))
    if o.a is not None:
        a_k = o.a / (k + 1 + o.A) ** o.alpha
    elif largest_gradient > 0:
        a_k = o.initial_step / largest_gradient  # the calibration of `a`, at this k
    else:
        a_k = 0.0  # a flat first estimate says nothing about scale: wait for one that does
    step = -a_k * gradient
    # One unlucky perturbation (a noisy simulation, a gridlock) can give a huge difference
    # quotient; capping the step keeps it from throwing theta across the box.
    largest_step = float(np.max(np.abs(step)))
    cap = None if o.max_step is None else o.max_step * ((1 + o.A) / (k + 1 + o.A)) ** o.alpha
    if cap is not None and largest_step > cap:
        step *= cap / largest_step
    theta_next = np.clip(theta + step, o.lower, o.upper)
    travel_times = [ev.total_travel_time_s for ev in evaluations if ev.total_travel_time_s is not None]
    return SPSAIteration(
        k=k, theta=_frozen(theta),
        theta_plus=tuple(map(_frozen, plus)), theta_minus=tuple(map(_frozen, minus)),
        loss_plus=tuple(losses[0::2].tolist()), loss_minus=tuple(losses[1::2].tolist()),
        gradient=_frozen(gradient), step=_frozen(theta_next - theta), theta_next=_frozen(theta_next),
        a_k=a_k, c_k=o.c / (k + 1) ** o.gamma, loss=float(losses.mean()),
        total_travel_time_s=float(np.mean(travel_times)) if len(travel_times) == len(evaluations) else None,
        relative_change=float("nan"), info=tuple(ev.info for ev in evaluations),
    )


def _with_relative_change(record: SPSAIteration, previous: SPSAIteration) -> SPSAIteration:
    """Return ``record`` with the relative change of the stopping quantity since ``previous``."""
    if (record.total_travel_time_s is None) != (previous.total_travel_time_s is None):
        return record  # travel time on one side only: the two quantities are not comparable
    now, before = record.total_travel_time_s, previous.total_travel_time_s
    if now is None or before is None:  # neither has travel times: the loss is the stopping quantity
        now, before = record.loss, previous.loss
    change = abs(now - before) / max(abs(before), np.finfo(float).tiny)
    return dataclasses.replace(record, relative_change=change)


def _on_plateau(record: SPSAIteration, best_loss: float, block_ratio: float | None) -> bool:
    """Return whether every point of ``record`` lost over ``block_ratio`` × ``best_loss`` (the best iteration mean).

    One low side is not a plateau: its difference quotient points off the high ground, and that step is kept.
    """
    return block_ratio is not None and min(record.loss_plus + record.loss_minus) > block_ratio * best_loss


def _vector(values: np.ndarray, name: str) -> np.ndarray:
    """Return ``values`` as a finite 1-d float array."""
    array = np.array(values, dtype=float)
    if array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)):
        msg = f"`{name}` must be a non-empty 1-d array of finite numbers; got {values!r}."
        raise InputError(msg)
    return array


def _bounds(lower: np.ndarray | None, upper: np.ndarray | None, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the box bounds as length-p arrays, the unit box by default."""
    lower = np.zeros(p) if lower is None else _vector(np.atleast_1d(lower), "lower")
    upper = np.ones(p) if upper is None else _vector(np.atleast_1d(upper), "upper")
    if lower.size not in (1, p) or upper.size not in (1, p):
        msg = f"`lower` and `upper` must be scalars or {p} long; got {lower.size} and {upper.size}."
        raise InputError(msg)
    lower, upper = np.broadcast_to(lower, p), np.broadcast_to(upper, p)
    if not np.all(lower < upper):
        msg = f"`lower` must be below `upper` in every coordinate; got lower={lower}, upper={upper}."
        raise InputError(msg)
    return lower.astype(float), upper.astype(float)


def _check_inside(theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, name: str) -> None:
    """Raise if ``theta`` has the wrong length or lies outside the box."""
    if theta.shape != lower.shape or np.any(theta < lower) or np.any(theta > upper):
        msg = f"`{name}` must have {lower.size} coordinates within [lower, upper]; got {theta}."
        raise InputError(msg)


def _check_options(**options: Any) -> None:
    """Raise on an option outside its range (one message naming every bad option)."""
    def count(v: Any, least: int) -> bool:
        return isinstance(v, int | np.integer) and not isinstance(v, bool) and bool(v >= least)

    rules = {
        "a": lambda v: v is None or v > 0, "c": lambda v: v > 0, "A": lambda v: v is None or v >= 0,
        "q": lambda v: count(v, 1), "max_iter": lambda v: count(v, 1), "tol": lambda v: v >= 0,
        "max_step": lambda v: v is None or v > 0, "initial_step": lambda v: v > 0,
        "seed": lambda v: count(v, 0), "patience": lambda v: count(v, 1), "min_iter": lambda v: count(v, 0),
        "gain_replications": lambda v: count(v, 1),
        "block_ratio": lambda v: v is None or v > 1,
        "max_pair_ratio": lambda v: v is None or v > 1,
    }
    bad = [f"{name}={value!r}" for name, value in options.items() if not rules[name](value)]
    if bad:
        msg = ("Invalid SPSA options: " + ", ".join(bad) + " (a, c, max_step, initial_step > 0; "
               "A, tol >= 0; q, max_iter, patience integers >= 1; seed, min_iter integers >= 0; "
               "block_ratio, max_pair_ratio > 1).")
        raise InputError(msg)


def _check_resume(
    previous: SPSAResult, options: SPSAOptions, x0: np.ndarray, names: tuple[str, ...]
) -> None:
    """Raise unless ``previous`` was run from ``x0`` with the same settings."""
    mismatched = [
        f"{f.name}: {getattr(previous.options, f.name)!r} != {getattr(options, f.name)!r}"
        for f in dataclasses.fields(SPSAOptions)
        if not np.array_equal(getattr(previous.options, f.name), getattr(options, f.name))
    ]
    if not np.array_equal(previous.history[0].theta, x0):
        mismatched.append(f"x0: {previous.history[0].theta} != {x0}")
    if previous.names != names:
        mismatched.append(f"names: {previous.names} != {names}")
    if mismatched:
        msg = "`resume_from` was run with other settings; " + "; ".join(mismatched) + "."
        raise InputError(msg)


def _check_evaluations(evaluations: list[Any], expected: int, k: int) -> None:
    """Raise unless ``evaluate_batch`` gave one `Evaluation` with a finite loss per point."""
    if len(evaluations) != expected or not all(isinstance(ev, Evaluation) for ev in evaluations):
        msg = (f"SPSA iteration {k}: `evaluate_batch` must return {expected} Evaluation objects; "
               f"got {evaluations!r}.")
        raise InputError(msg)
    bad = [i for i, ev in enumerate(evaluations) if not np.isfinite(ev.loss)]
    if bad:
        msg = (f"SPSA iteration {k}: points {bad} returned a non-finite loss "
               f"({[evaluations[i].loss for i in bad]}); the gradient estimate would be undefined.")
        raise EstimationError(msg)


def _frozen(array: np.ndarray) -> np.ndarray:
    """Return a read-only copy, so the frozen records really are frozen."""
    copy = np.array(array, dtype=float)
    copy.setflags(write=False)
    return copy


def final_candidates(result: SPSAResult) -> dict[str, np.ndarray]:
    """Return the points worth re-simulating before one is taken as SPSA's answer.

    ``final iterate`` is the paper's output (``result.x``). Near capacity the loss has a
    cliff — a long queue forms or it does not — narrower than SPSA's steps, and the
    iterates hop across it to the end: on the demo twin the final iterate landed on the
    wrong side by the parity of the last step. So the choice also weighs ``best point``
    (the perturbed point with the lowest loss), ``best iterate`` (``result.x_best``) and
    ``second-half average`` (the mean iterate of the second half of the run). Points that
    coincide are listed once, under the first name.
    """
    if not result.history:
        return {"final iterate": _frozen(result.x)}
    evaluated = [(loss, point) for rec in result.history
                 for loss, point in zip(rec.loss_plus + rec.loss_minus, rec.theta_plus + rec.theta_minus, strict=True)]
    half = [rec.theta for rec in result.history[len(result.history) // 2:]]
    named = {
        "final iterate": result.x,
        "best point": min(evaluated, key=lambda pair: pair[0])[1],
        "best iterate": result.x_best,
        "second-half average": np.mean(half, axis=0),
    }
    candidates: dict[str, np.ndarray] = {}
    for name, point in named.items():
        if not any(np.allclose(point, seen) for seen in candidates.values()):
            candidates[name] = _frozen(np.asarray(point, dtype=float))
    return candidates


def with_verification(result: SPSAResult, candidates: Mapping[str, np.ndarray],
                      losses: Mapping[str, Sequence[float]]) -> SPSAResult:
    """Return ``result`` with the candidate of lowest mean re-simulated loss as its answer."""
    if not candidates or set(candidates) != set(losses) or not all(len(v) for v in losses.values()):
        msg = f"need a non-empty loss list for every candidate; got {sorted(losses)} for {sorted(candidates)}."
        raise InputError(msg)
    means = {name: float(np.mean(values)) for name, values in losses.items()}
    chosen = min(means, key=means.__getitem__)
    return dataclasses.replace(result, x_chosen=_frozen(np.asarray(candidates[chosen], dtype=float)),
                               chosen=chosen, verification=means)
