"""Parameter screening before SPSA: which parameters move the loss more than seed noise.

A city's loss depends on a few of the supply parameters; the others only add
dimensions in which SPSA's gradient estimate is noise. Screening runs a small design
of points in the normalised box u ∈ [0, 1]^p and measures each parameter's
*elementary effect* — the change of the loss when that parameter alone moves by a
step — against the loss's *seed noise*: its spread over replicate runs at the same
point with other simulation seeds.

Two designs:

* ``"oat"`` (one at a time, radial): from the starting point x0, each parameter alone
  moved by ``step`` toward the farther end of its range; p + 1 runs (+1 for each
  *context*, a start point where a parameter that needs another one switched on, such as
  the rerouting period, can act at all).
* ``"morris"`` (Morris 1991; μ* of Campolongo, Cariboni & Saltelli 2007): ``trajectories``
  random paths on a ``levels``-level grid, each moving every parameter once by
  Δ = levels / (2 (levels − 1)); r (p + 1) runs. Effects are averaged over random points,
  so interactions show (σ) and a parameter that acts only where another is switched on
  is seen.

Both add ``noise_replicates`` runs at x0 with other seeds. All design runs share one
seed (common random numbers: an effect is the parameter's, not two random streams'), so
the seed noise of one run bounds an effect's noise from above.

The keep rule: a parameter is kept when its effect (OAT: |ΔL|; Morris: μ* = mean |ΔL|)
exceeds ``keep_ratio`` × √2 × the seed noise (the standard deviation of the replicate
losses; √2 for a difference of two runs). When none does (and none is kept regardless,
below), the one with the largest effect is kept, and the result says so.

A parameter may also be kept *whatever its effect* (``keep``), for a reason the caller
gives: the jam headways when the probes show queues (`kept_for_queues`). One-at-a-time
moves from a start point where the model forms too little queue cannot see a parameter
that acts only in a jam.

No SUMO here: the caller's batch function evaluates the design's points (all at once,
so they can run side by side) — a city's loss in SUMO, or an analytic function in tests.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pandas as pd

from calibration._errors import InputError
from calibration.spsa import Evaluation

__all__ = ["Move", "ScreeningDesign", "ScreeningResult", "kept_for_queues", "morris_design", "oat_design",
           "screen", "screen_parameters"]

Method = Literal["oat", "morris"]


@dataclass(frozen=True)
class Move:
    """One elementary effect: parameter ``index`` moved, from design row ``start`` to row ``end``."""

    index: int
    start: int
    end: int


@dataclass(frozen=True, eq=False)
class ScreeningDesign:
    """The runs of a screening.

    Attributes
    ----------
    names
        The screened parameters, in the order of the points' columns.
    method
        ``"oat"`` or ``"morris"``.
    points
        (n_runs, p) normalised points.
    replicates
        (n_runs,) replicate number of each run: 0 for the design (one shared seed),
        1, 2, ... for the noise replicates at x0 (each another seed).
    moves
        The elementary effects the design measures.
    noise_rows
        The rows at x0 whose losses give the seed noise (replicate 0 included).
    roles
        What each run is, for logs and task names (``base``, ``context``, ``move``,
        ``noise``).
    step
        The normalised step of each move (Morris: Δ).
    """

    names: tuple[str, ...]
    method: str
    points: np.ndarray
    replicates: np.ndarray
    moves: tuple[Move, ...]
    noise_rows: tuple[int, ...]
    roles: tuple[str, ...]
    step: float

    @property
    def n_runs(self) -> int:
        """Return the number of simulation runs of the design."""
        return len(self.points)


def _with_noise(names, method, rows, roles, moves, x0, noise_replicates, step) -> ScreeningDesign:
    """Return the design with ``noise_replicates`` runs at x0 (other seeds) appended."""
    x0_row = next(i for i, role in enumerate(roles) if role == "base")
    replicates = [0] * len(rows)
    noise_rows = [x0_row]
    for r in range(1, noise_replicates + 1):
        noise_rows.append(len(rows))
        rows.append(np.asarray(x0, dtype=float))
        roles.append(f"noise-{r}")
        replicates.append(r)
    return ScreeningDesign(tuple(names), method, np.vstack(rows), np.asarray(replicates, dtype=int),
                           tuple(moves), tuple(noise_rows), tuple(roles), float(step))


def _check_box(x0: np.ndarray, names: Sequence[str]) -> np.ndarray:
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 1 or len(x0) != len(names) or not len(names):
        msg = f"x0 has shape {x0.shape} but there are {len(names)} parameter names; give one value per name."
        raise InputError(msg)
    if ((x0 < 0) | (x0 > 1)).any():
        msg = f"x0 must lie in the unit box [0, 1]^p (normalised parameters); got {x0}."
        raise InputError(msg)
    return x0


def oat_design(
    x0: np.ndarray, *, names: Sequence[str], step: float = 0.25,
    contexts: Mapping[str, Mapping[str, float]] | None = None, noise_replicates: int = 2,
) -> ScreeningDesign:
    """Return the one-at-a-time design around ``x0``: each parameter alone moved by ``step``.

    Each parameter moves toward the farther end of its range (a parameter at a bound
    moves inward), by ``step`` or to that end if it is nearer. ``contexts`` maps a name to
    the normalised values of other parameters it needs (``{"rerouting_period":
    {"rerouting_probability": 0.5}}``): it is moved from x0 with those set, a start run
    shared by every parameter with the same context.
    """
    x0 = _check_box(x0, names)
    if not 0 < step <= 1:
        msg = f"step must lie in (0, 1] (a share of each parameter's range); got {step}."
        raise InputError(msg)
    index = {name: i for i, name in enumerate(names)}
    rows: list[np.ndarray] = [x0.copy()]
    roles = ["base"]
    starts: dict[tuple, int] = {(): 0}
    moves: list[Move] = []
    for i, name in enumerate(names):
        context = {index[k]: float(v) for k, v in (contexts or {}).get(name, {}).items() if k in index}
        key = tuple(sorted(context.items()))
        if key not in starts:
            start_point = x0.copy()
            for j, value in context.items():
                start_point[j] = value
            starts[key] = len(rows)
            rows.append(start_point)
            roles.append("context")
        start = starts[key]
        end_point = rows[start].copy()
        up = 1.0 - end_point[i] >= end_point[i]
        end_point[i] = min(end_point[i] + step, 1.0) if up else max(end_point[i] - step, 0.0)
        moves.append(Move(i, start, len(rows)))
        rows.append(end_point)
        roles.append(f"move-{name}")
    return _with_noise(names, "oat", rows, roles, moves, x0, noise_replicates, step)


def morris_design(
    x0: np.ndarray, *, names: Sequence[str], trajectories: int = 4, levels: int = 4,
    noise_replicates: int = 2, random_state: int | np.random.Generator | None = None,
) -> ScreeningDesign:
    """Return Morris's design: ``trajectories`` random one-at-a-time paths on a ``levels`` grid.

    Each path starts at a random grid point and moves every parameter once, in random
    order, by Δ = levels / (2 (levels − 1)) — up where it stays in the box, else down.
    ``x0`` is where the noise replicates run (and run 0 of the design, its base).
    """
    x0 = _check_box(x0, names)
    if levels < 2 or levels % 2 or trajectories < 1:
        msg = f"Morris needs an even number of levels ≥ 2 and ≥ 1 trajectory; got levels={levels}, " \
              f"trajectories={trajectories}."
        raise InputError(msg)
    rng = np.random.default_rng(random_state)
    p = len(names)
    delta = levels / (2 * (levels - 1))
    grid = np.linspace(0.0, 1.0, levels)
    rows: list[np.ndarray] = [x0.copy()]
    roles = ["base"]
    moves: list[Move] = []
    for t in range(trajectories):
        point = rng.choice(grid, size=p)
        rows.append(point.copy())
        roles.append(f"trajectory-{t}")
        for i in rng.permutation(p):
            start = len(rows) - 1
            up = point[i] + delta <= 1.0 + 1e-12
            point[i] = min(point[i] + delta, 1.0) if up else max(point[i] - delta, 0.0)
            moves.append(Move(int(i), start, len(rows)))
            rows.append(point.copy())
            roles.append(f"trajectory-{t}-{names[i]}")
    return _with_noise(names, "morris", rows, roles, moves, x0, noise_replicates, delta)


@dataclass(frozen=True, eq=False)
class ScreeningResult:
    """What a screening found, scipy-style.

    Attributes
    ----------
    names
        The screened parameters.
    kept
        Those whose effect exceeds the threshold, and those kept regardless (by the
        order of ``names``).
    effect_s2
        Mean change of the loss as the parameter rises by one step (s² for a
        travel-time MSE); a move down counts with its sign turned.
    abs_effect_s2
        OAT: |ΔL|; Morris: μ*, the mean of |ΔL| over trajectories.
    sigma_s2
        Morris: the standard deviation of ΔL over trajectories (interactions,
        non-linearity); NaN for OAT.
    noise_s2
        The standard deviation of the loss over the replicate runs at x0 (seeds).
    threshold_s2
        ``keep_ratio`` × √2 × ``noise_s2``.
    base_loss_s2
        Mean loss at x0 over the replicates.
    nfev
        Runs evaluated (the screening's cost).
    fallback
        True when no effect exceeded the threshold and the largest was kept.
    message
        One sentence on the outcome.
    losses
        Every run's loss, in design order; ``design`` the runs; ``info`` each run's
        ``Evaluation.info`` when the batch function gave Evaluations.
    wall_time_s
        How long the batch of runs took.
    kept_regardless
        The parameters kept whatever their effect; ``kept_reason`` says why.
    """

    names: tuple[str, ...]
    kept: tuple[str, ...]
    effect_s2: np.ndarray
    abs_effect_s2: np.ndarray
    sigma_s2: np.ndarray
    noise_s2: float
    threshold_s2: float
    base_loss_s2: float
    keep_ratio: float
    nfev: int
    fallback: bool
    message: str
    losses: np.ndarray
    design: ScreeningDesign
    info: tuple[Mapping, ...] = field(default_factory=tuple)
    wall_time_s: float = float("nan")
    kept_regardless: tuple[str, ...] = ()
    kept_reason: str = ""

    @property
    def method(self) -> str:
        """Return the design's method."""
        return self.design.method

    @property
    def dropped(self) -> tuple[str, ...]:
        """Return the screened-out parameter names."""
        return tuple(n for n in self.names if n not in self.kept)

    @property
    def regardless_label(self) -> str:
        """Return what the report's ``kept_because`` says of a parameter kept only because it was asked."""
        return self.kept_reason or "kept regardless"

    def _why(self, name: str, ratio: float) -> str:
        if name not in self.kept:
            return ""
        if name in self.kept_regardless and not ratio > 1:
            return self.regardless_label
        return "largest effect" if self.fallback else "effect"

    def report(self) -> pd.DataFrame:
        """Return one row per parameter, largest effect first: effect, noise, their ratio, kept and why."""
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = self.abs_effect_s2 / self.threshold_s2 if self.threshold_s2 > 0 else \
                np.where(self.abs_effect_s2 > 0, np.inf, 0.0)
        frame = pd.DataFrame({
            "parameter": list(self.names),
            "effect_s2": self.effect_s2,
            "abs_effect_s2": self.abs_effect_s2,
            "sigma_s2": self.sigma_s2,
            "noise_s2": self.noise_s2,
            "threshold_s2": self.threshold_s2,
            "effect_to_threshold": ratio,
            "kept": [n in self.kept for n in self.names],
            "kept_because": [self._why(n, r) for n, r in zip(self.names, ratio, strict=True)],
        })
        return frame.sort_values("abs_effect_s2", ascending=False, kind="stable").reset_index(drop=True)


def screen(design: ScreeningDesign, losses: Sequence[float], *, keep_ratio: float = 2.0,
           info: Sequence[Mapping] = (), keep: Sequence[str] = (), keep_reason: str = "") -> ScreeningResult:
    """Return the screening result of ``design`` given each run's loss (in design order).

    The parameters in ``keep`` are kept whatever their effect, for ``keep_reason``.
    """
    run_loss = np.asarray(losses, dtype=float)
    if run_loss.shape != (design.n_runs,):
        msg = f"the design has {design.n_runs} runs but {run_loss.shape} losses were given."
        raise InputError(msg)
    if keep_ratio < 0:
        msg = f"keep_ratio must be ≥ 0; got {keep_ratio}."
        raise InputError(msg)
    unknown = sorted(set(keep) - set(design.names))
    if unknown:
        msg = f"keep names {unknown}, which are not screened; keep only from {list(design.names)}."
        raise InputError(msg)
    p = len(design.names)
    changes: list[list[float]] = [[] for _ in range(p)]
    for move in design.moves:
        # the change of L as the parameter *rises* by one step (a move down counts with its sign turned)
        moved = design.points[move.end, move.index] - design.points[move.start, move.index]
        changes[move.index].append((run_loss[move.end] - run_loss[move.start]) * design.step / moved)
    # a move that was not simulated (NaN) counts as no evidence, not as no effect
    effect = np.array([np.nanmean(c) if np.isfinite(c).any() else np.nan for c in changes])
    abs_effect = np.array([np.nanmean(np.abs(c)) if np.isfinite(c).any() else np.nan for c in changes])
    sigma = np.array([np.nanstd(c, ddof=1) if np.isfinite(c).sum() > 1 else np.nan for c in changes]) \
        if design.method == "morris" else np.full(p, np.nan)
    noise_losses = run_loss[list(design.noise_rows)]
    noise = float(np.std(noise_losses, ddof=1)) if len(noise_losses) > 1 else 0.0
    threshold = keep_ratio * np.sqrt(2.0) * noise
    over = np.nan_to_num(abs_effect, nan=-np.inf) > threshold
    # SPSA needs a parameter: with none over the threshold and none kept regardless, the largest
    fallback = not over.any() and not keep
    if fallback:
        largest_index = int(np.nanargmax(np.nan_to_num(abs_effect, nan=-np.inf)))
        over = np.zeros(p, dtype=bool)
        over[largest_index] = True
        largest = design.names[largest_index]
        message = (f"No parameter moved the loss more than {threshold:,.4g} ({keep_ratio:g} × √2 × seed noise "
                   f"{noise:,.4g}); the largest, {largest}, is kept.")
    elif over.any():
        message = (f"{int(over.sum())} of {p} parameters moved the loss more than {threshold:,.4g} "
                   f"({keep_ratio:g} × √2 × seed noise {noise:,.4g}).")
    else:
        message = (f"No parameter moved the loss more than {threshold:,.4g} ({keep_ratio:g} × √2 × seed noise "
                   f"{noise:,.4g}).")
    regardless = tuple(n for n, k in zip(design.names, over, strict=True) if n in keep and not k)
    if regardless:
        message += f" Kept whatever their effect ({keep_reason or 'as asked'}): {', '.join(regardless)}."
    kept = tuple(n for n, k in zip(design.names, over, strict=True) if k or n in keep)
    return ScreeningResult(
        names=design.names, kept=kept, effect_s2=effect, abs_effect_s2=abs_effect, sigma_s2=sigma,
        noise_s2=noise, threshold_s2=float(threshold), base_loss_s2=float(np.mean(noise_losses)),
        keep_ratio=float(keep_ratio), nfev=design.n_runs, fallback=fallback, message=message,
        losses=run_loss, design=design, info=tuple(info), kept_regardless=tuple(keep), kept_reason=keep_reason,
    )


#: A batch of runs: the points and each one's replicate number (0: the design's seed); each
#: run's loss, or its ``Evaluation``.
BatchFunction = Callable[[list[np.ndarray], list[int]], Sequence[float | Evaluation]]


def screen_parameters(
    evaluate_batch: BatchFunction, x0: np.ndarray, *, names: Sequence[str], method: Method = "oat",
    step: float = 0.25, trajectories: int = 4, levels: int = 4, noise_replicates: int = 2,
    keep_ratio: float = 2.0, contexts: Mapping[str, Mapping[str, float]] | None = None,
    random_state: int | np.random.Generator | None = None, keep: Sequence[str] = (), keep_reason: str = "",
) -> ScreeningResult:
    """Return the screening of the parameters ``names`` around ``x0``, every run in one batch.

    ``evaluate_batch(points, replicates)`` returns each point's loss (a number, or an
    ``Evaluation`` whose ``info`` is kept in the result); a replicate number names the seed
    (0 for every design run, r for the r-th noise replicate at x0). ``keep`` are kept
    whatever their effect, for ``keep_reason`` (see `screen`).
    """
    if method == "oat":
        design = oat_design(x0, names=names, step=step, contexts=contexts, noise_replicates=noise_replicates)
    elif method == "morris":
        design = morris_design(x0, names=names, trajectories=trajectories, levels=levels,
                               noise_replicates=noise_replicates, random_state=random_state)
    else:
        msg = f"unknown screening method {method!r}; choose 'oat' or 'morris'."
        raise InputError(msg)
    start = time.perf_counter()
    outcomes = evaluate_batch(list(design.points), [int(r) for r in design.replicates])
    wall_time_s = time.perf_counter() - start
    # an Evaluation (calibration.spsa) carries its run's info beside the loss; a number is a loss
    losses = [float(o.loss) if isinstance(o, Evaluation) else float(o) for o in outcomes]
    info = [dict(o.info or {}) if isinstance(o, Evaluation) else {} for o in outcomes]
    result = screen(design, losses, keep_ratio=keep_ratio, info=info, keep=keep, keep_reason=keep_reason)
    return dataclasses.replace(result, wall_time_s=wall_time_s)


def kept_for_queues(names: Sequence[str], slow_share: float, *, queue_parameters: Sequence[str],
                    queue_share: float | None) -> tuple[tuple[str, ...], str]:
    """Return the screened ``queue_parameters`` to keep whatever their effect, and why (empty: none).

    They are kept when at least ``queue_share`` of the probe trips are slow (below
    cleaning's speed rule): the probes saw queues, and one-at-a-time moves from a start
    point that forms too little queue cannot see a headway that acts only in a jam.
    """
    if queue_share is None or not np.isfinite(slow_share) or slow_share < queue_share:
        return (), ""
    queued = set(queue_parameters)
    keep = tuple(n for n in names if n in queued)
    reason = f"the probes show queues: {slow_share:.1%} of trips slow, ≥ {queue_share:.1%}"
    return keep, reason if keep else ""
