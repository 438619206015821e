"""Building a SUMO network from OpenStreetMap with netconvert, and the speed patch, for real."""

from __future__ import annotations

import pytest

from calibration._errors import InputError
from calibration.network import osm_to_network, read_network, write_speed_patched_network

pytestmark = pytest.mark.sumo

# A small grid of residential streets in Berlin, with a signal at its centre.
NODES = {(i, j): (52.4300 + 0.002 * i, 13.5300 + 0.003 * j) for i in range(3) for j in range(3)}


def _osm() -> str:
    ids = {key: 100 + n for n, key in enumerate(NODES)}
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="trajcal-test">']
    for key, (lat, lon) in NODES.items():
        tag = '<tag k="highway" v="traffic_signals"/>' if key == (1, 1) else ""
        lines.append(f'  <node id="{ids[key]}" lat="{lat}" lon="{lon}" version="1">{tag}</node>')
    way = 1
    for i in range(3):
        for a, b in (((i, 0), (i, 1)), ((i, 1), (i, 2)), ((0, i), (1, i)), ((1, i), (2, i))):
            lines.append(f'  <way id="{way}" version="1"><nd ref="{ids[a]}"/><nd ref="{ids[b]}"/>'
                         f'<tag k="highway" v="residential"/><tag k="maxspeed" v="30"/></way>')
            way += 1
    lines.append("</osm>")
    return "\n".join(lines)


def test_osm_extract_becomes_a_geo_referenced_drivable_network(tmp_path):
    osm = tmp_path / "city.osm"
    osm.write_text(_osm())
    net_file = osm_to_network(osm, tmp_path / "out" / "city.net.xml")
    network = read_network(net_file)
    assert network.has_geo
    assert len(network.edges) >= 12  # 12 two-way streets, some joined by --geometry.remove
    assert (network.edges["speed_limit_mps"] - 30 / 3.6).abs().max() < 0.1
    assert 13.52 < network.edges["lon"].mean() < 13.54
    assert "tlLogic" in net_file.read_text()  # the OSM signal became a SUMO traffic light
    assert 1 <= network.edges["signalised"].sum() < len(network.edges)  # its approaches, and no other edge
    assert [p.name for p in net_file.parent.iterdir()] == ["city.net.xml"]  # nothing half-written


def test_bad_osm_leaves_nothing_behind(tmp_path):
    bad = tmp_path / "bad.osm"
    bad.write_text("<osm><way id='1'><nd ref='9'/></way>")
    with pytest.raises(InputError, match="netconvert could not build a network"):
        osm_to_network(bad, tmp_path / "out" / "bad.net.xml")
    assert not any((tmp_path / "out").iterdir())


def test_speed_patch_changes_only_the_named_edges(tmp_path, adlershof_file, adlershof):
    edge = adlershof.edges.index[0]
    out = write_speed_patched_network(adlershof_file, {edge: 7.5}, tmp_path / "patched.net.xml")
    patched = read_network(out).edges
    assert patched.loc[edge, "speed_limit_mps"] == pytest.approx(7.5)
    others = patched.index != edge
    assert (patched.loc[others, "speed_limit_mps"] == adlershof.edges.loc[others, "speed_limit_mps"]).all()


def test_turns_carry_their_priority_and_their_wait_for_the_red(adlershof):
    import sumolib

    from calibration.network import _red_wait_s

    # SUMO's rule: each red run r of a cycle C adds r² / (2C), wrapping round the cycle
    cycle = [(77.0, False), (3.0, False), (5.0, True), (5.0, True)]  # the bundled network's first signal, link 0
    assert _red_wait_s(cycle, 90.0) == pytest.approx(10.0**2 / 180)
    wrapped = [(77.0, True), (3.0, True), (5.0, False), (5.0, True)]  # one red run of 85 s over the cycle's end
    assert _red_wait_s(wrapped, 90.0) == pytest.approx(85.0**2 / 180)
    assert _red_wait_s([(30.0, True)], 30.0) == 15.0
    # the bundled network: a signalised turn's wait lies within half its cycle; the minor
    # turns are those whose every passenger connection has a lowercase state
    assert len(adlershof.signal_red_wait_s) > 50
    assert all(0 <= w <= 60 for w in adlershof.signal_red_wait_s.values())
    net = sumolib.net.readNet(str(adlershof.net_file))
    for (a, b) in list(adlershof.minor_turns)[:50]:
        states = {c.getState() for c in net.getEdge(a).getOutgoing()[net.getEdge(b)]}
        assert not any(state.isupper() for state in states), (a, b, states)
    major = [(e, s) for e, succ in adlershof.successors.items() for s in succ
             if (e, s) not in adlershof.minor_turns and (e, s) not in adlershof.signal_red_wait_s]
    assert major
    for (a, b) in major[:50]:
        states = {c.getState() for c in net.getEdge(a).getOutgoing()[net.getEdge(b)]}
        assert any(state.isupper() for state in states) or any(c.getTLSID() for c in
                                                               net.getEdge(a).getOutgoing()[net.getEdge(b)])
