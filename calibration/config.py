"""The run configuration: one validated pydantic model, read from YAML, passed down explicitly.

The same model is the Prefect flow's parameter, so the Prefect UI shows it as a form.
Relative paths in a YAML file are taken relative to that file's folder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from calibration import parameters as param_space
from calibration._errors import ConfigError
from calibration.supply import MAX_TELEPORTS
from calibration.units import HOUR_S, PAPER_INTERVALS_H

# The Prefect form orders fields by their "position": a run's files and names first (the
# required ones at the top), then the settings a modeller changes most, the rest after.
FORM_ORDER = ("trips", "counts", "network", "truth_dir", "city", "partitions_dir", "output_dir", "root_dir", "timezone",
              "week", "weeks", "weekdays", "max_missing_days", "result_storage", "result_storage_block",
              "penetration_rate", "intervals_h", "seed", "supply", "simulation")


def _form_schema(schema: dict[str, Any], cls: type[BaseModel]) -> None:
    """Give the form what pydantic's schema leaves out: defaults made by a factory, and an order."""
    properties = schema.get("properties", {})
    for name, field in cls.model_fields.items():
        if name in properties and field.default_factory is not None and "default" not in properties[name]:
            default = field.get_default(call_default_factory=True)
            properties[name]["default"] = json.loads(json.dumps(default, default=str))
    ordered = [n for n in FORM_ORDER if n in properties] + [n for n in properties if n not in FORM_ORDER]
    for position, name in enumerate(ordered):
        properties[name]["position"] = position


def _known_parameter_names(names: list[str] | None) -> list[str] | None:
    """Return ``names`` when every one is in the parameter space (a ``parameters`` validator)."""
    if names is not None:
        param_space.check_names(names)
    return names


class _Section(BaseModel):
    # A misspelt key is an error, never silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True, json_schema_extra=_form_schema)


class CleaningConfig(_Section):
    """Stage 2: abnormal-trip removal."""

    min_speed_mph: float = Field(5.0, gt=0, description="trips slower than this on average are flagged slow "
                                                         "(a queue, not a data error: see score_slow_trips)")
    max_speed_mph: float = Field(100.0, gt=0, description="drop trips faster than this on average")
    slow_trips_in_demand: bool = Field(
        True, description="trips below min_speed_mph count as demand on their routes; false drops them "
                          "everywhere, as the paper does")
    score_slow_trips: bool = Field(
        True, description="trips below min_speed_mph count in SPSA's loss (every tagged trip is scored; the "
                          "comparison shows the paper's rule in rows of its own); false: the paper's rule, "
                          "SPSA's loss leaves them out")

    @model_validator(mode="after")
    def _slow_trips_scored_only_as_demand(self) -> CleaningConfig:
        if self.score_slow_trips and not self.slow_trips_in_demand:
            msg = ("cleaning.score_slow_trips needs cleaning.slow_trips_in_demand: a trip that is not in the "
                   "demand cannot be scored; set score_slow_trips: false too (the paper's rule)")
            raise ValueError(msg)
        return self

    @model_validator(mode="after")
    def _range(self) -> CleaningConfig:
        if self.min_speed_mph >= self.max_speed_mph:
            msg = (f"min_speed_mph ({self.min_speed_mph:g}) must be below max_speed_mph "
                   f"({self.max_speed_mph:g})")
            raise ValueError(msg)
        return self


class NetworkUpdateConfig(_Section):
    """Stage 1: speed limits from observed free-flow speeds."""

    enabled: bool = True
    percentile: float = Field(80.0, gt=0, le=100)
    min_observations: int = Field(10, ge=1, description="edges seen less often keep their limit")
    relative: bool = Field(True, description="read free-flow speeds against the network's typical ratio to the "
                                             "limits (false: the paper's absolute rule)")
    tolerance: float = Field(0.1, ge=0, lt=1, description="smallest relative change of a limit that is made")


class ZoningConfig(_Section):
    """Stage 3: Gaussian-mixture zones (TAZ)."""

    n_zones: int | None = Field(None, ge=1, description="fixed number of zones; None chooses by BIC")
    n_zones_min: int = Field(4, ge=1)
    n_zones_max: int = Field(60, ge=1)

    @model_validator(mode="after")
    def _range(self) -> ZoningConfig:
        if self.n_zones_min > self.n_zones_max:
            msg = (f"n_zones_min ({self.n_zones_min}) is greater than n_zones_max ({self.n_zones_max}): "
                   f"BIC chooses the number of zones between the two")
            raise ValueError(msg)
        return self


class PathsConfig(_Section):
    """Stage 4: clustered path sets."""

    linkage: str = Field("average", pattern="^(average|complete|single|weighted)$")
    # 0.3 merged 29 % of the demo twin's probes into another route: GEH < 5 on only 80 % of
    # all link-hours (uniform up-sampling 99 %); 0.1 gives 98 % (benchmarks/bench_demand_twin.py).
    distance_threshold: float = Field(0.1, ge=0, le=1, description="cut at 1 − Jaccard similarity")
    keep_first_edge: bool = Field(
        True, description="never cluster routes that start on different edges (a vehicle's queue to get onto the "
                          "network forms on its first edge); false: the paper's clustering on similarity alone")


class FlowConfig(_Section):
    """Stage 7: the network-flow QP."""

    gamma: float = Field(1.0, ge=0, description="weight of the assignment term ‖y − GΦy‖²")
    rho: float = Field(1.0, ge=0, description="weight of the link-count term")
    saturation_flow_vph_per_lane: float = Field(1800.0, gt=0)
    counts_by_departure: bool = Field(
        True, description="re-time each count from when vehicles entered the link to the interval they departed "
                          "in, by the probes' own lag (a queue's discharge counts where its vehicles departed); "
                          "false: the paper's counts as given")


class DeparturesConfig(_Section):
    """Stage 8: departure times within an interval (``calibration.departures``)."""

    # The probes' own profile within an interval left the demo twin's AM bottleneck 3-7 %
    # short in its peak hour (AM mean travel time 124 s against 134 s at the true
    # parameters); weighted by the counts' windows, 130 s (docs/method.md, "Route file").
    follow_counts: bool = Field(
        True, description="weight probe departures so that counted links follow their counts' time windows")
    min_probe_entries: int = Field(
        20, ge=1, description="a counted link's probe entries in an interval before its profile is read")
    max_factor: float = Field(2.0, ge=1, description="a window's weight is clipped to [1/max_factor, max_factor]")
    jitter_s: float = Field(300.0, ge=0, description="each drawn departure moves by up to this, s")
    # One reference day is one realisation: jam draw 3's had a PM 14 % lighter than the
    # truth's ten-day mean, and its calibrated PM came out 22 % short of that mean. Five
    # draws were mixed on the three twin draws that miss (MSE 0.79 × the floor against 1.26 ×
    # on one, 1.41 × against 0.86 × on another): one by default (benchmarks.md, "Draws of the
    # weekday").
    draws: int = Field(
        1, ge=1, le=20, description="the weekday drawn this many times: draw j replays the j-th probe day's trips "
                                    "as its tagged vehicles (the reference day first) and draws the other "
                                    "vehicles' departures anew; SPSA's ± pairs and the final candidates' runs take "
                                    "them in turn, each scored on its own day's probes; the scenario is the first")
    # The typical day took jam draw 4 within 10 % in every main interval and demo draw 2's PM
    # from -3.6 to -25.0 %: which day the trip term replays moves where SPSA stops along flat
    # headways more than it makes the fit typical (benchmarks.md, "How typical the reference day is").
    reference_day: Literal["most_trips", "typical"] = Field(
        "most_trips", description="the probe day whose trips replay as the tagged vehicles: the one with the most "
                                  "trips, or the typical one (its mean trip time in each main interval nearest "
                                  "every probe day's; calibration.demand.probe_days)")


class ScreeningConfig(_Section):
    """Stage 9, first step: which parameters SPSA calibrates, chosen per city (``calibration.screening``)."""

    enabled: bool = Field(True, description="screen the parameters when supply.parameters is not given "
                                            "(false: SPSA calibrates the paper's seven)")
    method: Literal["oat", "morris"] = Field(
        "oat", description="oat: each parameter moved alone from SPSA's start (p + 1 runs); morris: "
                           "elementary effects on random trajectories (trajectories × (p + 1) runs)")
    parameters: list[str] | None = Field(
        None, description="the parameters screened; None: the whole parameter space but rerouting "
                          "(calibration.parameters.SCREENED_BY_DEFAULT: the routes are observed ones)")
    step: float = Field(0.25, gt=0, le=1, description="OAT: each move, a share of the parameter's range")
    trajectories: int = Field(4, ge=1, description="Morris: random trajectories")
    levels: int = Field(4, ge=2, description="Morris: grid levels (even)")
    noise_replicates: int = Field(
        2, ge=1, description="runs at the start point with other SUMO seeds that measure the seed noise")
    keep_ratio: float = Field(
        2.0, ge=0, description="keep a parameter whose effect exceeds keep_ratio × √2 × the seed noise")
    # At SUMO's defaults the model forms too little queue for a jam headway to act: the
    # screening dropped all three on eight draws of the demo and jam twins. Kept, with the
    # speed spread and the minor penalty measured, λ = 20, ν = 5 and q = 2 at own seeds, three
    # draws of six had every main interval within 10 % (the paper's loss: one); alone it
    # did not help (docs/method.md, "Supply screening").
    queue_parameters: list[str] = Field(
        default_factory=lambda: list(param_space.JAM_HEADWAYS),
        description="parameters that act only where segments jam, kept whatever their screened effect when "
                    "the probes show queues (queue_share)")
    queue_share: float | None = Field(
        0.02, ge=0, le=1, description="the probes show queues when at least this share of their trips is "
                                      "below cleaning.min_speed_mph (0.02 is a few per cent); null: the "
                                      "screening alone decides")

    _known = field_validator("parameters")(_known_parameter_names)
    _known_queue = field_validator("queue_parameters")(_known_parameter_names)

    @field_validator("levels")
    @classmethod
    def _even(cls, levels: int) -> int:
        if levels % 2:
            msg = f"Morris needs an even number of levels (got {levels}); 4 is usual"
            raise ValueError(msg)
        return levels


class SupplyConfig(_Section):
    """Stage 9: SPSA over the supply parameters."""

    parameters: list[str] | None = Field(
        None,
        description="names from calibration.parameters.PARAMETER_SPACE to calibrate, skipping the screening; "
                    "None: the screening (supply.screening) chooses them per city",
    )
    screening: ScreeningConfig = ScreeningConfig()
    initial: dict[str, float | str | bool] = Field(
        default_factory=dict, description="starting values; missing ones start at SUMO's defaults")
    speed_factor_from_probes: bool = Field(
        True, description="fix speed_factor at the probes' typical free-flow speed ÷ limit on unsignalised "
                          "edges instead of calibrating it (false: SPSA calibrates it with the rest)")
    # SPSA left it at 0.05-0.21 on the twins (truth 0.2); at 0.09 the demo's draw 4 had every
    # main interval 13-25 % short of the truth's time loss, the same θ at 0.2 within 4 %. Measured
    # with the paper's loss alone, the peaks came out 15-35 % short; it is the default together
    # with the loss terms and the minor penalty measured (docs/method.md, "SPSA").
    speed_dev_from_probes: bool = Field(
        True, description="fix speed_dev at the spread of the probes' off-peak speeds on unsignalised edges "
                          "(interquartile range ÷ 1.349 ÷ median, times the speed factor) instead of "
                          "calibrating it (false: SPSA or the screening has it)")
    # With the interval-mean term (λ = 20) SPSA raised the minor penalty to 2.0-2.4 s on the
    # demo twin (truth 0.5): a fixed delay at every turn without priority lifts the interval
    # means without a queue. The probes show it directly (0.45-0.54 s on the demo's days).
    # Fixed there with λ = 20, ν = 5 and q = 2 at own seeds, three draws of six (demo and jam)
    # had every main interval within 10 % (the paper's loss: one), median MSE 0.60 × (demo) and
    # 0.87 × (jam) the typical-day floor (0.65 ×, 0.89 ×) (docs/method.md, "SPSA").
    minor_penalty_from_probes: bool = Field(
        True, description="fix meso_minor_penalty at the extra time the probes' off-peak traversals take on "
                           "edges left by a turn without priority (calibration.junction_delay) instead of "
                           "calibrating it (false: SPSA or the screening has it)")
    # SPSA moves the signal penalty widely on the demo twin (truth 0.5): draw 4, with the minor
    # penalty measured, ran at 0.19-0.27 for most iterations and ended at 0.50. The probes'
    # off-peak crossings show 0.52 × the mean wait for the red. Fixed there, the screening
    # kept meso_tls_flow_penalty and SPSA formed queues at every signal: 1.5-2.1 × the
    # typical-day floor on two demo draws. Off by default.
    tls_penalty_from_probes: bool = Field(
        False, description="fix meso_tls_penalty at the probes' off-peak extra time at signals ÷ the mean wait for "
                           "the red (calibration.junction_delay) instead of calibrating it (false: SPSA or the "
                           "screening has it)")
    max_iter: int = Field(25, ge=1)
    # Two replications at their own seeds average each gradient over two SUMO seeds: the
    # iterations' losses came closer together. It doubles SPSA's time.
    replications: int = Field(2, ge=1, description="q gradient replications per iteration")
    replication_seeds: Literal["shared", "own"] = Field(
        "own", description="SUMO seeds of an iteration's replications (the gain estimate's too): shared, one "
                              "seed for every ± pair; own, a seed per pair, so that they average over seeds")
    # Small on purpose: near capacity the loss has a cliff on the congested side (one ±
    # pair in four near the truth gridlocked at c = 0.1), and a wide perturbation averages
    # the cliff in, so SPSA settles on the free-flowing side of the optimum. Measured on
    # the demo twin's estimated demand: c = 0.1 left every main interval's mean travel time
    # 6.6-12.8 % short (MSE 1,810 s²), c = 0.05 within 3.1 % (1,293 s²) — on the demo's
    # seed; other run seeds spread by ±5-7 % (docs/method.md, "SPSA"). On the twin's true
    # demand c = 0.1 closes more of the gap (94 % against 82 %).
    c: float = Field(0.05, gt=0, le=0.5, description="perturbation size in normalised units")
    a: float | None = Field(None, gt=0, description="step gain; None sizes the first step")
    tol: float = Field(0.002, ge=0, description="stop when total travel time changes less (relative)")
    patience: int = Field(3, ge=1, description="iterations in a row the tol rule must hold to stop")
    # Total travel time is made of the trips that flow freely and barely moves while the queues
    # change: on the demo twin's draw 3 it held within 0.2 % at iterations 3-5 of 25 while the
    # loss was 48,500-64,400 s²; held to 25 iterations, the same run's MSE fell 14,293 → 10,051 s².
    min_iter: int = Field(13, ge=0, description="iterations done before the tol rule may stop SPSA (0: from the "
                                                "first, as the paper)")
    gain_replications: int = Field(
        4, ge=1, description="gradient estimates at the start that size the step gain a (when a is None)")
    verify_replications: int = Field(
        2, ge=0, description="SUMO runs (fresh seeds) that re-score each final candidate — final iterate, "
                             "best point, best iterate, second-half average — before the best is taken; "
                             "0 takes the final iterate, as the paper")
    log_loss: bool = Field(True, description="step on the gradient of log L: robust to gridlocked runs")
    # Near capacity SPSA can step onto high ground where neither side of the perturbation
    # forms the queues: L+ ≈ L−, the steps vanish and the tol rule fires (the demo twin's
    # draw 4: 2.6 × the best loss from iteration 9, stopped at 13 of 25). 1.5 lies well above
    # the seed-to-seed spread of an iteration's loss (5-20 %).
    block_ratio: float | None = Field(
        1.5, gt=1, description="when every run of an iteration loses over this many times the best iteration "
                               "mean so far, SPSA goes back to the best iterate (step blocking) and the tol "
                               "rule ignores that iteration; null: never")
    # A gridlocked side of a ± pair loses ~1,000 × the other; unclipped, that pair outweighs the
    # iteration's other replication and pushes SPSA off the cliff along its random direction
    # (on jam draw 3, three such iterations took back `meso_taujj`'s climb towards the truth).
    # Clipped at 2 there, SPSA kept `meso_taujj` at 1.45-1.58 s all the same (truth 1.8 s) and
    # scored 11,534 s² against 9,635; on jam draw 4 12,782 against 13,739, its PM 16 % short
    # (2 % with the defaults): off by default.
    max_pair_ratio: float | None = Field(
        None, gt=1, description="with log_loss: the largest L+/L− ratio one ± pair counts with (a gridlocked "
                                "side counts as this much worse, no more); null: no clip")
    max_step: float = Field(0.1, gt=0, le=1, description="largest step of one coordinate (normalised)")
    # While most steps hit max_step (88-96 % on the demo twin) a step is ± the cap along the
    # perturbation and only the sign of L+ − L− counts, so the weight picks the side that has
    # the interval means nearer. With the minor penalty free it lifted the off-peak by raising
    # it to 2.0-2.4 s (truth 0.5); with it measured, 20 is the default (docs/method.md, "SPSA").
    interval_mean_weight: float = Field(
        20.0, ge=0, description="λ of the loss term λ × mean over main intervals of (their mean travel-time "
                               "error)²; 0 is the paper's loss, the MSE alone")
    # Asks whether the model's queues are as large as the probes' (docs/method.md, "SPSA").
    distribution_weight: float = Field(
        5.0, ge=0, description="ν of the loss term ν × mean over main intervals of W2² between the interval's "
                               "simulated and observed trip times (how far the model's queues are from the "
                               "probes' in size, whichever trips met them); 0: off")
    # The model is of a typical weekday; the reference day's peaks are one day's: on the jam
    # twin its tagged PM trips took 208 s on average, every probe day's 241 s, the truth's
    # ten days 242 s (docs/method.md, "SPSA"). The MSE stays on the reference day's trips.
    # On six draws all_days lowered the MSE on three, raised it on two, and kept every
    # interval within 10 % on two draws against the defaults' three: off by default.
    # The trip terms see a queue at the network's edge through the reference day's few tagged
    # trips that met it; every probe day's probes show where and how long cars waited to get on
    # (supply/access_waits.csv). Off: with μ = 10 the MSE fell on all six draws, but demo draw 4
    # left the time-loss target (every interval short, PM -22 %; docs/method.md, "SPSA").
    access_wait_weight: float = Field(
        0.0, ge=0, description="μ of the loss term μ × the probe-weighted mean over access edges and main "
                               "intervals of (the model's mean wait to get on − every probe day's)²; each "
                               "SUMO run then records its routes; 0: off")
    # On demo draw 4 one access edge's probe days waited 350 s ± 140 s (PM) and held 98 % of the
    # term's Σ probes × wait²; the truth on another day missed that mean by 141 s. One simulated
    # day cannot be held to it: a target spreading more than σ₀ from day to day weighs less.
    access_wait_spread_s: float | None = Field(
        None, gt=0, description="σ₀ of the access term's weights: an access edge and interval whose probe days' "
                                "mean waits spread by sd > σ₀ (sd² = daily sd² × (1 + 1/days)) counts (σ₀/sd)² "
                                "of its probes; null: each counts all its probes")
    interval_targets: Literal["reference_day", "all_days"] = Field(
        "reference_day", description="whose trip times the λ and ν terms fit in each interval: the tagged trips' "
                                     "own (reference_day) or every probe day's (all_days, the typical weekday)")

    _known = field_validator("parameters")(_known_parameter_names)

    @model_validator(mode="after")
    def _pair_ratio_needs_log_loss(self) -> SupplyConfig:
        if self.max_pair_ratio is not None and not self.log_loss:
            msg = "max_pair_ratio clips the pairs' log-loss differences: set log_loss: true or max_pair_ratio: null"
            raise ValueError(msg)
        return self

    @property
    def screened(self) -> bool:
        """Whether the screening chooses the parameters (none listed, screening enabled)."""
        return self.parameters is None and self.screening.enabled

    def calibrated_names(self) -> list[str]:
        """Return the parameters listed, else those the screening may choose from, else the paper's seven."""
        if self.parameters is not None:
            return list(self.parameters)
        if self.screening.enabled:
            return list(self.screening.parameters or param_space.SCREENED_BY_DEFAULT)
        return list(param_space.DEFAULT_PARAMETERS)


class AccessDemandConfig(_Section):
    """After SPSA: departures at access edges whose queue the model misses, within the probes' sampling error.

    ``calibration.access_demand``: where the calibrated model's mean wait to get on at an
    access edge is more than ``over_s`` off the probes' (every probe day), that edge's
    departures in that interval move up or down by ``strengths`` × 1/√n (n: the probe
    departures they were read from), whichever SUMO runs at the calibrated θ bring nearest.
    """

    # On the six default draws at their calibrated θ: every main interval within 10 % on four
    # against three, the reference-day MSE lower on four and higher on one (a heavy-PM reference
    # day); jam draw 3's PM queue needs more than two sampling errors (docs/method.md).
    enabled: bool = Field(True, description="move the departures at access edges whose wait to get on the "
                                            "calibrated model misses by more than over_s")
    strengths: list[float] = Field(
        default_factory=lambda: [1.0, 2.0],
        description="multiples of the probes' sampling error 1/sqrt(n) tried (beside 0)")
    over_s: float = Field(60.0, gt=0, description="a wait this far off the probes' is a gap, s")
    seeds: int = Field(2, ge=1, le=10, description="SUMO runs per strength (the run's seed and the next ones)")

    @field_validator("strengths")
    @classmethod
    def _strengths(cls, value: list[float]) -> list[float]:
        if not value or any(not 0 < v <= 5 for v in value):
            msg = "access_demand.strengths must be multiples of the sampling error in (0, 5], e.g. [1, 2]"
            raise ValueError(msg)
        return value


class SimulationConfig(_Section):
    """SUMO settings shared by every run."""

    timeout_s: float = Field(1800.0, gt=0, description="wall-clock limit of one SUMO run")
    # SUMO reads 0 or less as "never teleport": a gridlock would then run until timeout_s,
    # and max_teleports could not see it.
    time_to_teleport_s: float = Field(300.0, gt=0, description="SUMO --time-to-teleport, s")
    max_teleports: int | None = Field(
        MAX_TELEPORTS, ge=0,
        description="SUMO runs (SPSA's, the screening's, the scenarios') stop as gridlocked past this "
                    "many teleports (None: never)")
    workers: int = Field(2, ge=1, description="SUMO runs side by side")
    task_runner: Literal["threads", "dask"] = Field(
        "threads", description="where SPSA's evaluations run: threads here, or an existing Dask cluster")
    dask_address: str | None = Field(None, description="Dask scheduler, e.g. tcp://scheduler:8786")

    @model_validator(mode="after")
    def _dask_needs_address(self) -> SimulationConfig:
        if self.task_runner == "dask" and not self.dask_address:
            msg = "task_runner 'dask' needs dask_address (e.g. tcp://scheduler:8786)"
            raise ValueError(msg)
        return self


class MatchingConfig(_Section):
    """Raw GPS points in: validation, trip splitting and map matching (``calibration.gps``, ``.map_matching``).

    Used when ``trips`` points to GPS points (recognised by their columns: ``time``,
    ``lon``, ``lat`` and ``trip_id`` or ``vehicle_id``, no ``edges``).
    """

    matcher: Literal["hmm", "fastmm", "sumolib"] = Field(
        "hmm", description="hmm (HMM on SUMO's connections, U-turns at a cost), fastmm (HMM on a node graph "
                           "with a precomputed shortest-path table) or sumolib's mapTrace")
    gps_error_m: float = Field(10.0, gt=0, description="std. dev. of a fix's position, m")
    search_radius_m: float | None = Field(None, gt=0, description="candidate roads around a fix, m; "
                                                                 "None: max(50, 4 x gps_error_m)")
    max_candidates: int = Field(8, ge=1, le=32)
    u_turn_penalty_m: float = Field(30.0, ge=0, description="hmm: what a turnaround costs beyond its length, m")
    table_bound_m: float | None = Field(None, gt=0, description="shortest-path table bound, m; None: sized "
                                                               "from the sampling interval")
    max_mean_distance_m: float = Field(40.0, gt=0, description="trips matched further from the road on "
                                                               "average are rejected, m")
    min_matched_share: float = Field(0.6, ge=0, le=1, description="trips with fewer fixes on the route are "
                                                                  "rejected")
    trip_gap_s: float = Field(300.0, gt=0, description="vehicle traces split at gaps and stops this long, s")
    stop_radius_m: float = Field(50.0, gt=0, description="a standing vehicle's fixes scatter this far, m")
    max_speed_mps: float = Field(70.0, gt=0, description="faster between two fixes is an impossible jump, m/s")
    min_points: int = Field(3, ge=2, description="trips with fewer fixes are rejected")
    bounds_margin_m: float = Field(2000.0, ge=0, description="fixes further outside the network reject "
                                                             "their trip, m")
    timezone: str | None = Field(None, description="local zone of time stamps (e.g. Europe/Berlin); None: "
                                                   "the column's own")
    chunk_trips: int = Field(2000, ge=1, description="trips per matching chunk (chunks run on both workers)")

    def gps_settings(self):
        """Return the settings of `calibration.gps.validate_points`."""
        from calibration.gps import GpsSettings

        return GpsSettings(trip_gap_s=self.trip_gap_s, stop_radius_m=self.stop_radius_m,
                           max_speed_mps=self.max_speed_mps, min_points=self.min_points,
                           bounds_margin_m=self.bounds_margin_m, timezone=self.timezone)

    def match_settings(self):
        """Return the settings of `calibration.map_matching.match_trips`."""
        from calibration.map_matching import MatchSettings

        return MatchSettings(matcher=self.matcher, gps_error_m=self.gps_error_m,
                             search_radius_m=self.search_radius_m, max_candidates=self.max_candidates,
                             u_turn_penalty_m=self.u_turn_penalty_m,
                             table_bound_m=self.table_bound_m, max_mean_distance_m=self.max_mean_distance_m,
                             min_matched_share=self.min_matched_share)


class MethodSettings(_Section):
    """The method's settings, shared by one run (`RunConfig`) and the weekly recalibration.

    Everything that says *how* to calibrate, none of *what* (the files) or *where to*.
    """

    penetration_rate: float | list[float] = Field(
        0.075, description="share of all trips the probes are: one number, or one per interval")
    intervals_h: list[tuple[float, float]] = Field(
        default_factory=lambda: list(PAPER_INTERVALS_H),
        description="time-of-day intervals in hours; first is warm-up, last cool-down")
    seed: int = 0
    cleaning: CleaningConfig = CleaningConfig()
    network_update: NetworkUpdateConfig = NetworkUpdateConfig()
    zoning: ZoningConfig = ZoningConfig()
    paths: PathsConfig = PathsConfig()
    flow: FlowConfig = FlowConfig()
    departures: DeparturesConfig = DeparturesConfig()
    supply: SupplyConfig = SupplyConfig()
    access_demand: AccessDemandConfig = AccessDemandConfig()
    simulation: SimulationConfig = SimulationConfig()
    matching: MatchingConfig = MatchingConfig()

    @field_validator("penetration_rate")
    @classmethod
    def _rate(cls, value: float | list[float]) -> float | list[float]:
        rates = value if isinstance(value, list) else [value]
        if not rates or any(not 0 < r <= 1 for r in rates):
            msg = "penetration_rate must lie in (0, 1] (e.g. 0.075 for 7.5% of trips)"
            raise ValueError(msg)
        return value

    @field_validator("intervals_h")
    @classmethod
    def _intervals(cls, intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(intervals) < 3:
            msg = "intervals_h needs at least three intervals: warm-up, one main interval, cool-down"
            raise ValueError(msg)
        previous_end = 0.0
        for i, (begin, end) in enumerate(intervals):
            if begin != previous_end or end <= begin:
                msg = (f"intervals_h[{i}] = ({begin}, {end}): intervals must be contiguous, "
                       f"start at 0 and grow (expected to start at {previous_end})")
                raise ValueError(msg)
            previous_end = end
        if previous_end != 24:
            msg = f"intervals_h must end at 24 (the last ends at {previous_end})"
            raise ValueError(msg)
        return intervals

    @model_validator(mode="after")
    def _rates_per_interval(self) -> MethodSettings:
        if isinstance(self.penetration_rate, list) and len(self.penetration_rate) != len(self.intervals_h):
            msg = (f"penetration_rate has {len(self.penetration_rate)} values but there are "
                   f"{len(self.intervals_h)} intervals: give one number or one per interval")
            raise ValueError(msg)
        return self

    @property
    def intervals_s(self) -> list[tuple[float, float]]:
        """Return the time-of-day intervals in seconds since midnight."""
        return [(b * HOUR_S, e * HOUR_S) for b, e in self.intervals_h]

    def penetration_rates(self) -> list[float]:
        """Return one penetration rate per interval."""
        rates = self.penetration_rate
        return list(rates) if isinstance(rates, list) else [rates] * len(self.intervals_h)


class RunConfig(MethodSettings):
    """Everything one calibration run needs. Paths may be relative to the YAML file."""

    trips: Path = Field(description="map-matched trips, or raw GPS points matched first (Parquet or CSV, "
                                    "recognised by their columns; see README)")
    counts: Path = Field(description="link counts (Parquet, see README)")
    network: Path = Field(description="SUMO .net.xml(.gz) or OpenStreetMap .osm(.gz)")
    truth_dir: Path | None = Field(
        None, description="a twin city's truth/ folder (`trajcal twin` writes it): the run adds the floors, "
                          "the true demand simulated with the true parameters; None for a real city (no floors)")
    output_dir: Path = Field(Path("runs/latest"), description="where this run's outputs go")
    result_storage: Path | None = Field(
        None, description="Prefect result/cache folder; default: .trajcal-cache beside the output folder")
    result_storage_block: str | None = Field(
        None, pattern=r"^[\w-]+/[\w-]+$",
        description="a saved Prefect storage block, type/name (s3-bucket/city-cache); overrides result_storage")
    city: str = Field("city", pattern=r"^[A-Za-z0-9_.-]+$", description="name used for runs and folders")

    @property
    def cache_dir(self) -> Path:
        """Return the cache folder: ``result_storage``, else ``.trajcal-cache`` beside the outputs."""
        return self.result_storage or self.output_dir.parent / ".trajcal-cache"


M = TypeVar("M", bound=BaseModel)


def load_config(path: Path, overrides: dict[str, Any] | None = None) -> RunConfig:
    """Return the validated RunConfig of a YAML file; relative paths resolve against its folder."""
    path = Path(path)
    if not path.exists():
        msg = f"configuration file {path} does not exist."
        raise ConfigError(msg)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        msg = f"{path} is not valid YAML: {exc}"
        raise ConfigError(msg) from exc
    if not isinstance(raw, dict):
        msg = f"{path}: the configuration must be a mapping of keys to values."
        raise ConfigError(msg)
    raw.update(overrides or {})
    for key in ("trips", "counts", "network", "truth_dir", "output_dir", "result_storage"):
        if isinstance(raw.get(key), str) and not Path(raw[key]).is_absolute():
            raw[key] = str((path.parent / raw[key]).resolve())
    return validate_config(raw, source=str(path))


def validate_config(raw: dict[str, Any], *, source: str = "configuration",
                    model: type[M] = RunConfig) -> M:  # type: ignore[assignment]  # mypy: no TypeVar defaults (#3737)
    """Return a RunConfig (or ``model``), turning pydantic's errors into one ConfigError naming each key."""
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"]) or "(top level)"
            if err["type"] == "extra_forbidden":
                lines.append(f"{key}: unknown key (check its spelling; docs/method.md lists every key)")
            else:
                lines.append(f"{key}: {err['msg']}")
        # One line, so that it stands as the command's last line.
        msg = f"{source} is not a valid trajcal configuration: " + "; ".join(lines)
        raise ConfigError(msg) from None


def merge_settings(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` with ``overrides`` laid over it: sections merge key by key, other values replace."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_settings(merged[key], value)
        else:
            merged[key] = value
    return merged


def with_overrides(config: M, overrides: Mapping[str, Any] | None, *, source: str = "overrides") -> M:
    """Return ``config`` with a few settings changed, the rest kept (``{"supply": {"max_iter": 5}}``).

    A misspelt or invalid key fails with a ConfigError naming it, as in a configuration file.
    """
    if not overrides:
        return config
    raw = merge_settings(config.model_dump(mode="json", exclude_unset=True), overrides)
    return validate_config(raw, source=source, model=type(config))


def dump_config(config: RunConfig) -> str:
    """Return the configuration as YAML (what a run records beside its outputs)."""
    data = config.model_dump(mode="json")
    # The run's own fields (files, folders, city) first, then the method's settings.
    own = [name for name in type(config).model_fields if name not in MethodSettings.model_fields]
    ordered = {name: data[name] for name in own} | {k: v for k, v in data.items() if k not in own}
    return yaml.safe_dump(ordered, sort_keys=False)
