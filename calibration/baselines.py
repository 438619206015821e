"""The scenarios the calibrated model is judged against: the paper's two baselines and a floor.

* **Baseline 1** — uniform up-sampling of the probes (every observed trip repeated
  1 / (penetration × days) times on its own route, ``calibration.demand.upsample_probes``)
  with the link and node capacity raised so that as many trips as possible get through
  (``raised_capacity_parameters``).
* **Baseline 2** — the same up-sampled demand with the calibrated parameters.
* **Floor** — where a truth exists (a twin city, whose configuration names its
  ``truth_dir``; the cases are built by ``twincity.floor``): the true demand with the true
  parameters, simulated with another seed and the way the truth was (its trucks, which
  the true route files define, its rerouting drivers, micro if the truth was micro),
  not with trajcal's model. Under congestion trip travel times are
  noisy; this is the MSE a perfect calibration would still show, and the figure to
  judge the calibrated one against (not zero).
* **Floor (typical day)** — the same, but with the true demand of *another* twin day
  (the reference day's probe trips in place of that day's): a model of a typical
  weekday, however perfect, cannot know which of a day's random trips queue where, so
  this is the floor of any weekday model. Measured on the demo twin it is 3-6 × the
  same-day floor (973-2,086 s² against 328 s²): near capacity, where a queue forms
  depends on that day's trips. Built for every other day; the day with the median
  MSE is reported (:func:`typical_day_floor`).

A real city has no truth and so no floor; this module reads no truth files.

Every scenario is run and scored the same way (:func:`simulate_and_evaluate`), with
the same insertion and teleport rules, so the throughputs are comparable.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from calibration import parameters as param_space
from calibration._errors import InputError
from calibration.access_waits import model_access_waits
from calibration.demand import Demand, upsample_probes
from calibration.edge_times import model_edge_times
from calibration.evaluation import ScenarioFit, evaluate_scenario
from calibration.scenario import read_route_vehicles
from calibration.simulation import SimulationResult, run_simulation

__all__ = [
    "BASELINE_1",
    "BASELINE_2",
    "CALIBRATED",
    "FLOOR",
    "TYPICAL_DAY_FLOOR",
    "HEADWAY_SCALE",
    "MIN_GAP_SCALE",
    "SPEED_FACTOR_SCALE",
    "floor_fit",
    "raised_capacity_parameters",
    "simulate_and_evaluate",
    "typical_day_floor",
    "upsampled_demand",
]

BASELINE_1 = "Baseline 1"
BASELINE_2 = "Baseline 2"
CALIBRATED = "Calibrated"
FLOOR = "Floor"
TYPICAL_DAY_FLOOR = "Floor (typical day)"

# Baseline 1's capacity increase, relative to its base parameters (SUMO's defaults).
# A meso segment lets a vehicle out every tau·(gap) seconds, so its outflow capacity
# goes as 1/tau: −20% on all four headway factors is +25% link capacity.
HEADWAY_SCALE = 0.8
# Drivers 10% faster: a link is crossed, and cleared, in 1/1.1 of the time.
SPEED_FACTOR_SCALE = 1.1
# 20% less standstill gap (2.5 → 2.0 m): a vehicle takes 7.0 m of queue instead of
# 7.5 m, so a segment stores 7% more vehicles before it jams and blocks its upstream.
MIN_GAP_SCALE = 0.8
_HEADWAYS = ("meso_tauff", "meso_taufj", "meso_taujf", "meso_taujj")


def raised_capacity_parameters(
    base: Mapping[str, param_space.ParameterValue] | None = None,
    *,
    headway_scale: float = HEADWAY_SCALE,
    speed_factor_scale: float = SPEED_FACTOR_SCALE,
    min_gap_scale: float = MIN_GAP_SCALE,
) -> dict[str, param_space.ParameterValue]:
    """Return baseline 1's supply parameters: ``base`` (SUMO's defaults) with capacity raised.

    Link capacity: the four meso headway factors ``--meso-tau**`` times
    ``headway_scale`` (+25% outflow capacity at 0.8), the speed factor times
    ``speed_factor_scale`` and the minimum gap times ``min_gap_scale`` (more storage
    per segment). Node capacity: no travel-time penalty at signals
    (``--meso-tls-penalty 0``) or on minor links (``--meso-minor-penalty 0``) and no
    explicit junction control, so junctions hold no vehicle back. Values are clipped
    into the parameter space.

    Left alone on purpose: the insertion rule (``--max-depart-delay``) and the
    rerouting device keep their ``base`` values. Dropping the vehicles that cannot
    enter would not raise capacity, it would delete demand (and flatter the MSE of the
    trips that remain); rerouting would change the baseline's route choice, which is
    what the comparison is about. The jam threshold keeps SUMO's speed-dependent rule:
    a fixed one is not a capacity increase on every road at once.
    """
    if not (0 < headway_scale <= 1 and speed_factor_scale >= 1 and 0 < min_gap_scale <= 1):
        msg = (f"baseline 1 must raise capacity: need 0 < headway_scale <= 1, speed_factor_scale >= 1 "
               f"and 0 < min_gap_scale <= 1; got {headway_scale}, {speed_factor_scale}, {min_gap_scale}.")
        raise InputError(msg)
    values = {**param_space.defaults(), **dict(base or {})}
    scaled = {name: float(values[name]) * headway_scale for name in _HEADWAYS}
    scaled["speed_factor"] = float(values["speed_factor"]) * speed_factor_scale
    scaled["min_gap"] = float(values["min_gap"]) * min_gap_scale
    for name, value in scaled.items():
        spec = param_space.PARAMETER_SPACE[name]
        values[name] = float(np.clip(value, spec.lower, spec.upper))
    values |= {"meso_tls_penalty": 0.0, "meso_minor_penalty": 0.0, "meso_junction_control": False}
    param_space.check_values(values)
    return values


def upsampled_demand(
    trips: pd.DataFrame,
    *,
    penetration_rates: Sequence[float],
    intervals_s: Sequence[tuple[float, float]],
    reference_date: object | None = None,
    seed: int = 0,
) -> Demand:
    """Return the baselines' demand: the probes uniformly up-sampled, the reference day's tagged.

    Give the ``reference_date`` of the method's demand, so that both carry the same
    tagged probe vehicles and their travel times are compared trip by trip.
    """
    return upsample_probes(trips, penetration_rates=penetration_rates, intervals_s=intervals_s,
                           reference_date=reference_date, seed=seed)


def simulate_and_evaluate(
    net_file: Path,
    route_file: Path,
    parameters: Mapping[str, param_space.ParameterValue],
    *,
    observed: pd.DataFrame,
    counts: pd.DataFrame,
    vehicles: pd.DataFrame | None,
    intervals_s: Sequence[tuple[float, float]],
    edge_length_m: Mapping[str, float] | pd.Series,
    seed: int = 0,
    additional_files: Sequence[Path] = (),
    timeout_s: float = 3600.0,
    time_to_teleport_s: float = 300.0,
    work_dir: Path | None = None,
    microscopic: bool = False,
    max_teleports: int | None = None,
    access_edges: pd.DataFrame | None = None,
) -> tuple[ScenarioFit, SimulationResult]:
    """Return the fit of one full-weekday SUMO meso run of ``route_file``, and the run itself.

    ``vehicles`` is the demand's vehicle table; None reads it from ``route_file``.
    The run keeps routes (for GEH) and otherwise uses the options of the SPSA runs, so
    the calibrated scenario's ``loss_s2`` is L(θ) at the calibrated θ. ``microscopic``
    runs SUMO micro instead (a floor of a twin whose truth was micro). With
    ``max_teleports`` a gridlocked run stops there (``sim.summary["gridlocked"]`` is 1):
    its trips not yet arrived count as not completed, as in SPSA's runs. With
    ``access_edges`` (``length_m``, ``speed_limit_mps`` by edge id: the network the
    probes' waits were read against) the fit carries where its vehicles waited to get on
    and how long they took on each edge (`calibration.edge_times`).
    """
    if vehicles is None:
        vehicles = read_route_vehicles(route_file)
    sim = run_simulation(
        net_file, [route_file], parameters=parameters, additional_files=additional_files,
        seed=seed, timeout_s=timeout_s, time_to_teleport_s=time_to_teleport_s,
        record_routes=True, work_dir=work_dir, microscopic=microscopic, max_teleports=max_teleports,
    )
    fit = evaluate_scenario(sim, observed, counts, vehicles, intervals_s, edge_length_m=edge_length_m)
    if access_edges is not None:
        fit = dataclasses.replace(fit, access_waits=model_access_waits(sim.trips, access_edges, intervals_s),
                                  edge_times=model_edge_times(sim.trips, access_edges.index, intervals_s))
    return fit, sim


# --- the floor, where a truth exists ------------------------------------------------------

def floor_fit(
    net_file: Path,
    route_file: Path,
    parameters: Mapping[str, param_space.ParameterValue],
    *,
    observed: pd.DataFrame,
    counts: pd.DataFrame,
    intervals_s: Sequence[tuple[float, float]],
    edge_length_m: Mapping[str, float] | pd.Series,
    seed: int,
    timeout_s: float = 3600.0,
    time_to_teleport_s: float = 300.0,
    microscopic: bool = False,
) -> ScenarioFit:
    """Return the floor: the fit of the true demand ``route_file`` with the true ``parameters``.

    ``observed`` must be keyed by the vehicle ids of ``route_file`` (see
    ``twincity.floor.floor_case``), and ``seed`` differ from the one the observations were
    simulated with; ``microscopic`` as the truth was (``FloorCase.microscopic``).
    """
    fit, _ = simulate_and_evaluate(
        net_file, route_file, parameters, observed=observed, counts=counts, vehicles=None,
        intervals_s=intervals_s, edge_length_m=edge_length_m, seed=seed, timeout_s=timeout_s,
        time_to_teleport_s=time_to_teleport_s, microscopic=microscopic,
    )
    return fit


# --- the typical-day floor ----------------------------------------------------------------

def typical_day_floor(fits: Mapping[str, ScenarioFit]) -> tuple[ScenarioFit, dict[str, float]]:
    """Return the typical-day floor among ``fits`` (one per other day) and every day's MSE.

    The floor is the day with the median MSE (the lower middle for an even count): one
    real run, so every figure of its row belongs together.
    """
    if not fits:
        msg = "no typical-day floor run to choose from."
        raise InputError(msg)
    ranked = sorted(fits, key=lambda name: fits[name].mse_s2)
    median = ranked[(len(ranked) - 1) // 2]
    return fits[median], {name: float(fits[name].mse_s2) for name in ranked}
