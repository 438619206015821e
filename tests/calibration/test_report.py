"""The HTML report: one self-contained file holding every figure, the comparison and SPSA tables."""

from __future__ import annotations

import base64
import datetime as dt
import re
import warnings

import numpy as np
import pandas as pd
import pytest

from calibration import assignment, paths, zoning
from calibration.evaluation import edge_errors, evaluate_scenario, interval_label
from calibration.report import (
    access_wait_summary,
    access_wait_table,
    comparison_markdown,
    edge_error_summary,
    edge_error_table,
    markdown_table,
    plot_access_waits,
    plot_edge_errors,
    report_figures,
    result_markdown,
    spsa_parameter_table,
    write_report,
)
from calibration.simulation import SimulationResult
from calibration.spsa import Evaluation, spsa_minimize

INTERVALS = [(0.0, 7 * 3600.0), (7 * 3600.0, 10 * 3600.0), (10 * 3600.0, 15 * 3600.0),
             (15 * 3600.0, 24 * 3600.0)]


def _walk(network, rng, start, length):
    route = [start]
    while len(route) < length:
        nxt = sorted(e for e in network.successors.get(route[-1], ()) if e not in route)
        if not nxt:
            break
        route.append(nxt[rng.integers(len(nxt))])
    return route


@pytest.fixture(scope="module")
def demand_side(adlershof):
    """Probe trips from a few start edges, four zones by longitude, their path set and G."""
    rng = np.random.default_rng(3)
    edges = adlershof.edges
    edge_zone = pd.Series(pd.qcut(edges["lon"], 4, labels=False).to_numpy(), index=edges.index)
    starts = [e for e in edges.index if adlershof.successors.get(e)][:200:40]
    rows = []
    for i in range(300):
        route = _walk(adlershof, rng, starts[i % len(starts)], int(rng.integers(6, 14)))
        rows.append({"trip_id": f"t{i}", "date": dt.date(2024, 3, 4 + i % 2),
                     "depart_s": float(rng.uniform(6, 20) * 3600), "edges": route,
                     "origin_zone": int(edge_zone[route[0]]), "destination_zone": int(edge_zone[route[-1]])})
    trips = pd.DataFrame(rows)
    path_set = paths.build_path_set(trips, edges["length_m"], distance_threshold=0.3)
    with_paths = trips.assign(path_id=trips["trip_id"].map(path_set.trip_path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # OD pairs seen in one interval only: noted, not wrong
        systems = assignment.build_interval_systems(
            with_paths, path_set.paths, path_set.od_pairs, None, edges, penetration_rate=0.1,
            intervals=INTERVALS)
    polygons = zoning.zone_polygons(edges, edge_zone)
    return {"trips": trips, "path_set": path_set, "system": systems[1], "zones": polygons}


def _fit(seed: int, bias: float):
    """A scenario of 400 vehicles, 150 of them tagged, simulated ``bias`` times slower than observed."""
    rng = np.random.default_rng(seed)
    n, k = 400, 150
    ids = [f"v{i}" for i in range(n)]
    depart = np.sort(rng.uniform(0, 24 * 3600, n))
    length = rng.uniform(300, 3000, n)
    observed = length / rng.uniform(4, 12, n)
    simulated = observed * bias * rng.lognormal(0, 0.2, n)
    arrived = rng.uniform(size=n) > 0.03
    trips = pd.DataFrame({
        "vehicle_id": ids, "depart_s": depart, "arrival_s": np.where(arrived, depart + simulated, np.nan),
        "travel_time_s": np.where(arrived, simulated, np.nan), "route_length_m": length * 0.98,
        "time_loss_s": 0.0, "depart_delay_s": 0.0, "arrived": arrived,
    })
    sim = SimulationResult(trips=trips, summary={"loaded": n, "inserted": n, "teleports": 0.0})
    # each vehicle drives an edge of its own, as long as its observed route
    vehicles = pd.DataFrame({"vehicle_id": ids, "depart_s": depart, "edges": [[f"e{i}"] for i in range(n)]})
    tagged = rng.choice(n, k, replace=False)
    obs = pd.DataFrame({"vehicle_id": np.array(ids)[tagged], "depart_s": depart[tagged],
                        "observed_s": observed[tagged]})
    counts = pd.DataFrame({"edge_id": ["e0"], "begin_s": [28800.0], "end_s": [32400.0], "count": [10.0]})
    lengths = pd.Series(length, index=[f"e{i}" for i in range(n)])
    return evaluate_scenario(sim, obs, counts, vehicles, INTERVALS, edge_length_m=lengths)


@pytest.fixture(scope="module")
def fits():
    return {"Baseline 1": _fit(1, 0.7), "Baseline 2": _fit(2, 1.3), "Calibrated": _fit(3, 1.0)}


@pytest.fixture(scope="module")
def spsa_result():
    target = np.array([0.3, 0.7])

    def batch(points):
        return [Evaluation(loss=float(np.sum((p - target) ** 2)) * 1e4,
                           total_travel_time_s=3.6e5 * (1 + float(np.sum(p)))) for p in points]

    return spsa_minimize(batch, np.array([0.5, 0.5]), names=["meso_tauff", "speed_factor"],
                         max_iter=6, tol=0.0, seed=0)


def test_report_is_one_file_with_every_figure_and_the_tables(tmp_path, fits, spsa_result, demand_side,
                                                             adlershof):
    out = tmp_path / "report"
    path = write_report(out / "report.html", fits, spsa=spsa_result, config_yaml="seed: 0\ncity: twin\n",
                        zones=demand_side["zones"], network=adlershof, path_set=demand_side["path_set"],
                        trips=demand_side["trips"], system=demand_side["system"])
    assert path.exists() and [p.name for p in out.iterdir()] == ["report.html"]  # nothing else, no .part
    text = path.read_text()
    images = re.findall(r'<img [^>]*src="data:image/png;base64,([^"]+)"', text)
    # three scenarios' trip figures, MSE by interval, counted links, where the error sits, SPSA history,
    # zones, path clusters, G
    assert len(images) == len(re.findall("<img ", text)) == 10
    assert 'id="edge-errors"' in text
    assert all(base64.b64decode(data)[:8] == b"\x89PNG\r\n\x1a\n" for data in images)
    assert "src=\"http" not in text and "<link" not in text  # self-contained
    # the comparison table, in the paper's shape
    for header in ("Network flow", "Link and node capacity", "System throughput (trips)",
                   "MSE (travel time, s²)", "GEH &lt; 5 share"):
        assert header in text
    for name in fits:
        assert f"<td>{name}</td>" in text
    assert f"{fits['Calibrated'].throughput:.1%}" in text
    # SPSA parameters start → end with SUMO names and units, and the configuration
    assert "--meso-tauff" in text and "speedFactor" in text and "<td>s</td>" in text
    assert "calibrated" in text and "start" in text
    assert "Calibrated: the final iterate" in text  # the fixture's SPSA result was not verified
    # the SPSA history as a table, one row per iteration, with what the runs lost
    assert "<h3>Iterations</h3>" in text and "lowest throughput" in text and "runs stopped as gridlocked" in text
    assert "city: twin" in text
    # where the calibrated model's error sits: its worst edge first
    assert "<h2>Where the travel-time error sits</h2>" in text
    assert f"<td>{fits['Calibrated'].edges['edge_id'].iloc[0]}</td>" in text


def test_parameter_table_lists_the_measured_parameters_as_fixed(spsa_result):
    table = spsa_parameter_table(spsa_result, {"min_gap": 2.7}).set_index("parameter")
    assert list(table.index) == ["meso_tauff", "speed_factor", "min_gap"]
    assert table.loc["min_gap", "bounds"] == "fixed" and table.loc["min_gap", "calibrated"] == 2.7
    assert table.loc["min_gap", "SUMO"] == "minGap"


def test_report_sets_the_typical_weekday_beside_each_intervals_observed_mean(tmp_path, fits):
    from calibration.supply import IntervalTarget

    label = fits["Calibrated"].by_interval["label"].iloc[1]
    begin_s, end_s = fits["Calibrated"].by_interval[["begin_s", "end_s"]].iloc[1]
    typical = IntervalTarget(float(begin_s), float(end_s), mean_s=4321.0, quantiles_s=(4321.0,), n_trips=9, n_days=7)
    text = write_report(tmp_path / "r.html", fits, targets=(typical,)).read_text()
    assert "every probe day (s)" in text and "over the 7 probe days" in text
    row = re.search(rf"<td>{label}</td>(.*?)</tr>", text, re.S).group(1)
    assert "4,321" in row
    assert "every probe day" not in write_report(tmp_path / "plain.html", fits).read_text()


def test_report_sets_the_models_waits_to_get_on_beside_the_probes(tmp_path, fits):
    import dataclasses

    # the probes queued at a1 on 8 of 10 days (300 s), barely at a2; the calibrated model does not
    # queue at a1 and the floor does
    probes = pd.DataFrame({"edge_id": ["a1", "a2"], "interval": [3, 1], "begin_s": [15 * 3600.0, 7 * 3600.0],
                           "end_s": [24 * 3600.0, 10 * 3600.0], "probes": [400, 300], "days": [10, 10],
                           "mean_wait_s": [300.0, 5.0], "p90_wait_s": [600.0, 12.0], "days_over": [8, 0],
                           "probe_wait_h": [33.3, 0.4]})

    def model(wait_a1: float) -> pd.DataFrame:
        return pd.DataFrame({"edge_id": ["a1", "a2"], "interval": [3, 1], "vehicles": [4000, 3000],
                             "mean_wait_s": [wait_a1, 4.0], "p90_wait_s": [2 * wait_a1, 9.0],
                             "wait_h": [wait_a1 * 4000 / 3600, 3.3]})

    with_waits = {**fits, "Calibrated": dataclasses.replace(fits["Calibrated"], access_waits=model(20.0)),
                  "Floor": dataclasses.replace(fits["Calibrated"], access_waits=model(280.0))}
    table = access_wait_table(probes, with_waits).set_index("edge")
    assert table.loc["a1", "days over a minute"] == "8 of 10" and table.loc["a1", "interval"] == "15:00-24:00"
    assert table.loc["a1", "Calibrated: mean wait (s)"] == "20" and table.loc["a1", "Floor: mean wait (s)"] == "280"
    assert table.loc["a1", "calibrated model"] == "misses the queue" and table.loc["a2", "calibrated model"] == ""
    assert access_wait_summary(probes, with_waits) == (
        "The probes waited over a minute to get on on most days at 1 access edge-interval(s); the calibrated "
        "model forms 0 of those queues, misses a1 15:00-24:00 (probes 300 s, model 20 s).")
    fig = plot_access_waits(probes, with_waits)
    ax = fig.axes[0]
    widths = sorted(round(p.get_width()) for p in ax.patches)
    assert widths == [4, 4, 5, 20, 280, 300]  # probes, Calibrated, Floor at each edge
    gaps = pd.DataFrame({"edge_id": ["a1"], "interval": [3], "begin_s": [15 * 3600.0], "end_s": [24 * 3600.0],
                         "probe_mean_wait_s": [300.0], "mean_wait_s": [20.0], "sampling_se": [0.05],
                         "strength": [2.0], "moved": [40], "wait_s_0": [20.0], "wait_s_1": [90.0],
                         "wait_s_2": [240.0], "window_begin_s": [16 * 3600.0], "window_end_s": [19 * 3600.0]})
    text = write_report(tmp_path / "r.html", with_waits, access_waits=probes, access_correction=gaps).read_text()
    assert "<h2>Where cars waited to get on</h2>" in text and "misses the queue" in text
    assert 'id="access-waits"' in text
    row = re.search(r"<h3>Access correction</h3>.*?<td>a1</td>(.*?)</tr>", text, re.S).group(1)
    assert re.findall(r"<td>([^<]*)</td>", row) == ["15:00-24:00", "300", "20", "20", "90", "240", "16:00-19:00",
                                                     "5.0%", "2 × se", "+40"]
    assert "No gap: nothing moved." in write_report(tmp_path / "none.html", with_waits, access_waits=probes,
                                                    access_correction=gaps.iloc[:0]).read_text()
    # without the probes' table, or without a model's own waits, no section
    assert "Where cars waited" not in write_report(tmp_path / "plain.html", with_waits).read_text()
    assert "Where cars waited" not in write_report(tmp_path / "bare.html", fits, access_waits=probes).read_text()


def test_report_shows_where_the_calibrated_models_time_on_the_edges_is_off_the_probes(tmp_path, fits, adlershof):
    import dataclasses

    from calibration.report import edge_time_summary, edge_time_table, plot_edge_times

    slow, fine, quiet = (str(e) for e in adlershof.edges.index[:3])
    begin_s, end_s = INTERVALS[1]
    # the probes took 100 s on `slow` (noise 2 × 20 / √10 = 12.6 s), the model 40 s: off; `fine`
    # within a second; `quiet` in the warm-up interval, not shown
    probes = pd.DataFrame({"edge_id": [slow, fine, quiet], "interval": [1, 1, 0],
                           "begin_s": [begin_s, begin_s, INTERVALS[0][0]], "end_s": [end_s, end_s, INTERVALS[0][1]],
                           "traversals": [400, 300, 100], "days": 10, "mean_time_s": [100.0, 20.0, 50.0],
                           "daily_sd_time_s": [20.0, 2.0, 1.0]})
    model = pd.DataFrame({"edge_id": [slow, fine, quiet], "interval": [1, 1, 0],
                          "begin_s": probes["begin_s"], "end_s": probes["end_s"], "vehicles": [3600, 2000, 900],
                          "mean_time_s": [40.0, 20.5, 5.0]})
    with_times = {**fits, "Calibrated": dataclasses.replace(fits["Calibrated"], edge_times=model)}
    table = edge_time_table(probes, with_times)
    assert table["edge"].tolist() == [slow]
    assert table.loc[0, "probes' mean (s)"] == "100.0 ± 12.6" and table.loc[0, "model − probes (s)"] == "-60.0"
    assert table.loc[0, "vehicle-hours off"] == "-60.0"
    assert edge_time_summary(probes, with_times) == (
        f"1 edge-interval(s) of 2 differ from the probes by more than their day-to-day noise and 10 s: the "
        f"calibrated model is faster on 1 (60.0 vehicle-hours less), slower on 0 (0.0 more). Largest: {slow} "
        f"{interval_label(begin_s, end_s)} (100 s in the probes, 40 s in the model).")
    fig = plot_edge_times(probes, with_times, adlershof)
    # one map per main interval the probes cover, here one
    assert fig.axes[0].get_title() == f"{interval_label(begin_s, end_s)}: 1 edge off"
    assert len(fig.axes[0].collections) == 2  # the network, the edge off
    assert [t.get_text() for t in fig.axes[0].texts] == ["1"]  # numbered as in the table
    text = write_report(tmp_path / "r.html", with_times, network=adlershof, edge_times=probes).read_text()
    assert "<h2>Where the model's time goes, edge by edge</h2>" in text and 'id="edge-times"' in text
    assert f"<td>{slow}</td>" in text and f"<td>{fine}</td>" not in text
    # the model within the noise everywhere: the sentence says so, no table
    close = {**fits, "Calibrated": dataclasses.replace(fits["Calibrated"], edge_times=model.assign(
        mean_time_s=[95.0, 20.0, 50.0]))}
    assert edge_time_summary(probes, close).startswith("On every edge the probes cover")
    assert edge_time_table(probes, close).empty
    # without the probes' table, or without the model's own times, no section
    assert "edge by edge" not in write_report(tmp_path / "plain.html", with_times).read_text()
    assert "edge by edge" not in write_report(tmp_path / "bare.html", fits, edge_times=probes).read_text()


def test_report_names_the_verified_choice(tmp_path, fits, spsa_result):
    from calibration.spsa import final_candidates, with_verification

    candidates = final_candidates(spsa_result)
    losses = {name: [100.0 + i] for i, name in enumerate(candidates)}
    verified = with_verification(spsa_result, candidates, losses)
    text = write_report(tmp_path / "r.html", fits, spsa=verified).read_text()
    assert "Calibrated: the <b>final iterate</b>" in text and "final iterate 100 s²" in text
    table = spsa_parameter_table(verified).set_index("parameter")
    assert table.loc["speed_factor", "calibrated"] == pytest.approx(
        0.7 + 0.6 * float(verified.calibrated[1]))


def test_edge_error_map_draws_the_edges_whose_trips_carry_the_error(adlershof):
    drivable = [e for e in adlershof.edges.index if adlershof.successors.get(e)][:30]
    rng = np.random.default_rng(0)
    routes = pd.Series({f"t{i}": list(rng.choice(drivable, 4, replace=False)) for i in range(60)})
    slow = routes.index[:8]  # the trips through the first eight routes are 90 s late
    trips = pd.DataFrame({"vehicle_id": routes.index, "observed_s": 100.0,
                          "simulated_s": np.where(routes.index.isin(slow), 190.0, 100.0 + rng.normal(0, 5, 60))})
    table = edge_errors(trips, routes, counted_edges=drivable[:2])
    excess = table[table["excess_share"] > 0]
    fig = plot_edge_errors(table, adlershof, "Calibrated", top=5)
    ax = fig.axes[0]
    background, highlighted = ax.collections[0], ax.collections[1]
    assert len(background.get_paths()) == len(adlershof.edges)
    assert len(highlighted.get_paths()) == len(excess)
    assert np.allclose(highlighted.get_array(), excess["mean_error_s"])
    widths = np.asarray(highlighted.get_linewidths())
    assert widths[0] == pytest.approx(8.0) and widths.min() >= 1.0  # the largest excess widest
    assert [a.get_text() for a in ax.texts] == ["1", "2", "3", "4", "5"]
    assert len(ax.collections[2].get_offsets()) == 2  # the two counted edges ringed
    shown = edge_error_table(table, top=5)
    assert list(shown["edge"]) == list(excess["edge_id"][:5])
    assert shown["their mean error (s)"].iloc[0].startswith("+")
    first = excess.iloc[0]
    assert edge_error_summary(table, top=2)[0] == (
        f"trips through edge {first['edge_id']} ({'counted' if first['counted'] else 'not counted'}) carry "
        f"{first['error_share']:.0%} of the squared error on {first['trip_share']:.1%} of the trips, "
        f"mean error {first['mean_error_s']:+.0f} s")
    assert len(edge_error_summary(table, top=2)) == 2


def test_result_markdown_names_the_fit_and_where_its_error_sits(fits, tmp_path):
    text = result_markdown(fits, tmp_path / "report.html", tmp_path / "scenario.sumocfg")
    calibrated = fits["Calibrated"]
    assert text.startswith("## Calibration result\n") and comparison_markdown(fits) in text
    assert f"travel-time MSE {calibrated.mse_s2:,.0f} s²" in text
    worst = calibrated.edges.iloc[0]
    assert f"- **Where the error sits**: trips through edge {worst['edge_id']} (not counted)" in text
    assert f"`{tmp_path / 'report.html'}`" in text and f"sumo -c {tmp_path / 'scenario.sumocfg'}" in text
    assert "Floor" not in text  # no floor scenario in these fits


def test_figures_only_for_the_inputs_given(fits):
    figures = report_figures(fits)
    assert [f.key for f in figures] == ["trips-baseline-1", "trips-baseline-2", "trips-calibrated",
                                        "mse-by-interval", "count-profiles"]


def test_markdown_table(fits):
    text = comparison_markdown(fits)
    lines = text.splitlines()
    assert lines[0].startswith("| Scenario | Network flow | Link and node capacity | System throughput")
    assert lines[1].startswith("|---|")
    assert len(lines) == 2 + len(fits)
    assert markdown_table(pd.DataFrame({"a|b": ["x|y"]})) == "| a\\|b |\n|---|\n| x\\|y |"


def test_typical_day_floor_is_the_median_day_and_metrics_are_plain_json(fits):
    import json

    from calibration.baselines import typical_day_floor
    from calibration.evaluation import metrics_document

    per_day = {"d0": fits["Baseline 1"], "d1": fits["Baseline 2"], "d3": fits["Calibrated"]}
    ranked = sorted(per_day, key=lambda n: per_day[n].mse_s2)
    floor, mses = typical_day_floor(per_day)
    assert floor is per_day[ranked[1]]  # the middle of three
    assert list(mses) == ranked and mses[ranked[0]] <= mses[ranked[2]]
    two = {n: per_day[n] for n in ranked[:2]}
    assert typical_day_floor(two)[0] is per_day[ranked[0]]  # the lower middle of two

    document = metrics_document(fits, typical_day_floor_mse_by_day={"1": 10.0})
    text = json.dumps(document, allow_nan=False)  # NaN would not be JSON: it must have become null
    back = json.loads(text)
    assert set(back["scenarios"]) == set(fits)
    row = back["scenarios"]["Calibrated"]
    assert row["mse_s2"] == pytest.approx(fits["Calibrated"].mse_s2)
    assert len(row["by_interval"]) == len(fits["Calibrated"].by_interval)
    assert back["typical_day_floor_mse_by_day"] == {"1": 10.0}


def test_report_shows_the_screening_table_and_bar_chart(tmp_path, fits):
    from calibration.parameters import PARAMETER_SPACE
    from calibration.report import plot_screening, screening_table
    from calibration.screening import screen, screen_parameters

    names = ["meso_tls_penalty", "min_gap", "depart_speed"]
    x0 = np.array([PARAMETER_SPACE[n].to_unit(PARAMETER_SPACE[n].default) for n in names])
    shift = {0: 0.0, 1: 5.0, 2: -5.0}
    result = screen_parameters(
        lambda pts, reps: [1000 + 800 * u[0] + 2 * u[1] + shift[r] for u, r in zip(pts, reps, strict=True)],
        x0, names=names)
    table = screening_table(result).set_index("parameter")
    assert list(table.index) == names and list(table["kept"]) == ["yes (effect)", "no", "no"]
    assert table.loc["meso_tls_penalty", "SUMO"] == "--meso-tls-penalty"
    assert table.loc["meso_tls_penalty", "start"] == 0.0 and table.loc["meso_tls_penalty", "moved to"] == 0.5
    assert table.loc["meso_tls_penalty", "effect (s²)"] == pytest.approx(200.0)
    assert plot_screening(result).axes[0].get_xscale() == "log"
    # a parameter kept whatever its effect says why, in the table and as a hatched bar
    queued = screen(result.design, result.losses, keep_ratio=result.keep_ratio, keep=("min_gap",),
                    keep_reason="the probes show queues")
    assert screening_table(queued).set_index("parameter").loc["min_gap", "kept"] == "yes (the probes show queues)"
    ax = plot_screening(queued).axes[0]
    hatched = [bar for bar in ax.patches if bar.get_hatch()]
    assert len(hatched) == 1 and hatched[0].get_label() == "kept whatever its effect: the probes show queues"
    assert "kept whatever its effect: the probes show queues" in [t.get_text() for t in ax.get_legend().get_texts()]
    text = write_report(tmp_path / "r.html", fits, screening=result).read_text()
    assert "<h2>Parameter screening</h2>" in text and 'id="screening"' in text
    assert "SPSA calibrates: <b>meso_tls_penalty</b>" in text and "6 SUMO runs" in text


def test_the_interval_chart_keeps_its_legend_off_the_bars_and_the_artifact_table_leads_with_the_fit(fits):
    from calibration.evaluation import comparison_table
    from calibration.report import artifact_table, plot_mse_by_interval

    fig = plot_mse_by_interval(fits)
    # one legend for both panels, below them: none inside an axes, over bars or observed markers
    assert all(ax.get_legend() is None for ax in fig.axes)
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert "observed" in labels and len(labels) == len(fits) + 1
    table = artifact_table(comparison_table(fits))
    assert list(table.columns[:4]) == ["Scenario", "MSE (travel time, s²)", "RMSE (s)", "MAPE"]
    assert set(table.columns) == set(comparison_table(fits).columns)
