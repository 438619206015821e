"""Network flow estimation: the paper's program 2 in path flow, solved with OSQP (stage 7).

For one :class:`~calibration.assignment.IntervalSystem` this module finds the
path flow y that minimises

    (1ᵀΦy − x̃)² + γ‖y − GΦy‖² + ρ‖W(Ωy − z̃)‖²
    subject to  0 ≤ Φy ≤ α,  0 ≤ y ≤ β,  0 ≤ Ωy ≤ C,

and returns it with the OD flow Φy and the link flow Ωy as a :class:`FlowEstimate`.

Two formulations are built:

* ``"lifted"`` (default) keeps the Hessian sparse by moving the total-trips
  residual and the counted-link residuals into auxiliary variables tied to y
  by equality rows, and adds link-capacity rows lazily, only for links whose
  capacity the current solution exceeds.
* ``"naive"`` expands every term in y (a dense M×M Hessian from the 1ᵀy term)
  with every capacity row; it exists to check and benchmark the lifted one.

On a random Birmingham-sized instance (3,540 OD pairs, 15,000 paths, about
3,000 links; ``benchmarks/bench_flow_qp.py``) the capacity rows are what makes
OSQP slow: lifted with lazy rows 0.1-0.3 s (0.09 s when no capacity binds,
3 solves and 170 rows when 91 links start over capacity), lifted with every
capacity row 6.6 s, naive more than 180 s (57 s already at 3,000 paths).
At the default tolerances the lifted objective is also the more accurate
one (within 1e-4 of a tight solve where the naive one is off by about 1%).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import osqp
import pandas as pd
import scipy.sparse as sp

from calibration._errors import EstimationError, InputError
from calibration.assignment import IntervalSystem

__all__ = ["FlowEstimate", "ObjectiveTerms", "SolveRound", "estimate_flows", "objective_terms"]

# Links whose flow is above this share of capacity join the violated ones when
# rows are added: the re-solve pushes flow onto its neighbours, and adding the
# nearly binding rows too saves rounds.
_CAPACITY_MARGIN = 0.05

_STATUS_SOLVED = "solved"
_STATUS_INACCURATE = "solved inaccurate"


@dataclass(frozen=True)
class ObjectiveTerms:
    """The three terms of the program's objective at a solution, in veh².

    Attributes
    ----------
    total_trips : float
        ``(1ᵀΦy − x̃)²``.
    assignment : float
        ``γ‖y − GΦy‖²``, weight included.
    link_count : float
        ``ρ‖W(Ωy − z̃)‖²``, weight included.
    """

    total_trips: float
    assignment: float
    link_count: float

    @property
    def value(self) -> float:
        """Return the objective, the sum of the three terms."""
        return self.total_trips + self.assignment + self.link_count


@dataclass(frozen=True)
class SolveRound:
    """One OSQP solve of the lazy-capacity loop.

    Attributes
    ----------
    capacity_rows : int
        Link-capacity rows in this solve.
    rows_added : int
        Rows its solution made the next solve add (0 in the last round).
    status : str
        OSQP status.
    iterations : int
        ADMM iterations.
    solve_time_s : float
        OSQP run time (setup, factorisation and solve).
    max_capacity_excess_veh : float
        Largest ``Ωy − C`` over all links at its solution, 0 if none exceeds.
    """

    capacity_rows: int
    rows_added: int
    status: str
    iterations: int
    solve_time_s: float
    max_capacity_excess_veh: float


@dataclass(frozen=True, eq=False)
class FlowEstimate:
    """The solution of the flow program for one interval.

    Attributes
    ----------
    interval : int
        The :attr:`IntervalSystem.interval` it solves.
    path_flow : numpy.ndarray
        y, vehicles per path in the interval, aligned with ``system.path_ids``.
    od_flow : numpy.ndarray
        x = Φy, aligned with ``system.od_ids``.
    link_flow : numpy.ndarray
        z = Ωy, aligned with ``system.edge_ids``.
    status : str
        OSQP status of the last solve, ``"solved"`` or ``"solved inaccurate"``.
    success : bool
        True if the last solve met the requested tolerances (status
        ``"solved"``). Link flows are then within capacity: the rows of every
        violated link are in the last solve.
    iterations : int
        ADMM iterations over all solves.
    solve_time_s : float
        OSQP run time (setup, factorisation and solve) over all solves.
    capacity_rows_added : int
        Link-capacity rows in the final problem (all finite ones for ``naive``).
    rounds : int
        Number of OSQP solves.
    objective : ObjectiveTerms
        The objective's terms at ``path_flow``, in original units.
    formulation : str
        ``"lifted"`` or ``"naive"``.
    history : tuple of SolveRound
        One record per OSQP solve; see :meth:`history_frame`.
    """

    interval: int
    path_flow: np.ndarray
    od_flow: np.ndarray
    link_flow: np.ndarray
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    capacity_rows_added: int
    rounds: int
    objective: ObjectiveTerms
    formulation: str
    history: tuple[SolveRound, ...] = ()

    def history_frame(self) -> pd.DataFrame:
        """Return one row per OSQP solve: rows, status, iterations, time, capacity excess."""
        frame = pd.DataFrame([vars(r) for r in self.history])
        frame.index = pd.RangeIndex(1, len(frame) + 1, name="round")
        return frame


def estimate_flows(
    system: IntervalSystem,
    *,
    gamma: float = 1.0,
    rho: float = 1.0,
    eps_abs: float = 1e-4,
    eps_rel: float = 1e-4,
    max_iter: int = 20000,
    formulation: Literal["lifted", "naive"] = "lifted",
    capacity_rows: Literal["lazy", "all"] = "lazy",
    max_capacity_rounds: int = 10,
) -> FlowEstimate:
    """Return the path, OD and link flows that solve program 2 for one interval.

    Parameters
    ----------
    system : IntervalSystem
        The interval's data, from :func:`calibration.assignment.build_interval_systems`.
    gamma : float
        γ, weight of the assignment term ``‖y − GΦy‖²``.
    rho : float
        ρ, weight of the link-count term ``‖W(Ωy − z̃)‖²``.
    eps_abs, eps_rel : float
        OSQP's absolute and relative tolerances, applied to the scaled problem
        (see Notes).
    max_iter : int
        ADMM iterations allowed per solve.
    formulation : {"lifted", "naive"}
        ``"lifted"``: sparse Hessian with auxiliary residual variables;
        ``"naive"``: every term expanded in y, dense Hessian, all capacity rows.
    capacity_rows : {"lazy", "all"}
        For ``"lifted"``: add link-capacity rows only where violated
        (default), or put every one in from the start.
    max_capacity_rounds : int
        Re-solves with lazily added rows before the last resort of one solve
        with every capacity row.

    Returns
    -------
    FlowEstimate
        Flows clipped at 0 (OSQP leaves negatives of the order of its
        tolerance) with the objective's terms and a per-solve ``history``.

    Raises
    ------
    InputError
        If an option is out of range or the system holds negative or NaN
        bounds, counts or weights.
    EstimationError
        If OSQP finds the problem infeasible, stops at ``max_iter`` or its time
        limit without reaching even its low-accuracy tolerances, or returns no
        solution. The message names the interval and what to change.

    Warns
    -----
    RuntimeWarning
        If OSQP returns ``"solved inaccurate"`` (``success`` is then False).

    Notes
    -----
    *Lifted formulation.* Variables ``v = [y (M), s (1), r (K)]`` for K counted
    links (``W > 0``). Equality rows ``s = 1ᵀy − x̃`` (``1ᵀΦ = 1ᵀ``: every path
    belongs to one OD pair) and ``r = W_c(Ω_c y − z̃_c)`` carry the residuals,
    so the objective is ``s² + γ‖(I − GΦ)y‖² + ρ‖r‖²``: P is block-diagonal,
    with one dense block per OD pair (its paths) from ``(I − GΦ)ᵀ(I − GΦ)``,
    and q = 0, so OSQP's objective is the program's, with no dropped
    constant for its duality-gap test. Inequality rows: ``0 ≤ Φy ≤ α`` (N),
    ``0 ≤ y ≤ β`` (M), and ``Ω_L y ≤ C_L`` for the links L added so far
    (``Ωy ≥ 0`` follows from ``y ≥ 0``). A solve is followed by a check of
    ``Ωy ≤ C`` on all links; the violated ones and those above
    ``(1 − 0.05) C`` are added and the problem is solved again, warm-started
    from the previous primal and dual solution, until nothing is violated.

    *Scaling.* Flows are divided by the mean OD flow ``x̃ / N`` before the
    solve and multiplied back after, so a typical OD flow is 1 and ``eps_abs``
    is a fraction of it. Dividing by x̃ itself makes ``eps_abs = 1e-4`` worth
    several vehicles on a 40,000-trip interval, more than the rounding to
    whole vehicles that follows: on the benchmark instance it left the
    objective 0.6% off and links 0.26 veh over capacity, against 1e-5 and
    0.001 veh with ``x̃ / N``. OSQP's own Ruiz equilibration runs on top.

    *Start and uniqueness.* The objective pins the total, the split of each OD
    pair and the counted links, not how the total divides among OD pairs, so
    the optimum is usually not unique. Every solve starts from the uniform
    up-sampling of the probes, ``y⁰ = G x̂`` with ``x̂ = system.od_prior``
    (clipped to the bounds): without counts or binding bounds that point is
    optimal and is returned as is, and otherwise OSQP stops at an optimum
    near it. Compare formulations by objective, not by y.

    *Failure.* Program 2 is always feasible when the bounds are
    non-negative (y = 0 satisfies every row), so infeasibility points at
    negative bounds (rejected here) or numerical trouble.
    """
    _validate(system, gamma, rho, eps_abs, eps_rel, max_iter, formulation, capacity_rows, max_capacity_rounds)
    scale = _flow_scale(system)
    scaled = _Scaled.of(system, scale)
    settings = {
        "eps_abs": eps_abs,
        "eps_rel": eps_rel,
        "max_iter": int(max_iter),
        "verbose": False,
        "polishing": False,
        "warm_starting": True,
    }
    y_start = _start_point(system) / scale

    if formulation == "naive":
        y_scaled, log, n_rows = _solve_naive(system, scaled, gamma, rho, settings, y_start)
    else:
        y_scaled, log, n_rows = _solve_lifted(
            system, scaled, gamma, rho, settings, y_start, capacity_rows, max_capacity_rounds
        )

    path_flow = np.clip(y_scaled * scale, 0.0, None)
    od_flow = system.od_path_incidence @ path_flow
    link_flow = system.link_path_incidence @ path_flow
    status = log[-1].status
    if status == _STATUS_INACCURATE:
        msg = (
            f"{system.label}: OSQP returned 'solved inaccurate'; the flows meet only its "
            f"low-accuracy tolerances. Raise max_iter (now {max_iter}) or loosen eps_abs/eps_rel."
        )
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return FlowEstimate(
        interval=system.interval,
        path_flow=path_flow,
        od_flow=od_flow,
        link_flow=link_flow,
        status=status,
        success=status == _STATUS_SOLVED,
        iterations=sum(r.iterations for r in log),
        solve_time_s=sum(r.solve_time_s for r in log),
        capacity_rows_added=n_rows,
        rounds=len(log),
        objective=objective_terms(system, path_flow, gamma=gamma, rho=rho),
        formulation=formulation,
        history=tuple(log),
    )


def objective_terms(
    system: IntervalSystem, path_flow: np.ndarray, *, gamma: float = 1.0, rho: float = 1.0
) -> ObjectiveTerms:
    """Return the objective's three terms of program 2 at ``path_flow`` (veh²)."""
    y = np.asarray(path_flow, dtype=float)
    od_flow = system.od_path_incidence @ y
    total = float((y.sum() - system.total_trips) ** 2)
    split = y - system.assignment_matrix @ od_flow
    counted = system.link_weight * (system.link_path_incidence @ y - system.link_count)
    return ObjectiveTerms(
        total_trips=total,
        assignment=float(gamma * split @ split),
        link_count=float(rho * counted @ counted),
    )


@dataclass(frozen=True)
class _Scaled:
    """The system's flows divided by the scale, as OSQP sees them."""

    total_trips: float
    link_count: np.ndarray
    od_upper: np.ndarray
    path_upper: np.ndarray
    link_capacity: np.ndarray

    @classmethod
    def of(cls, system: IntervalSystem, scale: float) -> _Scaled:
        return cls(
            total_trips=system.total_trips / scale,
            link_count=np.asarray(system.link_count, dtype=float) / scale,
            od_upper=np.asarray(system.od_upper, dtype=float) / scale,
            path_upper=np.asarray(system.path_upper, dtype=float) / scale,
            link_capacity=np.asarray(system.link_capacity, dtype=float) / scale,
        )


def _flow_scale(system: IntervalSystem) -> float:
    """Return the flow unit of the scaled problem: the mean OD flow ``x̃ / N``, at least 1e-9."""
    n_od = max(len(system.od_ids), 1)
    return max(system.total_trips / n_od, 1e-9) if system.total_trips > 0 else 1.0


def _capacity_tolerance(scaled: _Scaled, eps_abs: float, eps_rel: float) -> np.ndarray:
    """Return, per link, how far (scaled units) Ωy may exceed C before the row is added."""
    return eps_abs + eps_rel * np.where(np.isfinite(scaled.link_capacity), scaled.link_capacity, 0.0)


def _start_point(system: IntervalSystem) -> np.ndarray:
    """Return y⁰ = G x̂ (the up-sampled probes) clipped to β and scaled into α per OD pair."""
    y = system.assignment_matrix @ np.asarray(system.od_prior, dtype=float)
    y = np.clip(y, 0.0, system.path_upper)
    od = system.od_path_incidence @ y
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.where(od > system.od_upper, system.od_upper / od, 1.0)
    return y * shrink[system.path_od_index]


def _validate(
    system: IntervalSystem,
    gamma: float,
    rho: float,
    eps_abs: float,
    eps_rel: float,
    max_iter: int,
    formulation: str,
    capacity_rows: str,
    max_capacity_rounds: int,
) -> None:
    """Raise InputError for options or system data the program cannot take."""
    for name, value in (("gamma", gamma), ("rho", rho), ("eps_abs", eps_abs), ("eps_rel", eps_rel)):
        if not (math.isfinite(value) and value >= 0):
            msg = f"`{name}` must be a finite number >= 0, got {value!r}."
            raise InputError(msg)
    if eps_abs == 0 and eps_rel == 0:
        msg = "`eps_abs` and `eps_rel` are both 0; OSQP needs at least one positive tolerance."
        raise InputError(msg)
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        msg = f"`max_iter` must be a positive whole number, got {max_iter!r}."
        raise InputError(msg)
    if formulation not in ("lifted", "naive"):
        msg = f"`formulation` must be 'lifted' or 'naive', got {formulation!r}."
        raise InputError(msg)
    if capacity_rows not in ("lazy", "all"):
        msg = f"`capacity_rows` must be 'lazy' or 'all', got {capacity_rows!r}."
        raise InputError(msg)
    if not (isinstance(max_capacity_rounds, (int, np.integer)) and max_capacity_rounds >= 0):
        msg = f"`max_capacity_rounds` must be a whole number >= 0, got {max_capacity_rounds!r}."
        raise InputError(msg)
    if not (math.isfinite(system.total_trips) and system.total_trips >= 0):
        msg = f"{system.label}: total trips x̃ is {system.total_trips!r}; it must be finite and >= 0."
        raise InputError(msg)
    checks = (
        ("od_upper", "α", "OD", system.od_ids, True),
        ("path_upper", "β", "path", system.path_ids, True),
        ("link_capacity", "C", "link", system.edge_ids, True),
        ("link_count", "z̃", "link", system.edge_ids, False),
        ("link_weight", "W", "link", system.edge_ids, False),
        ("od_prior", "x̂", "OD", system.od_ids, False),
    )
    for name, symbol, what, ids, inf_ok in checks:
        values = np.asarray(getattr(system, name), dtype=float)
        bad = np.isnan(values) | (values < 0) | (~inf_ok & np.isinf(values))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            hint = "relax it to >= 0 (0 ≤ y is always feasible)" if inf_ok else "fix the input"
            msg = (
                f"{system.label}: {symbol} (`{name}`) of {what} {_plain(ids[i])!r} is {float(values[i])!r}; "
                f"it must be >= 0{'' if inf_ok else ' and finite'} — {hint}."
            )
            raise InputError(msg)
    if not np.isfinite(system.assignment_matrix.data).all():
        msg = f"{system.label}: the assignment matrix G holds NaN or infinite shares."
        raise InputError(msg)


def _plain(value: object) -> object:
    """Return numpy scalars as Python ones, so messages read ``0``, not ``np.int64(0)``."""
    return value.item() if isinstance(value, np.generic) else value


def _split_penalty(system: IntervalSystem) -> sp.csc_matrix:
    """Return (I − GΦ)ᵀ(I − GΦ), block-diagonal with one block per OD pair."""
    n_paths = len(system.path_ids)
    deviation = sp.identity(n_paths, format="csr") - system.assignment_matrix @ system.od_path_incidence
    return (deviation.T @ deviation).tocsc()


def _solve(
    system: IntervalSystem,
    P: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    lower: np.ndarray,
    upper: np.ndarray,
    settings: dict,
    x_start: np.ndarray,
    dual_start: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, str, int, float]:
    """Return (primal, dual, status, iterations, run time) of one OSQP solve."""
    solver = osqp.OSQP()
    solver.setup(P, q, A, lower, upper, **settings)
    solver.warm_start(x=x_start, y=dual_start)
    result = solver.solve(raise_error=False)
    status = str(result.info.status)
    _raise_for_status(system, status, result.info, settings["max_iter"])
    if result.x is None or not np.isfinite(result.x).all():
        msg = (
            f"{system.label}: OSQP reported '{status}' but returned no finite solution; "
            "check the system for extreme values."
        )
        raise EstimationError(msg)
    iterations, run_time = int(result.info.iter), float(result.info.run_time)
    return np.asarray(result.x), np.asarray(result.y), status, iterations, run_time


def _raise_for_status(system: IntervalSystem, status: str, info: object, max_iter: int) -> None:
    """Raise EstimationError for every OSQP status that leaves no usable solution."""
    if status in (_STATUS_SOLVED, _STATUS_INACCURATE):
        return
    if "primal infeasible" in status:
        msg = (
            f"{system.label}: OSQP finds the flow program infeasible ('{status}'). With "
            "non-negative bounds y = 0 is feasible, so this is numerical: relax the OD bound "
            "α (od_upper_factor), the path bound β (path_upper_factor) or the link capacity C "
            "(saturation_flow_vph_per_lane), and check them for tiny or negative values."
        )
    elif "dual infeasible" in status:
        msg = (
            f"{system.label}: OSQP finds the objective unbounded ('{status}'), impossible for "
            "a sum of squares; check G, W and the counts for extreme or non-finite values."
        )
    elif status in ("maximum iterations reached", "run time limit reached"):
        prim_res = getattr(info, "prim_res", float("nan"))
        dual_res = getattr(info, "dual_res", float("nan"))
        msg = (
            f"{system.label}: OSQP stopped ('{status}') after {getattr(info, 'iter', max_iter)} "
            f"iterations without converging (primal residual {prim_res:.3g}, dual residual "
            f"{dual_res:.3g}); raise max_iter (now {max_iter}) or loosen eps_abs/eps_rel."
        )
    else:
        msg = f"{system.label}: OSQP ended with status '{status}' and no usable solution."
    raise EstimationError(msg)


def _capacity_excess(system: IntervalSystem, scaled: _Scaled, y_scaled: np.ndarray) -> np.ndarray:
    """Return Ωy − C per link in scaled units (negative where within capacity)."""
    return system.link_path_incidence @ y_scaled - scaled.link_capacity


def _solve_lifted(
    system: IntervalSystem,
    scaled: _Scaled,
    gamma: float,
    rho: float,
    settings: dict,
    y_start: np.ndarray,
    capacity_rows: str,
    max_capacity_rounds: int,
) -> tuple[np.ndarray, list[SolveRound], int]:
    """Solve the lifted program, adding capacity rows where violated; return y, log, rows."""
    n_paths = len(system.path_ids)
    counted = np.flatnonzero(system.counted)
    n_counted = len(counted)
    weight = np.asarray(system.link_weight, dtype=float)[counted]
    omega = system.link_path_incidence
    omega_counted = sp.diags(weight) @ omega[counted]

    # P = 2·blockdiag(γ(I − GΦ)ᵀ(I − GΦ), 1, ρI): OSQP minimises ½vᵀPv + qᵀv.
    P = sp.block_diag(
        (gamma * _split_penalty(system), sp.identity(1), rho * sp.identity(n_counted)), format="csc"
    )
    P = sp.csc_matrix(sp.triu(2.0 * P, format="csc"))
    q = np.zeros(n_paths + 1 + n_counted)

    # v = (y, t, r): rows 0 ≤ Φy ≤ OD bound, 0 ≤ y ≤ path bound, t = Σy − total, r = W(Ωy − z̃).
    fixed_rows = sp.vstack(
        [
            sp.hstack([system.od_path_incidence, sp.csr_matrix((len(system.od_ids), 1 + n_counted))]),
            sp.hstack([sp.identity(n_paths), sp.csr_matrix((n_paths, 1 + n_counted))]),
            sp.hstack([-np.ones((1, n_paths)), sp.identity(1), sp.csr_matrix((1, n_counted))]),
            sp.hstack([-omega_counted, sp.csr_matrix((n_counted, 1)), sp.identity(n_counted)]),
        ],
        format="csr",
    )
    target = -weight * scaled.link_count[counted]
    fixed_lower = np.concatenate(
        [np.zeros(len(system.od_ids)), np.zeros(n_paths), [-scaled.total_trips], target]
    )
    fixed_upper = np.concatenate([scaled.od_upper, scaled.path_upper, [-scaled.total_trips], target])

    finite = np.isfinite(scaled.link_capacity)
    active: list[int] = list(np.flatnonzero(finite)) if capacity_rows == "all" else []
    tolerance = _capacity_tolerance(scaled, settings["eps_abs"], settings["eps_rel"])

    # Warm start: the lifted variables t and r evaluated at y_start.
    count_residual = weight * (omega[counted] @ y_start - scaled.link_count[counted])
    x_start = np.concatenate([y_start, [y_start.sum() - scaled.total_trips], count_residual])
    dual_start = np.zeros(fixed_rows.shape[0] + len(active))
    log: list[SolveRound] = []
    # Solve with the capacity rows found so far; add the violated (and nearly violated) ones; repeat.
    while True:
        links = np.asarray(active, dtype=np.int64)
        capacity_block = sp.hstack([omega[links], sp.csr_matrix((len(links), 1 + n_counted))])
        A = sp.csc_matrix(sp.vstack([fixed_rows, capacity_block], format="csc"))
        lower = np.concatenate([fixed_lower, np.full(len(links), -np.inf)])
        upper = np.concatenate([fixed_upper, scaled.link_capacity[links]])
        x, dual, status, iterations, run_time = _solve(
            system, P, q, A, lower, upper, settings, x_start, dual_start
        )
        excess = _capacity_excess(system, scaled, x[:n_paths])
        is_active = np.zeros(len(system.edge_ids), dtype=bool)
        is_active[links] = True
        violated = finite & ~is_active & (excess > tolerance)
        if not violated.any():
            add = np.array([], dtype=np.int64)
        elif len(log) >= max_capacity_rounds:
            add = np.flatnonzero(finite & ~is_active)  # last resort: the full program
        else:
            near = excess > -_CAPACITY_MARGIN * scaled.link_capacity
            add = np.flatnonzero(finite & ~is_active & near)
        log.append(
            SolveRound(
                capacity_rows=len(links),
                rows_added=len(add),
                status=status,
                iterations=iterations,
                solve_time_s=run_time,
                max_capacity_excess_veh=float(max(excess.max(initial=0.0), 0.0) * _flow_scale(system)),
            )
        )
        if not len(add):
            return x[:n_paths], log, len(links)
        active.extend(add.tolist())
        x_start = x
        dual_start = np.concatenate([dual, np.zeros(len(add))])


def _all_ones_upper(n: int) -> sp.csc_matrix:
    """Return the upper triangle of the n×n all-ones matrix in CSC form."""
    column_sizes = np.arange(1, n + 1, dtype=np.int64)
    indptr = np.concatenate([[0], np.cumsum(column_sizes)])
    index_type = np.int32 if indptr[-1] < np.iinfo(np.int32).max else np.int64
    indices = np.arange(indptr[-1], dtype=np.int64) - np.repeat(indptr[:-1], column_sizes)
    indices = indices.astype(index_type)
    return sp.csc_matrix((np.ones(indptr[-1]), indices, indptr.astype(index_type)), shape=(n, n))


def _solve_naive(
    system: IntervalSystem,
    scaled: _Scaled,
    gamma: float,
    rho: float,
    settings: dict,
    y_start: np.ndarray,
) -> tuple[np.ndarray, list[SolveRound], int]:
    """Solve program 2 expanded in y, with its dense Hessian and every capacity row."""
    n_paths = len(system.path_ids)
    weight_sq = np.asarray(system.link_weight, dtype=float) ** 2
    omega = system.link_path_incidence
    counted = np.flatnonzero(weight_sq > 0)
    omega_c = omega[counted]
    # ½yᵀPy + qᵀy = (1ᵀy − x̃)² + γ‖(I − GΦ)y‖² + ρ‖W(Ωy − z̃)‖² − const.
    sparse_part = gamma * _split_penalty(system) + rho * (omega_c.T @ sp.diags(weight_sq[counted]) @ omega_c)
    P = _all_ones_upper(n_paths)
    upper_part = sp.triu(sparse_part, format="coo")
    # P's pattern is the full upper triangle: entry (i, j), i ≤ j, sits at indptr[j] + i.
    np.add.at(P.data, P.indptr[upper_part.col] + upper_part.row, upper_part.data)
    P.data *= 2.0
    q = -2.0 * (
        scaled.total_trips * np.ones(n_paths)
        + rho * (omega_c.T @ (weight_sq[counted] * scaled.link_count[counted]))
    )
    finite = np.flatnonzero(np.isfinite(scaled.link_capacity))
    A = sp.vstack([system.od_path_incidence, sp.identity(n_paths), omega[finite]], format="csc")
    A = sp.csc_matrix(A)
    lower = np.concatenate(
        [np.zeros(len(system.od_ids)), np.zeros(n_paths), np.full(len(finite), -np.inf)]
    )
    upper = np.concatenate([scaled.od_upper, scaled.path_upper, scaled.link_capacity[finite]])
    x, _, status, iterations, run_time = _solve(
        system, P, q, A, lower, upper, settings, y_start, np.zeros(A.shape[0])
    )
    excess = _capacity_excess(system, scaled, x)
    log = [
        SolveRound(
            capacity_rows=len(finite),
            rows_added=0,
            status=status,
            iterations=iterations,
            solve_time_s=run_time,
            max_capacity_excess_veh=float(max(excess.max(initial=0.0), 0.0) * _flow_scale(system)),
        )
    ]
    return x, log, len(finite)
