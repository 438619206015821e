"""What twin city to build: the true parameters, the demand level, and the presets.

The truth lies outside trajcal's model class by default (:func:`outside_model_class`
says why): drivers reroute en route, minor links cost time, speeds spread, a share of
the trips are trucks (a second, longer and slower vehicle type), and the truth may be
simulated with SUMO's microscopic model instead of meso.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from calibration import parameters as param_space
from calibration.network import bundled_network
from twincity.gps import GpsTraceSpec

MPH_MPS = 0.44704
SLOW_LIMIT_MPS = 5 * MPH_MPS  # below: parking search (the method's cleaning rule)
FAST_LIMIT_MPS = 100 * MPH_MPS  # above: GPS drift

# --- the truth ---------------------------------------------------------------------------
# True supply parameters of the passenger cars: the seven trajcal calibrates by default
# all differ from SUMO 1.28's defaults (tauff 1.13, taufj 1.13, taujf 1.73, taujj 1.4, tls
# penalty 0, speedFactor 1.0, minGap 2.5) and lie inside PARAMETER_SPACE, so a calibration
# that starts from the defaults has somewhere to go. The signal penalty is the one that
# shapes congestion: it both delays every crossing and scales a signal's flow by its
# green share (1 - penalty × red share); at 0 the network never congests, at 0.8 it
# gridlocks before both peaks congest.
MODEL_CLASS_PARAMETERS: dict[str, param_space.ParameterValue] = {
    "meso_tauff": 1.4,
    "meso_taufj": 1.4,
    "meso_taujf": 2.1,
    "meso_taujj": 1.8,
    "meso_tls_penalty": 0.5,
    "speed_factor": 0.9,
    "min_gap": 3.0,
}
# What a real city adds and the default calibration leaves at SUMO's defaults: drivers
# who reroute en route on the current travel times (30 %, every 5 minutes), a fixed time
# penalty on minor links, and a wider spread of the drivers' speed factors.
TRUE_PARAMETERS: dict[str, param_space.ParameterValue] = MODEL_CLASS_PARAMETERS | {
    "meso_minor_penalty": 0.5,
    "speed_dev": 0.2,
    "rerouting_probability": 0.3,
    "rerouting_period": 300.0,
}
CAR_TYPE = "DEFAULT_VEHTYPE"  # SUMO's default type, the one the adapter redefines from θ
TRUCK_TYPE = "truck"
# The trucks: a second vehicle type, twice a car's length (outside the length bounds of
# PARAMETER_SPACE) and slower (top speed 80 km/h, 80 % of the limit, slow to accelerate).
TRUCK_ATTRIBUTES: dict[str, float | str] = {
    "vClass": "truck", "guiShape": "truck", "length": 12.0, "minGap": 3.0,
    "maxSpeed": round(80 / 3.6, 2), "speedFactor": 0.8, "speedDev": 0.05, "accel": 0.8,
    "decel": 4.0,
}
_TRUCK_KEYS = {"vClass", "guiShape", "color", "length", "width", "minGap", "maxSpeed", "speedFactor",
               "speedDev", "accel", "decel", "emergencyDecel", "sigma", "tau", "carFollowModel"}
TRUCK_SHARE = 0.08  # of the trips, on every path and at every hour

# The demo city: 57,000 trips a day, seed 2 (zones and work zones); the jam city the
# same at 60,500. Chosen with benchmarks/bench_twin_congestion.py on the truth outside
# the model class. Demo (day 0): time loss from the scheduled departure (insertion wait
# included) at 2.6 (AM) and 3.6 (PM) × midday, SUMO's on-road time loss 1.7 and 2.2 ×,
# mean insertion delay 20 s, 3.6 % of the probe trips below 5 mph, every trip arriving.
# Jam (all ten days): 5.4 % of the probe trips below 5 mph, mean insertion delay 49 s,
# time loss from the scheduled departure 3.6 and 6.4 × midday (on-road 1.9 and 2.3 ×),
# no gridlock (the lowest day 99.995 % of its trips arriving, at most 6 teleports a
# day). The cliff is close: at 61,000 day 1 gridlocks, at 62,000 day 10, at 64,000
# day 5 (day 0 alone had looked fine there). Other seeds put one peak's bottleneck much
# closer to the other's cliff (see docs/benchmarks.md, "Twin congestion").
DEMO_TRIPS_PER_DAY = 57_000.0
DEMO_SEED = 2
JAM_TRIPS_PER_DAY = 60_500.0


class TwinSpec(BaseModel):
    """What twin city to build: demand level, days, probes, counts and the true parameters.

    ``TwinSpec()`` is the demo preset; ``TwinSpec.small()`` the one for tests.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    trips_per_day: float = Field(DEMO_TRIPS_PER_DAY, gt=0,
                                 description="expected full-scale trips of an average weekday")
    # Two weeks: a city has weeks of probe data (the weekly flow reads four). With one
    # week the calibrated AM peak came out 5.5-5.8 % short on all four probe draws
    # measured; with two, three of the four had every interval within 5 %
    # (CHANGELOG.md, "History of measurements").
    n_days: int = Field(10, ge=1, le=60, description="simulated weekdays")
    penetration_rate: float = Field(0.075, gt=0, le=1, description="probe share of completed trips")
    probe_length_bias: float = Field(
        0.0, ge=0, le=3,
        description="a trip's chance of being a probe grows as (route length / mean) ** bias; 0: uniform")
    n_zones: int = Field(10, ge=2, le=60, description="hidden zones")
    access_edges_per_zone: int = Field(4, ge=1, description="origin/destination edges per zone")
    max_routes_per_pair: int = Field(3, ge=1, le=3,
                                     description="routes per origin/destination edge pair")
    n_count_links: int = Field(12, ge=0, description="counted links")
    abnormal_share: float = Field(0.005, ge=0, le=0.5, description="abnormal share of probes")
    min_abnormal: int = Field(5, ge=0, description="at least this many abnormal probes")
    gps_noise_m: float = Field(5.0, ge=0, description="std. dev. of origin/destination points, m")
    gps: GpsTraceSpec = Field(default_factory=GpsTraceSpec, description="the probes' raw GPS (twincity.gps)")
    seed: int = Field(DEMO_SEED, ge=0)
    probe_seed: int | None = Field(
        None, ge=0,
        description="seed of the probe draw alone; None: ``seed``. Another value keeps the city, its "
                    "days and counts and draws other probes (how much one sample sways a calibration)")
    # --- the truth: what SUMO simulates the city with (outside the model class by default)
    true_parameters: dict[str, float | int | str | bool] = Field(
        default_factory=lambda: dict(TRUE_PARAMETERS),
        description="supply parameters of the cars, by trajcal name (calibration.parameters)")
    truck_share: float = Field(TRUCK_SHARE, ge=0, lt=1,
                               description="share of the trips driven by trucks, a second vehicle type")
    truck_attributes: dict[str, float | str] = Field(
        default_factory=lambda: dict(TRUCK_ATTRIBUTES), description="SUMO vType attributes of the trucks")
    microscopic: bool = Field(
        False, description="simulate the truth with SUMO's microscopic model instead of meso "
                           "(the strongest test of a meso calibration; minutes per day, not seconds)")
    start_date: dt.date = Field(dt.date(2024, 3, 4), description="first weekday (a Monday)")
    network: Path | None = Field(None, description="SUMO network; None: bundled Berlin-Adlershof")
    timeout_s: float = Field(600.0, gt=0, description="wall-clock limit of each day's SUMO run")
    # A city's network does not lock up for good; a meso grid near capacity can, and then a
    # day runs until timeout_s (three weekdays of 13 of the benchmark city at 280,000 trips). With
    # a limit, SUMO stops such a day there and the twin replaces it by the next weekday.
    max_teleports: int | None = Field(
        None, ge=1,
        description="a day's SUMO run past this many teleports is gridlocked: it is dropped and the next "
                    "weekday simulated in its place (at most a quarter of the days); None: no limit")

    @field_validator("true_parameters")
    @classmethod
    def _check_parameters(cls, value: dict[str, Any]) -> dict[str, Any]:
        param_space.check_values(value)
        return value

    @field_validator("truck_attributes")
    @classmethod
    def _check_truck(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(value) - _TRUCK_KEYS)
        if unknown:
            msg = f"truck_attributes: unknown vType attribute(s) {unknown}; known: {sorted(_TRUCK_KEYS)}."
            raise ValueError(msg)
        for key in ("length", "maxSpeed", "speedFactor", "accel", "decel"):
            if key in value and not float(value[key]) > 0:
                msg = f"truck_attributes: {key} must be positive, got {value[key]!r}."
                raise ValueError(msg)
        return value

    @classmethod
    def small(cls, **overrides: Any) -> TwinSpec:
        """Return the test preset: 6,000 trips a day for 2 days, free-flowing (seconds of SUMO).

        The probe share is twice the demo's so that each time-of-day interval of two days
        still holds a hundred-odd probe trips. Its truth is inside the model class (the
        seven calibrated parameters, cars only, meso): the tests of the method's mechanics
        need a truth the method can represent. The truth options are tested on it with
        overrides (``truck_share``, ``true_parameters``, ``microscopic``).
        """
        values = {"trips_per_day": 6_000.0, "n_days": 2, "n_zones": 8, "access_edges_per_zone": 3,
                  "penetration_rate": 0.15, "timeout_s": 120.0,
                  "true_parameters": dict(MODEL_CLASS_PARAMETERS), "truck_share": 0.0}
        return cls(**(values | overrides))

    @classmethod
    def demo(cls, **overrides: Any) -> TwinSpec:
        """Return the demo preset: a congested city, 10 weekdays (the defaults)."""
        return cls(**overrides)

    @classmethod
    def jam(cls, **overrides: Any) -> TwinSpec:
        """Return the jam preset: the demo city with more demand, queues in both peaks.

        Its peaks hold the trips a GPS trace sees stuck in queues (≥ 5 % of the probe
        trips below 5 mph from their scheduled departure, a mean insertion wait ≥ 30 s)
        and still clear over its ten days (no gridlock, a few teleports); see JAM_TRIPS_PER_DAY.
        """
        return cls(**({"trips_per_day": JAM_TRIPS_PER_DAY} | overrides))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TwinSpec:
        """Return the preset ``name`` (``small``, ``demo`` or ``jam``) with ``overrides``."""
        presets = {"small": cls.small, "demo": cls.demo, "jam": cls.jam}
        if name not in presets:
            msg = f"unknown twin preset {name!r}; known presets: {', '.join(presets)}."
            raise ValueError(msg)
        return presets[name](**overrides)

    def vehicle_types(self) -> dict[str, dict[str, float | str]]:
        """Return the vehicle types the route files define themselves (the trucks, if any)."""
        return {TRUCK_TYPE: dict(self.truck_attributes)} if self.truck_share > 0 else {}

    def probe_draw_seed(self) -> int:
        """Return the seed of the probe draw and of the abnormal probes."""
        return self.seed if self.probe_seed is None else self.probe_seed

    def network_file(self) -> Path:
        """Return the network file (the bundled one when none is given)."""
        return Path(self.network) if self.network is not None else bundled_network()

    def max_dropped_days(self) -> int:
        """Return how many gridlocked days may be replaced before the build fails (0 without a limit)."""
        return 0 if self.max_teleports is None else max(1, self.n_days // 4)

    def dates(self, n: int | None = None) -> list[dt.date]:
        """Return ``n`` (default ``n_days``) consecutive weekdays from ``start_date`` on (weekends skipped)."""
        n = self.n_days if n is None else n
        dates: list[dt.date] = []
        day = self.start_date
        while len(dates) < n:
            if day.weekday() < 5:
                dates.append(day)
            day += dt.timedelta(days=1)
        return dates


def outside_model_class(spec: TwinSpec) -> list[str]:
    """Return why the twin's truth is no point of trajcal's parameter space (empty: it is one).

    trajcal simulates one vehicle type, SUMO's default, in meso, with its attributes and
    the meso options taken from θ ∈ ``PARAMETER_SPACE`` (``calibration.simulation``). A
    truth with a second vehicle type, or simulated in micro, is no such run for any θ.
    """
    reasons = []
    if spec.truck_share > 0:
        reasons.append(f"{spec.truck_share:.0%} of the trips are trucks, a second vehicle type "
                       "(θ describes one, the cars)")
        length = float(spec.truck_attributes.get("length", 0.0))
        bounds = param_space.PARAMETER_SPACE["length"]
        if not bounds.lower <= length <= bounds.upper:
            reasons.append(f"the trucks' length {length:g} m is outside the parameter space's bounds "
                           f"[{bounds.lower:g}, {bounds.upper:g}] m")
        vtype_names = {p.sumo for p in param_space.PARAMETER_SPACE.values() if p.kind == "vtype"}
        beyond = sorted(set(spec.truck_attributes) - vtype_names - {"vClass", "guiShape", "color"})
        if beyond:
            reasons.append(f"the trucks' {', '.join(beyond)} are no parameters of the space")
    if spec.microscopic:
        reasons.append("simulated with SUMO's microscopic model (trajcal calibrates meso)")
    return reasons


def day_seed(seed: int, day: int) -> int:
    """Return the SUMO seed the truth of twin day ``day`` is simulated with (a floor takes another)."""
    return seed * 1000 + day
