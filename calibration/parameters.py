"""The supply parameter space Θ: SUMO meso, insertion, vehicle-type and rerouting parameters.

Each parameter has a default (SUMO's own where it has one), bounds and a kind that
says where SUMO takes it: a command-line option or an attribute of the default
vehicle type. SPSA works on the normalised vector u ∈ [0, 1]^p; `to_unit` and
`from_unit` map between the two. Categorical parameters (junction control, depart
lane and speed) are laid on [0, 1] in equal bins so that SPSA can move them too.

Every name, default and bound was checked against ``sumo --help`` and
``sumo --save-template`` of SUMO 1.28 (the eclipse-sumo wheel), and every parameter
changes a meso run (tests/calibration/test_parameters.py) except the depart lane and
speed: SUMO meso queues a vehicle on an edge, not a lane, and gives it the segment's
speed, so both leave every trip as it was (measured, every choice). They stay in the
space because the paper names them; the screening (``calibration.screening``) drops them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from calibration._errors import ConfigError

ParameterValue = float | int | str | bool


@dataclass(frozen=True)
class ParameterSpec:
    """One calibratable SUMO parameter.

    Attributes
    ----------
    name
        The name trajcal uses (and the configuration names).
    sumo
        The SUMO option (``--meso-tauff``) or vType attribute (``speedFactor``).
    kind
        ``"option"`` or ``"vtype"``.
    default, lower, upper
        Default value and bounds (ignored for categorical).
    choices
        The values of a categorical parameter, in order.
    integer
        Round to a whole number before handing to SUMO.
    unit
        For reports.
    unlimited
        SUMO's value for "no limit" (``--max-depart-delay -1``: wait forever), taken
        at the top of the range: u = 1 maps to it, so the value grows with u up to no limit.
    requires
        Values of other parameters without which this one cannot change a run (the
        rerouting period needs vehicles with a rerouting device); the screening moves it
        from a point where they hold.
    """

    name: str
    sumo: str
    kind: str
    default: ParameterValue
    lower: float = 0.0
    upper: float = 1.0
    choices: tuple[ParameterValue, ...] = ()
    integer: bool = False
    unit: str = ""
    description: str = ""
    unlimited: ParameterValue | None = None
    requires: tuple[tuple[str, ParameterValue], ...] = ()

    @property
    def categorical(self) -> bool:
        """Return whether the parameter takes one of a list of choices."""
        return bool(self.choices)

    def to_unit(self, value: ParameterValue) -> float:
        """Return the value's position in [0, 1] (a categorical sits mid-bin)."""
        if self.categorical:
            index = self.choices.index(value)
            return (index + 0.5) / len(self.choices)
        if self.unlimited is not None and value == self.unlimited:
            return 1.0
        return (float(value) - self.lower) / (self.upper - self.lower)

    def from_unit(self, u: float) -> ParameterValue:
        """Return the physical value at position ``u`` in [0, 1] (clipped)."""
        u = float(np.clip(u, 0.0, 1.0))
        if self.categorical:
            index = min(int(u * len(self.choices)), len(self.choices) - 1)
            return self.choices[index]
        if self.unlimited is not None and u >= 1.0:
            return self.unlimited
        value = self.lower + u * (self.upper - self.lower)
        return int(round(value)) if self.integer else value


    def format(self, value: ParameterValue) -> str:
        """Return the value as a modeller reads it, with its unit: ``1.38 s``, ``0.9``, ``best``."""
        if isinstance(value, bool) or self.categorical:
            return str(value)
        text = f"{int(value)}" if self.integer else f"{float(value):.3g}"
        return f"{text} {self.unit}" if self.unit else text


def _option(name, sumo, default, lower, upper, unit="", description="", integer=False, unlimited=None,
            requires=()):
    return ParameterSpec(name, sumo, "option", default, lower, upper, (), integer, unit, description,
                         unlimited, tuple(requires))


def _vtype(name, sumo, default, lower, upper, unit="", description=""):
    return ParameterSpec(name, sumo, "vtype", default, lower, upper, (), False, unit, description)


def _choice(name, sumo, default, choices, kind="option", description=""):
    return ParameterSpec(name, sumo, kind, default, 0.0, 1.0, tuple(choices), False, "", description)


# Defaults are SUMO 1.28's; bounds are what a meso model of an urban network can
# plausibly take (narrow enough that no corner of Θ gridlocks a city for hours).
_REROUTING = (("rerouting_probability", 0.5),)
PARAMETER_SPACE: dict[str, ParameterSpec] = {
    spec.name: spec
    for spec in [
        _option("meso_tauff", "--meso-tauff", 1.13, 0.8, 2.5, "s", "headway factor free→free"),
        _option("meso_taufj", "--meso-taufj", 1.13, 0.8, 2.5, "s", "headway factor free→jam"),
        _option("meso_taujf", "--meso-taujf", 1.73, 1.0, 3.5, "s", "headway factor jam→free"),
        _option("meso_taujj", "--meso-taujj", 1.4, 0.8, 3.0, "s", "headway factor jam→jam"),
        # SUMO's speed-dependent rule (a negative value): a segment jams above the vehicles
        # that enter it at free-flow headway while the first crosses it, times 1/|value|.
        # A fixed occupancy share (a positive value) is another rule, with a cliff at 0+
        # where every segment jams (measured: 0.05 → mean trip 277 s against 165 s at -1),
        # so the range stays on the speed-dependent side.
        _option("meso_jam_threshold", "--meso-jam-threshold", -1.0, -2.0, -0.25, "",
                "jam threshold, speed-dependent (SUMO's rule scaled by 1/|value|; -1 is SUMO's)"),
        _option("meso_tls_penalty", "--meso-tls-penalty", 0.0, 0.0, 2.0, "",
                "scale of the travel-time penalty at signals (without junction control)"),
        _option("meso_tls_flow_penalty", "--meso-tls-flow-penalty", 0.0, 0.0, 1.5, "",
                "scale of the headway penalty at signals by their green share (1: a signal's flow "
                "is its green share of the link's)"),
        _option("meso_minor_penalty", "--meso-minor-penalty", 0.0, 0.0, 10.0, "s",
                "fixed time penalty on a minor link"),
        _choice("meso_junction_control", "--meso-junction-control", False, (False, True),
                description="simulate signals and priorities explicitly"),
        _choice("meso_junction_control_limited", "--meso-junction-control.limited", False, (False, True),
                description="simulate signals and priorities explicitly where the link beyond is saturated"),
        _option("max_depart_delay", "--max-depart-delay", -1.0, 300.0, 7200.0, "s",
                "how long a vehicle waits to enter before it is dropped (the top of the range, "
                "-1, is forever: SUMO's default)", unlimited=-1.0),
        _choice("depart_lane", "--default.departlane", "best_prob",
                ("random", "free", "allowed", "best", "best_prob", "first"),
                description="lane a vehicle enters on (no effect in meso)"),
        _choice("depart_speed", "--default.departspeed", "avg", ("0", "random", "avg", "max"),
                description="speed a vehicle enters at (no effect in meso)"),
        _vtype("speed_factor", "speedFactor", 1.0, 0.7, 1.3, "", "mean ratio of speed to limit"),
        _vtype("speed_dev", "speedDev", 0.1, 0.0, 0.3, "", "spread of the speed factor"),
        _vtype("min_gap", "minGap", 2.5, 1.0, 5.0, "m", "gap to the leader at standstill"),
        _vtype("length", "length", 5.0, 4.0, 7.5, "m", "vehicle length"),
        # A vehicle with a rerouting device takes the fastest route when it enters, and
        # again every period on the way (SUMO's default period 0: on entering only).
        _option("rerouting_probability", "--device.rerouting.probability", 0.0, 0.0, 1.0, "",
                "share of vehicles that reroute (on entering, and en route every period)"),
        _option("rerouting_period", "--device.rerouting.period", 0.0, 60.0, 1800.0, "s",
                "how often an equipped vehicle reroutes en route (the top of the range, 0, is "
                "never: SUMO's default)", unlimited=0.0, requires=_REROUTING),
        _option("rerouting_adaptation_steps", "--device.rerouting.adaptation-steps", 180, 10, 360,
                "", "steps of the moving average of edge speeds", integer=True, requires=_REROUTING),
    ]
}

#: What SPSA calibrates when neither the configuration nor a screening chooses: the
#: meso headways, the signal penalty and the vehicle type (the paper's demo set).
DEFAULT_PARAMETERS: tuple[str, ...] = (
    "meso_tauff", "meso_taufj", "meso_taujf", "meso_taujj", "meso_tls_penalty", "speed_factor", "min_gap",
)


#: The meso headways of a jammed segment: entering one (free→jam), leaving one (jam→free),
#: between two (jam→jam). They act only where segments jam, so a screening at SUMO's
#: defaults, where the model forms too little queue, cannot see them: on eight draws of the
#: demo and jam twins it dropped all three, although the probes showed queues and the
#: truth's values differ from SUMO's (1.4/2.1/1.8 s against 1.13/1.73/1.4 s).
JAM_HEADWAYS: tuple[str, ...] = ("meso_taufj", "meso_taujf", "meso_taujj")


#: The rerouting device's parameters: drivers who re-plan their route en route.
REROUTING: tuple[str, ...] = tuple(name for name in PARAMETER_SPACE if name.startswith("rerouting_"))

#: What the screening chooses from when none are listed: the whole space but rerouting.
#: The route file's routes are the probes' observed routes, and those already carry the
#: drivers' adaptation to the queues they met; a rerouting device on top of them adapts a
#: second time and drains the very queues the probes waited in. Measured on the twins'
#: draw 4 (truth: drivers rerouting at 0.3): with rerouting screened, SPSA took it to 0.14-0.28
#: and the PM time loss came out 36-49 % short; without, jam's MSE fell from 43,642 to 9,883 s²
#: and its PM error to -17 %, the demo's MSE from 6,069 to 4,645 s² (docs/benchmarks.md).
#: Listed in ``supply.screening.parameters`` or ``supply.parameters``, they are calibrated as any other.
SCREENED_BY_DEFAULT: tuple[str, ...] = tuple(name for name in PARAMETER_SPACE if name not in REROUTING)


def check_names(names: Sequence[str]) -> None:
    """Raise ConfigError if a name is not in the parameter space."""
    unknown = [name for name in names if name not in PARAMETER_SPACE]
    if unknown:
        known = ", ".join(PARAMETER_SPACE)
        msg = f"unknown supply parameter(s) {unknown}; known parameters are: {known}."
        raise ConfigError(msg)


def defaults(names: Sequence[str] | None = None) -> dict[str, ParameterValue]:
    """Return the default value of each named parameter (all when ``names`` is None)."""
    names = list(PARAMETER_SPACE) if names is None else list(names)
    check_names(names)
    return {name: PARAMETER_SPACE[name].default for name in names}


def to_unit(values: Mapping[str, ParameterValue], names: Sequence[str]) -> np.ndarray:
    """Return the normalised vector u ∈ [0, 1]^p of ``values`` in the order of ``names``."""
    check_names(names)
    return np.array([PARAMETER_SPACE[n].to_unit(values[n]) for n in names], dtype=float)


def from_unit(u: np.ndarray, names: Sequence[str]) -> dict[str, ParameterValue]:
    """Return the physical parameter values at the normalised point ``u``."""
    check_names(names)
    return {n: PARAMETER_SPACE[n].from_unit(float(x)) for n, x in zip(names, u, strict=True)}


def check_values(values: Mapping[str, ParameterValue]) -> None:
    """Raise ConfigError for an unknown name or a value outside its bounds."""
    check_names(list(values))
    for name, value in values.items():
        spec = PARAMETER_SPACE[name]
        if spec.categorical:
            if value not in spec.choices:
                msg = f"parameter {name}={value!r} is not one of {list(spec.choices)}."
                raise ConfigError(msg)
        elif spec.unlimited is not None and value == spec.unlimited:
            continue
        elif not spec.lower <= float(value) <= spec.upper:
            unlimited = f" (or {spec.unlimited!r}, no limit)" if spec.unlimited is not None else ""
            msg = (
                f"parameter {name}={value!r} is outside its bounds "
                f"[{spec.lower}, {spec.upper}] {spec.unit}{unlimited}."
            )
            raise ConfigError(msg)


def sumo_options(values: Mapping[str, ParameterValue]) -> list[str]:
    """Return the SUMO command-line options for the ``option`` parameters in ``values``."""
    options: list[str] = []
    for name, value in values.items():
        spec = PARAMETER_SPACE[name]
        if spec.kind != "option":
            continue
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif spec.integer:
            text = str(int(round(float(value))))
        elif isinstance(value, float):
            text = f"{value:.6g}"
        else:
            text = str(value)
        options += [spec.sumo, text]
    return options


def vtype_attributes(values: Mapping[str, ParameterValue]) -> dict[str, str]:
    """Return the vType attributes for the ``vtype`` parameters in ``values``."""
    return {
        PARAMETER_SPACE[name].sumo: f"{float(value):.6g}"
        for name, value in values.items()
        if PARAMETER_SPACE[name].kind == "vtype"
    }


def format_values(values: Mapping[str, ParameterValue]) -> str:
    """Return ``name=value unit`` pairs in physical units: ``meso_tauff=1.38 s, min_gap=2.31 m``."""
    return ", ".join(f"{name}={PARAMETER_SPACE[name].format(value)}" for name, value in values.items())
def screening_contexts(
    names: Sequence[str], start: Mapping[str, ParameterValue],
) -> dict[str, dict[str, float]]:
    """Return, per parameter that needs another one switched on, the normalised values to screen it at.

    A parameter's ``requires`` count when the parameter required is screened too and is
    off at ``start`` (0 or False: no rerouting device): it is then moved from ``start``
    with the required value set (``calibration.screening.oat_design``'s contexts).
    """
    check_names(names)
    contexts: dict[str, dict[str, float]] = {}
    for name in names:
        needed = {
            other: PARAMETER_SPACE[other].to_unit(value)
            for other, value in PARAMETER_SPACE[name].requires
            if other in names and not start.get(other, PARAMETER_SPACE[other].default)
        }
        if needed:
            contexts[name] = needed
    return contexts
