"""Stage 9: the supply calibration problem — the loss L(θ) and one SUMO evaluation of θ.

L(θ) = (1/K) Σ_k (S_k(θ) − O_k)² over the tagged probe trips k that depart in the main
intervals (7:00-22:00 by default: the first interval warms the network up, the last
cools it down). S_k is the simulated travel time of the vehicle that replays trip k
inside the full-scale demand, O_k its observed travel time. With an interval-mean weight
λ > 0 the loss adds λ × the mean over the main intervals of (S̄_i − Ō_i)², the squared
error of each interval's mean travel time, and with a distribution weight ν > 0 it adds ν ×
the mean over the main intervals of W₂²(S_i, O_i), the squared 2-Wasserstein distance between
the interval's simulated and observed travel times: how far the model's spread of trip times
(its queues) is from the probes', whichever trips met them (see `travel_time_loss`). With an
access weight μ > 0 it adds μ × the probe-weighted mean over the access edges and main
intervals of (W̄_e,i(θ) − W̄ᵖ_e,i)²: how far the model's mean wait to get on is from every
probe day's (``calibration.access_waits``).

SPSA (``calibration.spsa``) sees only a function of the normalised vector u ∈ [0, 1]^p;
``SupplyProblem`` maps u to SUMO parameters and back.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from calibration import parameters as param_space
from calibration._errors import InputError
from calibration.access_waits import AccessTarget, access_wait_error_s2
from calibration.simulation import SimulationResult, run_simulation, trip_time_s
from calibration.spsa import Evaluation
from calibration.units import MAIN_WINDOW_S

if TYPE_CHECKING:  # calibration.config imports this module
    from calibration.config import SupplyConfig

#: The error charged to a tagged trip that does not arrive, in seconds (30 min late).
#: Charging the lower bound of its travel time instead (departure to the end of the
#: run) gave 5·10⁴ s for a single vehicle lost at a teleport on the demo twin: one trip
#: outweighed 3,000 others (L ≈ 10⁶ s² against 10³) and SPSA's gradient estimate was
#: that vehicle's noise. A flat charge keeps the count of lost trips as the signal.
UNFINISHED_PENALTY_S = 1800.0

#: SPSA's runs stop once this many vehicles were teleported out of jams (SUMO's
#: ``--max-num-teleports``): the run is gridlocked, its tagged trips that did not
#: arrive are charged the penalty, and it costs seconds instead of minutes.
MAX_TELEPORTS = 1000


#: What the SPSA history shows of each iteration's runs besides the losses: the worst
#: throughput and teleport count, how many runs SUMO stopped as gridlocked, the most
#: tagged trips a run lost — so that a run that loses trips is visible in the history.
HISTORY_INFO = {"throughput": "min", "teleports": "max", "gridlocked": "sum", "n_unfinished": "max",
                "n_missing": "max", "mse_s2": "min", "interval_bias_s2": "min", "distribution_s2": "min",
                "access_wait_s2": "min", "eval_s": "max"}


def history_table(result) -> pd.DataFrame:
    """Return the SPSA history of a supply calibration with the runs' throughput and losses of trips."""
    return result.history_frame(info=HISTORY_INFO)


@dataclass(frozen=True)
class SupplyProblem:
    """Which parameters are calibrated, where they start, and the fixed values of the rest."""

    names: tuple[str, ...]
    initial: Mapping[str, param_space.ParameterValue] = field(default_factory=dict)
    fixed: Mapping[str, param_space.ParameterValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Check the names and values, and that no parameter is both calibrated and fixed."""
        param_space.check_names(list(self.names))
        param_space.check_values({**self.initial, **self.fixed})
        overlap = set(self.names) & set(self.fixed)
        if overlap:
            msg = f"parameters {sorted(overlap)} are both calibrated and fixed; choose one."
            raise InputError(msg)

    @property
    def x0(self) -> np.ndarray:
        """Return the normalised starting point: ``initial`` values, else SUMO's defaults."""
        start = {**param_space.defaults(self.names), **{k: v for k, v in self.initial.items() if k in self.names}}
        return param_space.to_unit(start, self.names)

    def values(self, u: np.ndarray) -> dict[str, param_space.ParameterValue]:
        """Return every SUMO parameter value at normalised point ``u`` (fixed ones included)."""
        return {**self.fixed, **param_space.from_unit(np.asarray(u), self.names)}


def calibrated_values(result, fixed: Mapping[str, param_space.ParameterValue] | None = None,
                      ) -> dict[str, param_space.ParameterValue]:
    """Return every parameter of an SPSA ``result``'s answer, with those ``fixed`` by measurement.

    The same merge as :meth:`SupplyProblem.values` at ``result.calibrated``, for the steps
    after SPSA, which get the result and the measured parameters, not the problem.
    """
    return SupplyProblem(tuple(result.names), fixed=dict(fixed or {})).values(result.calibrated)


def stop_reason(result, *, max_iter: int, tol: float | None = None, patience: int | None = None) -> str:
    """Return why SPSA stopped, in a modeller's words: ``stopped after 9 of 25 iterations: …``."""
    if result.status == 0:
        rule = result.message if tol is None or patience is None else (
            f"total travel time changed by less than {tol:.2%} in {patience} iteration(s) in a row "
            f"(supply.tol, supply.patience, supply.min_iter)")
        why = f"converged: {rule}"
    elif result.status == 1:
        why = f"reached supply.max_iter ({max_iter})"
    else:
        why = result.message
    return f"stopped after {result.nit} of {max_iter} iterations, {why}; lowest loss L = {result.fun:,.0f} s²"


def iteration_seed(seed: int, k: int, r: int = 0) -> int:
    """Return the SUMO seed of the ± runs of SPSA iteration ``k``'s replication ``r``, of a run with ``seed``.

    The + and − runs share it (common random numbers: their difference is θ's, not two
    random streams'); iterations do not. With one seed for the whole run, SPSA followed
    that seed's loss, a step function near capacity — a long queue forms or it does not
    as θ moves — and ended on its edge: on the length-biased demo twin every interval's
    mean travel time came out 8-15 % short, at the very seed the run was scored with.
    A new seed each iteration makes SPSA descend the loss averaged over seeds. Never
    equal to ``seed``, which scores the calibrated scenario. Replication 0 has the
    iteration's seed; with ``supply.replication_seeds: own`` each further replication
    r ≥ 1 has its own, apart from every other seed of the run.
    """
    if r < 0:
        msg = f"a replication number is >= 0; got r={r}"
        raise ValueError(msg)
    return seed * 1000 + k + 1 if r == 0 else (2 + r) * 10**6 + seed * 1000 + k + 1


def iteration_draw(k: int, r: int, n_draws: int) -> int:
    """Return the draw of the weekday that SPSA iteration ``k``'s replication ``r`` runs on, of ``n_draws``.

    The + and − runs of a pair share it (as they share their seed). Draw ``(k + r) mod n``:
    over ``n_draws`` iterations every draw is run equally often by every replication, and a
    resumed run goes on where it stopped.
    """
    if n_draws < 1 or k < 0 or r < 0:
        msg = f"need n_draws >= 1 and k, r >= 0; got n_draws={n_draws}, k={k}, r={r}"
        raise ValueError(msg)
    return (k + r) % n_draws


def verification_seed(seed: int, r: int) -> int:
    """Return the SUMO seed of the ``r``-th re-simulation of each final candidate.

    Shared by all candidates (common random numbers: they are compared, not measured),
    and apart from the iterations' seeds (:func:`iteration_seed`) and ``seed`` itself.
    """
    return 10**6 + seed * 1000 + r


def measured_parameters(
    names: Sequence[str], measured: Mapping[str, float],
) -> tuple[tuple[str, ...], dict[str, float]]:
    """Return the parameters left to SPSA and those fixed at the probes' measure.

    The drivers' speed factor and its spread show directly in the probes' free-flow
    speeds (:attr:`calibration.network_update.SpeedUpdate.speed_factor` and ``speed_dev``),
    whereas the trip travel-time MSE hardly sees them: the MSE is made of the queued
    trips, and across run seeds SPSA left the speed factor anywhere in 0.77-1.0 on the
    demo twin (truth 0.9), each interval's mean travel time following it by ±10 %; it
    left the spread at 0.05-0.21 (truth 0.2), and a narrow spread empties meso's queues
    behind slow drivers. A measured parameter in ``names`` is fixed (clipped to its
    bounds) and SPSA calibrates the rest; one without a measure (NaN: too few covered
    edges) stays with SPSA.
    """
    names = tuple(names)
    fixed: dict[str, float] = {}
    for name, value in measured.items():
        if name in names and np.isfinite(value):
            spec = param_space.PARAMETER_SPACE[name]
            fixed[name] = float(np.clip(value, spec.lower, spec.upper))
    return tuple(n for n in names if n not in fixed), fixed


def observed_travel_times(probe_trips: pd.DataFrame, *, vehicle_id_column: str = "vehicle_id") -> pd.DataFrame:
    """Return ``vehicle_id``, ``depart_s``, ``observed_s`` (O_k) and ``slow`` of the tagged probe trips.

    ``depart_s`` is when the trip started (the car ready to leave, a wait to get onto the
    road included) and ``observed_s`` runs from there to the arrival. ``slow`` flags the
    trips below cleaning's speed rule (from the input's ``slow`` column, else False): they
    are scored unless the paper's rule is chosen (``LossTerms(score_slow=False)``).
    """
    missing = {vehicle_id_column, "depart_s", "arrival_s"} - set(probe_trips.columns)
    if missing:
        msg = f"probe trips lack column(s) {sorted(missing)} needed for the travel-time loss."
        raise InputError(msg)
    out = pd.DataFrame({
        "vehicle_id": probe_trips[vehicle_id_column].astype(str).to_numpy(),
        "depart_s": probe_trips["depart_s"].to_numpy(float),
        "observed_s": (probe_trips["arrival_s"] - probe_trips["depart_s"]).to_numpy(float),
        "slow": (probe_trips["slow"].fillna(False).astype(bool).to_numpy() if "slow" in probe_trips.columns
                 else np.zeros(len(probe_trips), dtype=bool)),
    })
    return out


def slow_share(observed: pd.DataFrame) -> float:
    """Return the share of the scored probe trips flagged ``slow`` (NaN without trips).

    The trips below cleaning's speed rule are the ones stuck in queues: a share of a few
    per cent says the city's probes saw congestion.
    """
    if not len(observed):
        return float("nan")
    return float(observed["slow"].astype(bool).mean()) if "slow" in observed.columns else 0.0


#: How many quantiles of an interval's trip times a typical-day target keeps (`IntervalTarget`).
TARGET_QUANTILES = 200


@dataclass(frozen=True)
class IntervalTarget:
    """One interval's trip times over every probe day: what the loss's two interval terms fit.

    The model is of a typical weekday, and one day's peak is not typical: on the jam twin
    the reference day's tagged PM trips took 208 s on average, every probe day's 241 s,
    the truth's ten days 242 s. The trip-by-trip MSE has to stay on the reference day (its
    trips are the ones the demand replays); the level and the spread of each interval need not.

    Attributes
    ----------
    begin_s, end_s
        The interval, in seconds since midnight.
    mean_s
        Ō_i: the mean trip time of every probe day's trips departing in it.
    quantiles_s
        Their trip times at the probability levels (j + 0.5) / m, j = 0 … m − 1.
    n_trips, n_days
        How many trips, and on how many days, stand behind them.
    """

    begin_s: float
    end_s: float
    mean_s: float
    quantiles_s: tuple[float, ...]
    n_trips: int
    n_days: int

    def quantile_s(self, levels: float | np.ndarray) -> np.ndarray:
        """Return the target's trip times at the probability ``levels`` (interpolated between its quantiles)."""
        m = len(self.quantiles_s)
        return np.interp(levels, (np.arange(m) + 0.5) / m, np.asarray(self.quantiles_s, float))

    def quantiles_at(self, n: int) -> np.ndarray:
        """Return the target's trip times at n plotting positions (k + 0.5) / n: a sample of n to pair sorted."""
        return self.quantile_s((np.arange(n) + 0.5) / n)


def typical_day_targets(
    probe_trips: pd.DataFrame, intervals_s: Sequence[tuple[float, float]], *, score_slow: bool = True,
    n_quantiles: int = TARGET_QUANTILES,
) -> tuple[IntervalTarget, ...]:
    """Return each interval's `IntervalTarget` from every probe day's trips (``date``, ``depart_s``, ``arrival_s``).

    A trip's time runs from ``depart_s`` (the car ready to leave) to ``arrival_s``, as the
    tagged trips' ``observed_s`` does. ``score_slow`` False leaves the trips flagged ``slow``
    out, as the paper's rule leaves them out of the MSE. An interval without trips has no target.
    """
    missing = {"date", "depart_s", "arrival_s"} - set(probe_trips.columns)
    if missing:
        msg = f"probe trips lack column(s) {sorted(missing)} needed for the typical weekday's interval targets."
        raise InputError(msg)
    trips = probe_trips
    if not score_slow and "slow" in trips.columns:
        trips = trips[~trips["slow"].fillna(False).astype(bool)]
    depart_s = trips["depart_s"].to_numpy(float)
    times_s = (trips["arrival_s"] - trips["depart_s"]).to_numpy(float)
    dates = trips["date"].to_numpy()
    levels = (np.arange(n_quantiles) + 0.5) / n_quantiles
    targets = []
    for begin_s, end_s in intervals_s:
        inside = (depart_s >= begin_s) & (depart_s < end_s) & np.isfinite(times_s)
        if not inside.any():
            continue
        targets.append(IntervalTarget(
            begin_s=float(begin_s), end_s=float(end_s), mean_s=float(times_s[inside].mean()),
            quantiles_s=tuple(float(q) for q in np.quantile(times_s[inside], levels)),
            n_trips=int(inside.sum()), n_days=int(pd.unique(dates[inside]).size)))
    return tuple(targets)


@dataclass(frozen=True)
class LossTerms:
    """What L(θ) adds to the trip MSE, and which trips it scores (see `travel_time_loss`).

    Attributes
    ----------
    intervals_s
        The time-of-day intervals over which the two terms below are taken.
    interval_mean_weight
        λ of the squared error of each interval's mean travel time.
    distribution_weight
        ν of the squared 2-Wasserstein distance between each interval's simulated and
        observed trip times.
    score_slow
        Whether the tagged trips below cleaning's speed rule are scored (False: the paper's rule).
    targets
        Every probe day's mean and spread of trip times per interval (`typical_day_targets`):
        the two terms fit them instead of the tagged trips' own, the reference day's. Empty:
        the reference day's.
    access_weight
        μ of the squared error of the mean wait to get on per access edge and interval.
    access_targets
        Every probe day's mean waits to get on (`calibration.access_waits.access_targets`);
        with them and μ > 0 each run records its vehicles' routes to read the model's.
    access_spread_s
        σ₀ of `calibration.access_waits.AccessTarget.weight`: a target whose probe days'
        waits spread by more weighs less; None: each weighs its probes.
    """

    intervals_s: tuple[tuple[float, float], ...] = ()
    interval_mean_weight: float = 0.0
    distribution_weight: float = 0.0
    score_slow: bool = True
    targets: tuple[IntervalTarget, ...] = ()
    access_weight: float = 0.0
    access_targets: tuple[AccessTarget, ...] = ()
    access_spread_s: float | None = None

    @property
    def needs_routes(self) -> bool:
        """Whether the loss reads the vehicles' first-edge exits (the access term is on)."""
        return self.access_weight > 0 and bool(self.access_targets)

    @classmethod
    def from_config(cls, config: SupplyConfig, intervals_s: Sequence[tuple[float, float]] | None,
                    score_slow: bool, targets: Sequence[IntervalTarget] = (),
                    access: Sequence[AccessTarget] = ()) -> LossTerms:
        """Return the terms a `SupplyConfig` asks for; without intervals the MSE alone.

        ``targets`` (every probe day's, `typical_day_targets`) are what the two interval
        terms fit when ``config.interval_targets`` is ``"all_days"``; else they are left out.
        ``access`` (every probe day's waits to get on) are what the access term fits when
        ``config.access_wait_weight`` > 0; else they are left out.
        """
        return cls(
            intervals_s=tuple((float(b), float(e)) for b, e in intervals_s or ()),
            interval_mean_weight=config.interval_mean_weight if intervals_s else 0.0,
            distribution_weight=config.distribution_weight if intervals_s else 0.0,
            score_slow=score_slow,
            targets=tuple(targets) if intervals_s and config.interval_targets == "all_days" else (),
            access_weight=config.access_wait_weight if access else 0.0,
            access_targets=tuple(access) if config.access_wait_weight > 0 else (),
            access_spread_s=config.access_wait_spread_s,
        )


#: The MSE alone, every tagged trip scored: the loss without extra terms.
MSE_ALONE = LossTerms()


@dataclass(frozen=True)
class LossBreakdown:
    """L(θ) and what stands behind it."""

    mse_s2: float
    n_trips: int
    n_unfinished: int
    n_missing: int
    throughput: float
    teleports: float
    total_travel_time_s: float
    mean_simulated_s: float
    mean_observed_s: float
    interval_bias_s2: float = 0.0
    distribution_s2: float = 0.0
    access_wait_s2: float = 0.0
    loss_s2: float = float("nan")

    def as_dict(self) -> dict[str, float]:
        """Return the fields as a dict."""
        return dict(self.__dict__)


def travel_time_loss(
    sim: SimulationResult,
    observed: pd.DataFrame,
    *,
    window_s: tuple[float, float] = MAIN_WINDOW_S,
    unfinished_penalty_s: float = UNFINISHED_PENALTY_S,
    terms: LossTerms = MSE_ALONE,
) -> LossBreakdown:
    """Return the travel-time MSE of the tagged trips departing in ``window_s``, and L(θ).

    A simulated trip's time runs from its scheduled departure to its arrival (SUMO's
    duration plus its depart delay, :func:`calibration.simulation.trip_time_s`), as a
    probe's does. Every tagged trip counts, the ones below cleaning's speed rule too (the
    queues the model must form); ``terms.score_slow=False`` is the paper's rule, which
    leaves the trips flagged ``slow`` in ``observed`` out.

    A tagged vehicle that does not arrive (or was never loaded, in a run SUMO stopped
    as gridlocked) is charged ``unfinished_penalty_s`` of error, so that parameters
    which jam the network can never look good by losing trips.

    ``interval_bias_s2`` is the mean of (S̄_i − Ō_i)² over the ``terms.intervals_s`` inside
    the window that have tagged trips, each interval counting alike however many trips it
    has. The MSE already holds each interval's mean error once, weighted by its share of the
    trips, but next to the per-trip scatter of a congested day — which queue a trip met —
    it is a few per cent: on the demo twin a 7 % error in both peaks' mean travel times
    was 3.5 % of the MSE, within seed noise, and SPSA ended with all four main intervals
    6-13 % off on one seed in three. Weighted up, the level of congestion of every
    interval, the short evening one too, is fitted first.

    ``distribution_s2`` is the mean over the same intervals of W₂²(S_i, O_i) = mean of
    (sorted S_i − sorted O_i)², the squared 2-Wasserstein distance between the interval's
    simulated and observed trip times. It is at most the interval's MSE and is blind to
    which trip met a queue: a queue that forms a few minutes off, or at the next junction,
    costs the MSE twice (the trips it delays in error, the ones it misses) but the
    distance only its difference in size. The MSE alone rewards a model for removing a
    queue it cannot place exactly.

    With ``terms.targets`` (every probe day's, `typical_day_targets`) both terms take Ō_i and
    O_i from them instead: the tagged trips' simulated times against the typical weekday's.

    ``access_wait_s2`` is the weighted mean over ``terms.access_targets`` of the squared
    error of the model's mean wait to get on (`calibration.access_waits.access_wait_error_s2`,
    each target weighing its probes, less for a queue that comes and goes with
    ``terms.access_spread_s``; ``sim`` needs its routes). The trip terms see a queue at the
    network's edge only through the few tagged trips that met it on the reference day; the
    probes of every day show it
    (on jam draw 3 one access edge's probes waited 405 s in the PM on ten days of ten, the
    calibrated model's vehicles 113 s). It asks for the queue where they saw it, whoever waited.

    ``loss_s2`` = ``mse_s2`` + ``terms.interval_mean_weight`` × ``interval_bias_s2`` +
    ``terms.distribution_weight`` × ``distribution_s2`` + ``terms.access_weight`` × ``access_wait_s2``.
    """
    obs = observed[(observed["depart_s"] >= window_s[0]) & (observed["depart_s"] < window_s[1])]
    if not terms.score_slow and "slow" in obs.columns:
        obs = obs[~obs["slow"].astype(bool)]
    if obs.empty:
        msg = (f"no tagged probe trip departs in the main window {window_s[0]:.0f}-{window_s[1]:.0f} s; "
               "the loss cannot be computed. Check the route file's tagged vehicles.")
        raise InputError(msg)
    trips = sim.trips.set_index("vehicle_id")
    sim_tt = trip_time_s(trips).reindex(obs["vehicle_id"]).to_numpy(float)
    present = trips.index.intersection(obs["vehicle_id"])
    n_missing = len(obs) - len(present)
    if n_missing == len(obs):
        msg = "none of the tagged probe vehicles is in the simulation's output: are they in the route file?"
        raise InputError(msg)
    unfinished = np.isnan(sim_tt)
    observed_s = obs["observed_s"].to_numpy(float)
    sim_tt = np.where(unfinished, observed_s + unfinished_penalty_s, sim_tt)
    errors = sim_tt - observed_s
    mse_s2 = float(np.mean(errors**2))
    depart_s = obs["depart_s"].to_numpy(float)
    targets = {(t.begin_s, t.end_s): t for t in terms.targets}
    biases, distances = [], []
    for begin_s, end_s in terms.intervals_s:
        inside = (depart_s >= begin_s) & (depart_s < end_s)
        if begin_s < window_s[0] or end_s > window_s[1] or not inside.any():
            continue
        target = targets.get((begin_s, end_s))
        if target is None:  # the tagged trips' own: the reference day's
            biases.append(errors[inside].mean() ** 2)
            distances.append(wasserstein2_s2(sim_tt[inside], observed_s[inside]))
        else:  # the typical weekday's: every probe day's
            biases.append((sim_tt[inside].mean() - target.mean_s) ** 2)
            distances.append(wasserstein2_s2(sim_tt[inside], target.quantiles_at(int(inside.sum()))))
    bias_s2 = float(np.mean(biases)) if biases else 0.0
    distribution_s2 = float(np.mean(distances)) if distances else 0.0
    access_s2 = (access_wait_error_s2(sim.trips, terms.access_targets, spread_s=terms.access_spread_s)[0]
                 if terms.needs_routes else 0.0)
    return LossBreakdown(
        mse_s2=mse_s2,
        n_trips=len(obs),
        n_unfinished=int(unfinished.sum()) - n_missing,
        n_missing=n_missing,
        throughput=sim.throughput,
        teleports=float(sim.summary.get("teleports", 0.0)),
        total_travel_time_s=float(sim.summary.get("total_travel_time_s", np.nan)),
        mean_simulated_s=float(sim_tt.mean()),
        mean_observed_s=float(obs["observed_s"].mean()),
        interval_bias_s2=bias_s2,
        distribution_s2=distribution_s2,
        access_wait_s2=access_s2,
        loss_s2=(mse_s2 + terms.interval_mean_weight * bias_s2 + terms.distribution_weight * distribution_s2
                 + terms.access_weight * access_s2),
    )


def wasserstein2_s2(simulated_s: np.ndarray, observed_s: np.ndarray) -> float:
    """Return W₂² between two equally long samples: the mean squared difference of their sorted values."""
    simulated_s, observed_s = np.sort(np.asarray(simulated_s, float)), np.sort(np.asarray(observed_s, float))
    if simulated_s.shape != observed_s.shape:
        msg = f"W2 needs samples of one size, got {simulated_s.size} and {observed_s.size}."
        raise ValueError(msg)
    return float(np.mean((simulated_s - observed_s) ** 2))


def evaluate_parameters(
    values: Mapping[str, param_space.ParameterValue],
    *,
    net_file: Path,
    route_files: Sequence[Path],
    observed: pd.DataFrame,
    seed: int = 0,
    timeout_s: float = 1800.0,
    time_to_teleport_s: float = 300.0,
    max_teleports: int | None = MAX_TELEPORTS,
    window_s: tuple[float, float] = MAIN_WINDOW_S,
    terms: LossTerms = MSE_ALONE,
) -> Evaluation:
    """Return L(θ) of one full-weekday SUMO meso run with parameters ``values`` (see `travel_time_loss`)."""
    start = time.perf_counter()
    sim = run_simulation(
        net_file, route_files, parameters=values, seed=seed, timeout_s=timeout_s,
        time_to_teleport_s=time_to_teleport_s, max_teleports=max_teleports, record_routes=terms.needs_routes,
    )
    loss = travel_time_loss(sim, observed, window_s=window_s, terms=terms)
    info = {**loss.as_dict(), "gridlocked": sim.summary["gridlocked"], "wall_time_s": sim.summary["wall_time_s"],
            "eval_s": time.perf_counter() - start}
    return Evaluation(loss=loss.loss_s2, total_travel_time_s=loss.total_travel_time_s, info=info)


def screening_seed(seed: int, r: int) -> int:
    """Return the SUMO seed of replicate ``r`` of a run's parameter screening (0: every design run).

    The design's runs share replicate 0's seed (common random numbers: an effect is the
    parameter's); the noise replicates at the start point take the next ones. Apart from
    SPSA's (:func:`iteration_seed`, :func:`verification_seed`) and ``seed`` itself.
    """
    return 2 * 10**6 + seed * 1000 + r
