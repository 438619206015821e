"""Known-answer tests for calibration.network_update on constructed traversals."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration._errors import InputError
from calibration.network_update import free_flow_speed_limits

H = 3600.0
PAPER = {"relative": False, "tolerance": 0.0}  # the paper's absolute rule: new limit = free-flow speed


@pytest.fixture
def edges() -> pd.DataFrame:
    return pd.DataFrame(
        {"length_m": [100.0] * 5, "speed_limit_mps": [10.0] * 5},
        index=pd.Index(["e0", "e1", "e2", "e3", "e4"], name="edge_id"),
    )


def trip(trip_id: str, enter_s: float, route: list[str], speeds_mps: list[float]) -> dict:
    """A trip whose interior edges (all but first and last) are driven at ``speeds_mps``.

    The first edge is left at ``enter_s``; the first and last edge take 10 s each.
    """
    exits = [enter_s]
    for speed in speeds_mps:
        exits.append(exits[-1] + 100.0 / speed)
    exits.append(exits[-1] + 10.0)
    return {"trip_id": trip_id, "depart_s": enter_s - 10.0, "arrival_s": exits[-1],
            "edges": route, "exit_times_s": exits}


def test_percentile_of_off_peak_interior_traversals(edges):
    rows = [trip(f"night{i}", 23 * H, ["e0", "e1", "e4"], [v]) for i, v in enumerate(range(5, 15))]
    rows += [trip(f"peak{i}", 8 * H, ["e0", "e1", "e4"], [2.0]) for i in range(20)]
    rows += [trip(f"few{i}", 12 * H, ["e0", "e2", "e4"], [9.0]) for i in range(3)]
    result = free_flow_speed_limits(pd.DataFrame(rows), edges, **PAPER)
    table = result.speeds.set_index("edge_id")

    # 80th percentile (linear) of 5, 6, ..., 14 m/s is 5 + 0.8 * 9.
    assert table.loc["e1", "observations"] == 10
    assert table.loc["e1", "new_speed_mps"] == pytest.approx(12.2)
    assert table.loc["e1", "updated"]
    # Too few observations: the limit stays.
    assert table.loc["e2", "observations"] == 3
    assert table.loc["e2", "free_flow_speed_mps"] == pytest.approx(9.0)
    assert table.loc["e2", "new_speed_mps"] == 10.0
    assert not table.loc["e2", "updated"]
    # First and last edges are never observed; e3 is not driven at all.
    assert table.loc[["e0", "e3", "e4"], "observations"].tolist() == [0, 0, 0]
    assert np.isnan(table.loc["e3", "free_flow_speed_mps"])
    assert table["old_speed_mps"].tolist() == [10.0] * 5
    assert result.new_speed_mps == {"e1": pytest.approx(12.2)}
    assert result.speeds["edge_id"].tolist() == ["e0", "e1", "e2", "e3", "e4"]


def test_cap_and_min_observations(edges):
    rows = [trip(f"t{i}", 2 * H, ["e0", "e1", "e2", "e4"], [20.0, 4.0]) for i in range(4)]
    trips = pd.DataFrame(rows)
    result = free_flow_speed_limits(trips, edges, min_observations=4, **PAPER)
    new = result.speeds.set_index("edge_id")["new_speed_mps"]
    assert new["e1"] == pytest.approx(13.0)  # 20 m/s capped at 1.3 x 10 m/s
    assert new["e2"] == pytest.approx(5.0)   # 4 m/s floored at 0.5 x 10 m/s
    unbounded = free_flow_speed_limits(trips, edges, min_observations=4, max_speed_ratio=None,
                                       min_speed_ratio=None, **PAPER)
    assert unbounded.new_speed_mps["e1"] == pytest.approx(20.0)
    assert unbounded.new_speed_mps["e2"] == pytest.approx(4.0)  # lowered without a floor, as in the paper


def test_edges_too_short_to_time_keep_their_limit(edges):
    """An edge crossed in under min_edge_time_s cannot be timed with whole-second timestamps."""
    rows = [trip(f"t{i}", 2 * H, ["e0", "e1", "e4"], [4.0]) for i in range(12)]
    trips = pd.DataFrame(rows)
    length_s = edges.loc["e1", "length_m"] / edges.loc["e1", "speed_limit_mps"]
    kept = free_flow_speed_limits(trips, edges, min_edge_time_s=length_s + 1, **PAPER)
    assert "e1" not in kept.new_speed_mps
    assert free_flow_speed_limits(trips, edges, min_edge_time_s=length_s - 1, **PAPER).new_speed_mps["e1"] > 0


def test_free_flow_windows_wrap_midnight_and_exclude_their_end(edges):
    enter = [23 * H + 3590, 5 * H + 3590, 6 * H, 10 * H, 15 * H, 24 * H + 60]
    rows = [trip(f"t{i}", t, ["e0", "e1", "e4"], [10.0]) for i, t in enumerate(enter)]
    result = free_flow_speed_limits(pd.DataFrame(rows), edges, min_observations=1)
    # 23:59:50, 05:59:50, 10:00 and 00:01 (next day) count; 06:00 and 15:00 do not.
    assert result.speeds.set_index("edge_id").loc["e1", "observations"] == 4
    custom = free_flow_speed_limits(pd.DataFrame(rows), edges, free_flow_intervals_s=[(6 * H, 7 * H)])
    assert custom.speeds.set_index("edge_id").loc["e1", "observations"] == 1


def test_bad_input_is_reported(edges):
    bad = trip("short", 23 * H, ["e0", "e1", "e4"], [10.0])
    bad["exit_times_s"] = bad["exit_times_s"][:-1]
    with pytest.raises(InputError, match="'short'"):
        free_flow_speed_limits(pd.DataFrame([bad]), edges)
    unknown = trip("lost", 23 * H, ["e0", "zz", "e4"], [10.0])
    with pytest.raises(InputError, match="'lost' uses edge 'zz'"):
        free_flow_speed_limits(pd.DataFrame([unknown]), edges)
    with pytest.raises(InputError, match="percentile"):
        free_flow_speed_limits(pd.DataFrame([unknown]), edges, percentile=120)
    with pytest.raises(InputError, match="window"):
        free_flow_speed_limits(pd.DataFrame([unknown]), edges, free_flow_intervals_s=[(H, H)])


def test_relative_rule_changes_only_the_edges_that_stand_out(edges):
    """Drivers at 0.9 × the limit everywhere is the speed factor, not wrong limits."""
    rows = []
    for i in range(12):  # e1, e2, e3 driven at 9 m/s: 0.9 × their 10 m/s limit
        rows.append(trip(f"a{i}", 23 * H, ["e0", "e1", "e2", "e3", "e4"], [9.0, 9.0, 9.0]))
        rows.append(trip(f"b{i}", 23 * H, ["e0", "e3", "e4"], [9.0]))
    table_rows = free_flow_speed_limits(pd.DataFrame(rows), edges, min_kind_edges=3)
    assert table_rows.typical_ratios == {"unsignalised": pytest.approx(0.9)}
    assert table_rows.new_speed_mps == {}  # every edge at the typical ratio keeps its limit
    # Now e2 is driven at 4.5 m/s, half the typical speed: only it changes, to 10 × 0.5.
    slow = [dict(r, exit_times_s=list(r["exit_times_s"])) for r in rows]
    for r in slow:
        if r["trip_id"].startswith("a"):
            r["exit_times_s"][2:] = [t + 100 / 4.5 - 100 / 9.0 for t in r["exit_times_s"][2:]]
    result = free_flow_speed_limits(pd.DataFrame(slow), edges, min_kind_edges=3)
    assert result.new_speed_mps == {"e2": pytest.approx(5.0, rel=1e-6)}
    table = result.speeds.set_index("edge_id")
    assert table.loc["e2", "relative_speed"] == pytest.approx(0.5, rel=1e-6)
    assert table.loc["e1", "relative_speed"] == pytest.approx(1.0)
    # The paper's rule copies the 0.9 into every covered edge.
    paper = free_flow_speed_limits(pd.DataFrame(rows), edges, min_kind_edges=3, **PAPER)
    assert paper.typical_ratios == {"unsignalised": pytest.approx(0.9)}  # measured, not applied
    assert paper.speed_factor == pytest.approx(0.9)
    assert paper.new_speed_mps == {"e1": pytest.approx(9.0), "e2": pytest.approx(9.0),
                                   "e3": pytest.approx(9.0)}


def test_tolerance_keeps_small_changes(edges):
    rows = [trip(f"t{i}", 23 * H, ["e0", "e1", "e4"], [9.2]) for i in range(10)]
    assert free_flow_speed_limits(pd.DataFrame(rows), edges, relative=False, tolerance=0.1).new_speed_mps == {}
    assert free_flow_speed_limits(pd.DataFrame(rows), edges, relative=False,
                                  tolerance=0.05).new_speed_mps == {"e1": pytest.approx(9.2)}
    with pytest.raises(InputError, match="tolerance"):
        free_flow_speed_limits(pd.DataFrame(rows), edges, tolerance=1.0)


def signal_approaches(n_each: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Seven edges driven at 0.9 × the limit and five signal approaches at 0.25 × (the red phase)."""
    names = [f"u{k}" for k in range(7)] + [f"s{k}" for k in range(5)]
    edges = pd.DataFrame({"length_m": 100.0, "speed_limit_mps": 10.0,
                          "signalised": [n.startswith("s") for n in names]},
                         index=pd.Index(["in", *names, "out"], name="edge_id").drop(["in", "out"]))
    edges = pd.concat([pd.DataFrame({"length_m": 100.0, "speed_limit_mps": 10.0, "signalised": False},
                                    index=pd.Index(["in", "out"], name="edge_id")), edges])
    speeds = [9.0] * 7 + [2.5] * 5
    rows = [trip(f"t{i}", 23 * H, ["in", *names, "out"], speeds) for i in range(n_each)]
    return pd.DataFrame(rows), edges


def test_signal_approaches_are_read_against_each_other():
    """A red phase in the off-peak speeds is the signal's delay (meso's tls penalty), not a wrong limit."""
    trips, edges = signal_approaches(10)
    result = free_flow_speed_limits(trips, edges)
    assert result.typical_ratios == {"unsignalised": pytest.approx(0.9), "signalised": pytest.approx(0.25)}
    assert result.new_speed_mps == {}
    table = result.speeds.set_index("edge_id")
    assert table.loc["s0", "typical_ratio"] == pytest.approx(0.25)
    assert table.loc["s0", "relative_speed"] == pytest.approx(1.0)
    assert table.loc["s0", "signalised"] and not table.loc["u0", "signalised"]
    # One network-wide ratio would have halved every approach's limit (the old behaviour).
    pooled = free_flow_speed_limits(trips, edges.drop(columns="signalised"))
    assert pooled.new_speed_mps == {f"s{k}": pytest.approx(5.0) for k in range(5)}


def test_a_kind_too_thinly_covered_keeps_its_limits():
    trips, edges = signal_approaches(10)
    slow_u0 = trips.copy()
    slow_u0["exit_times_s"] = [[t if j < 1 else t + 100 / 4.5 - 100 / 9.0 for j, t in enumerate(x)]
                               for x in trips["exit_times_s"]]  # u0 at half the typical speed
    result = free_flow_speed_limits(slow_u0, edges, min_kind_edges=6)
    assert np.isnan(result.typical_ratios["signalised"])
    assert result.typical_ratios["unsignalised"] == pytest.approx(0.9)
    assert result.new_speed_mps == {"u0": pytest.approx(5.0, rel=1e-6)}  # the approaches keep theirs
    with pytest.raises(InputError, match="min_kind_edges"):
        free_flow_speed_limits(trips, edges, min_kind_edges=0)


def test_the_spread_of_the_drivers_speed_factors_is_read_from_the_quartiles(edges):
    """Drivers whose factors are normal (0.9, 0.2): the quartiles give back the 0.2, whatever the tails."""
    from scipy.stats import norm

    # 400 drivers at the factor quantiles of N(0.9, 0.2) on each of e1, e2 and e3
    factors = 0.9 + 0.2 * norm.ppf((np.arange(400) + 0.5) / 400)
    rows = [trip(f"d{e}-{i}", 23 * H, ["e0", e, "e4"], [10.0 * f]) for e in ("e1", "e2", "e3")
            for i, f in enumerate(factors)]
    result = free_flow_speed_limits(pd.DataFrame(rows), edges, min_kind_edges=3)
    table = result.speeds.set_index("edge_id")
    # each edge: IQR ÷ 1.349 ÷ median = 0.2 / 0.9 (relative to the median driver)
    assert table.loc["e1", "relative_spread"] == pytest.approx(0.2 / 0.9, rel=0.01)
    assert np.isnan(table.loc["e0", "relative_spread"])
    # times the speed factor (the 80th percentile's ratio, 0.9 + 0.2 × 0.84) it is SUMO's speedDev
    assert result.speed_factor == pytest.approx(0.9 + 0.2 * norm.ppf(0.8), rel=0.01)
    assert result.speed_dev == pytest.approx(result.speed_factor * 0.2 / 0.9, rel=0.01)
    # one in twenty slowed far down (a queue at the junction) moves it by 8 %, not by their 0.2
    slowed = [dict(r, exit_times_s=[r["exit_times_s"][0], r["exit_times_s"][0] + 100.0 / 2.0,
                                    r["exit_times_s"][0] + 100.0 / 2.0 + 10.0]) if i % 20 == 0 else r
              for i, r in enumerate(rows)]
    assert free_flow_speed_limits(pd.DataFrame(slowed), edges, min_kind_edges=3).typical_spread == \
        pytest.approx(0.2 / 0.9, rel=0.1)
    # too few covered edges: no measure
    assert np.isnan(free_flow_speed_limits(pd.DataFrame(rows), edges, min_kind_edges=4).speed_dev)
