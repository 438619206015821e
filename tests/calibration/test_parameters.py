"""The parameter space Θ: names and defaults as SUMO 1.28 has them, and each parameter reaching a meso run."""

from __future__ import annotations

import random
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from calibration import parameters as param_space
from calibration._errors import ConfigError
from calibration.parameters import PARAMETER_SPACE
from calibration.simulation import run_simulation, sumo_binary

# No effect in meso by construction: a vehicle is queued on an edge, not a lane, and
# takes the segment's speed (see the module docstring).
NO_EFFECT_IN_MESO = ("depart_lane", "depart_speed")


@pytest.fixture(scope="module")
def sumo_template() -> dict[str, str]:
    """Return every SUMO option's default value, from ``sumo --save-template``."""
    out = subprocess.run([sumo_binary(), "--save-template", "-"], capture_output=True, text=True, check=True)
    root = ET.fromstring(out.stdout[out.stdout.index("<"):])
    return {elem.tag: elem.get("value", "") for elem in root.iter() if "value" in elem.attrib}


def test_every_option_exists_in_sumo_with_the_default_we_claim(sumo_template):
    for spec in PARAMETER_SPACE.values():
        if spec.kind != "option":
            continue
        option = spec.sumo.removeprefix("--")
        assert option in sumo_template, f"{spec.name}: SUMO 1.28 has no option {spec.sumo}"
        ours = param_space.sumo_options({spec.name: spec.default})[1]
        # SUMO's -1 ("no device unless named") and our 0 equip no vehicle alike
        theirs = {"-1": "0"}.get(sumo_template[option], sumo_template[option]) \
            if spec.name == "rerouting_probability" else sumo_template[option]
        assert float(ours) == float(theirs) if _numeric(ours) else ours == theirs, (spec.name, ours, theirs)


def _numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def test_unit_mapping_round_trips_and_the_unlimited_value_sits_at_the_top():
    names = list(PARAMETER_SPACE)
    u = param_space.to_unit(param_space.defaults(), names)
    assert ((u >= 0) & (u <= 1)).all()
    assert param_space.from_unit(u, names) == param_space.defaults()
    delay = PARAMETER_SPACE["max_depart_delay"]
    assert delay.to_unit(-1.0) == 1.0 and delay.from_unit(1.0) == -1.0
    assert delay.from_unit(0.0) == 300.0 and delay.from_unit(0.999) == pytest.approx(7193.1)
    period = PARAMETER_SPACE["rerouting_period"]
    assert period.from_unit(1.0) == 0.0 and period.from_unit(0.5) == 930.0
    param_space.check_values({"max_depart_delay": -1.0, "rerouting_period": 0.0})
    with pytest.raises(ConfigError, match=r"max_depart_delay=100.0 is outside its bounds .*\(or -1.0, no limit\)"):
        param_space.check_values({"max_depart_delay": 100.0})
    with pytest.raises(ConfigError, match="meso_jam_threshold=0.5 is outside its bounds"):
        param_space.check_values({"meso_jam_threshold": 0.5})


@pytest.fixture(scope="module")
def queued_routes(adlershof, tmp_path_factory):
    """1,200 vehicles in 12 minutes on six routes through signals: queues, waits to enter."""
    rng = random.Random(2)
    edges = adlershof.edges
    starts = [e for e in edges.index if edges.at[e, "lanes"] >= 2]
    routes: list[list[str]] = []
    while len(routes) < 6:
        route = [rng.choice(starts)]
        while len(route) < 15:
            nxt = [e for e in sorted(adlershof.successors.get(route[-1], ())) if e not in route]
            if not nxt:
                break
            route.append(rng.choice(nxt))
        if len(route) >= 12 and edges.loc[route, "signalised"].sum() >= 2:
            routes.append(route)
    root = ET.Element("routes")
    for i, depart in enumerate(sorted(rng.uniform(0, 720) for _ in range(1200))):
        vehicle = ET.SubElement(root, "vehicle", id=f"v{i}", depart=f"{depart:.1f}")
        ET.SubElement(vehicle, "route", edges=" ".join(routes[i % len(routes)]))
    path = tmp_path_factory.mktemp("queued") / "queued.rou.xml"
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def _travel_times(net_file, routes, values):
    trips = run_simulation(net_file, [routes], parameters=values, record_routes=False).trips
    return trips.set_index("vehicle_id").sort_index()["travel_time_s"]


def _far_value(name: str):
    """Return the value at the end of the range farther from the default (a categorical's other choice)."""
    spec = PARAMETER_SPACE[name]
    u0 = spec.to_unit(spec.default)
    return spec.from_unit(0.0 if u0 > 0.5 else 1.0)


@pytest.mark.sumo
@pytest.mark.parametrize("kind", ["option", "vtype", "rerouting"])
def test_every_parameter_changes_a_meso_run(adlershof_file, queued_routes, kind):
    """Each parameter moved from its default changes the trips (a rerouting one with devices fitted)."""
    rerouting = [n for n in PARAMETER_SPACE if n.startswith("rerouting_")]
    names = {"option": [n for n, s in PARAMETER_SPACE.items() if s.kind == "option" and n not in rerouting
                        and n not in NO_EFFECT_IN_MESO],
             "vtype": [n for n, s in PARAMETER_SPACE.items() if s.kind == "vtype"],
             "rerouting": rerouting}[kind]
    context = {"rerouting_probability": 0.3} if kind == "rerouting" else {}
    base = _travel_times(adlershof_file, queued_routes, context)
    for name in names:
        if name in context:
            moved = _travel_times(adlershof_file, queued_routes, {name: _far_value(name)})
            base_here = _travel_times(adlershof_file, queued_routes, {})
        else:
            # the rerouting period is moved to 60 s: its default (0) is the top of the range
            value = 60.0 if name == "rerouting_period" else _far_value(name)
            moved = _travel_times(adlershof_file, queued_routes, {**context, name: value})
            base_here = base
        changed = (moved.reindex(base_here.index) != base_here).sum()
        assert changed > 0.05 * len(base_here), f"{name} at {PARAMETER_SPACE[name]} changed {changed} trips"


@pytest.mark.sumo
def test_depart_lane_and_speed_leave_a_meso_run_as_it_was(adlershof_file, queued_routes):
    base = _travel_times(adlershof_file, queued_routes, {})
    # the choices farthest from the defaults (best_prob, avg)
    for name, choice in [("depart_lane", "random"), ("depart_lane", "first"), ("depart_speed", "0"),
                         ("depart_speed", "max")]:
        same = _travel_times(adlershof_file, queued_routes, {name: choice})
        assert np.array_equal(same.to_numpy(), base.to_numpy()), (name, choice)
