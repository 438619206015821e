"""Stage 10's figures and the one-file HTML report of a calibration run.

Figures are matplotlib ``Figure`` objects drawn with the Agg renderer (never pyplot, so
nothing here changes a notebook's backend or is shared between threads), with titles
and axis units; :func:`figure_png` turns one into PNG bytes. :func:`write_report`
writes a single self-contained HTML file — figures embedded as base64 PNG, the
comparison table, the SPSA parameter table start → end with units, and the run's
configuration — that can be mailed or archived as it is.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io as _bytes_io
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as PolygonPatch

from calibration import io
from calibration import parameters as param_space
from calibration.access_waits import compare_access_waits
from calibration.baselines import CALIBRATED as _CALIBRATED
from calibration.baselines import FLOOR as _FLOOR
from calibration.baselines import TYPICAL_DAY_FLOOR as _TYPICAL_DAY_FLOOR
from calibration.edge_times import compare_edge_times
from calibration.evaluation import ScenarioFit, comparison_table, interval_label
from calibration.plausibility import OFF_FACTOR, PenetrationCheck

if TYPE_CHECKING:  # for the signatures only
    import geopandas
    from matplotlib.typing import RcKeyType

    from calibration.assignment import IntervalSystem
    from calibration.network import Network
    from calibration.paths import PathSet
    from calibration.screening import ScreeningResult
    from calibration.spsa import SPSAResult
    from calibration.supply import IntervalTarget

__all__ = [
    "ReportFigure",
    "comparison_markdown",
    "figure_png",
    "format_comparison",
    "markdown_table",
    "edge_error_summary",
    "edge_error_table",
    "plot_assignment_matrix",
    "plot_edge_errors",
    "plot_mse_by_interval",
    "plot_path_clusters",
    "plot_screening",
    "plot_spsa_history",
    "plot_trip_comparison",
    "plot_zones",
    "report_figures",
    "result_markdown",
    "screening_table",
    "spsa_history_table",
    "spsa_parameter_table",
    "write_report",
]

_FONT: dict[RcKeyType, Any] = {
    "font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 9,
    "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 13}
_SCATTER_MAX = 3000  # above this many points a scatter becomes a hexbin
_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf"]


@dataclass(frozen=True)
class ReportFigure:
    """One figure of the report: a key (file-name-like), its caption and the PNG bytes."""

    key: str
    caption: str
    png: bytes


def figure_png(fig: Figure, *, dpi: int = 110) -> bytes:
    """Return the figure rendered as PNG bytes (Agg)."""
    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    buffer = _bytes_io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def _figure(width: float, height: float, **kwargs: Any) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained", **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _styled(draw: Callable[..., Figure]) -> Callable[..., Figure]:
    """Draw with the report's readable font sizes, whatever the caller's rcParams."""
    import functools

    import matplotlib

    @functools.wraps(draw)
    def wrapper(*args: Any, **kwargs: Any) -> Figure:
        with matplotlib.rc_context(_FONT):
            return draw(*args, **kwargs)

    return wrapper


# --- per-scenario trips ---------------------------------------------------------------------

def _one_to_one(ax: Any, x: np.ndarray, y: np.ndarray, *, xlabel: str, title: str) -> None:
    """Scatter (or hexbin when dense) of simulated against observed, with the 1:1 line."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size == 0:
        ax.text(0.5, 0.5, "no completed tagged trip", ha="center", va="center", transform=ax.transAxes)
    elif x.size > _SCATTER_MAX:
        hb = ax.hexbin(x, y, gridsize=40, mincnt=1, bins="log", cmap="viridis")
        ax.figure.colorbar(hb, ax=ax, label="trips")
    else:
        ax.scatter(x, y, s=10, alpha=0.5, color=_COLORS[0], edgecolor="none")
    top = float(np.nanmax(np.concatenate([x, y]))) * 1.05 if x.size else 1.0
    ax.plot([0, top], [0, top], color="black", linewidth=1, linestyle="--", label="1:1")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"observed {xlabel}")
    ax.set_ylabel(f"simulated {xlabel}")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")


@_styled
def plot_trip_comparison(fit: ScenarioFit, name: str) -> Figure:
    """Return simulated vs observed trip distance, travel time and speed of the tagged trips.

    Four panels: route length (km), travel time (min), average speed (km/h) of each
    completed tagged probe trip against its observation (1:1 line), and the route-length
    distribution of all simulated full-scale trips against the observed probe trips —
    where uniform up-sampling's excess of long trips shows.
    """
    trips = fit.trips[fit.trips["arrived"]]
    fig = _figure(18, 4.8)
    axes = fig.subplots(1, 4)
    _one_to_one(axes[0], trips["observed_length_m"].to_numpy(float) / 1000,
                trips["simulated_length_m"].to_numpy(float) / 1000, xlabel="route length (km)",
                title="Trip distance")
    _one_to_one(axes[1], trips["observed_s"].to_numpy(float) / 60, trips["simulated_s"].to_numpy(float) / 60,
                xlabel="travel time (min)", title=f"Trip travel time (MSE {fit.mse_s2:,.0f} s²)")
    _one_to_one(axes[2], trips["observed_speed_mps"].to_numpy(float) * 3.6,
                trips["simulated_speed_mps"].to_numpy(float) * 3.6, xlabel="speed (km/h)",
                title="Trip travel speed")
    ax = axes[3]
    simulated = fit.trip_length_m[np.isfinite(fit.trip_length_m)] / 1000
    observed = fit.trips["observed_length_m"].dropna().to_numpy(float) / 1000
    upper = max(np.percentile(simulated, 99.5) if simulated.size else 1.0,
                np.percentile(observed, 99.5) if observed.size else 1.0)
    bins = np.linspace(0, upper, 40)
    if simulated.size:
        ax.hist(simulated, bins=bins, density=True, alpha=0.5, color=_COLORS[1],
                label=f"simulated, all trips (n = {simulated.size:,})")
    if observed.size:
        ax.hist(observed, bins=bins, density=True, histtype="step", linewidth=2, color="black",
                label=f"observed probes (n = {observed.size:,})")
    ax.set_xlabel("route length (km)")
    ax.set_ylabel("density (1/km)")
    ax.set_title("Trip length distribution")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.suptitle(f"{name}: {fit.n_compared:,} completed tagged trips of {fit.n_tagged:,}; "
                 f"throughput {fit.throughput:.1%} of {fit.n_trips:,} trips")
    return fig


# --- across scenarios -----------------------------------------------------------------------

@_styled
def plot_mse_by_interval(fits: Mapping[str, ScenarioFit]) -> Figure:
    """Return the travel-time MSE and mean travel times by main time-of-day interval, per scenario."""
    fig = _figure(14, 4.8)
    ax_mse, ax_mean = fig.subplots(1, 2)
    names = list(fits)
    first = next(iter(fits.values())).by_interval if fits else pd.DataFrame()
    main = first[first["main"]] if len(first) else first
    labels = main["label"].tolist() if len(main) else []
    x = np.arange(len(labels))
    width = 0.8 / max(len(names), 1)
    for j, name in enumerate(names):
        rows = fits[name].by_interval.set_index("label").reindex(labels)
        offset = (j - (len(names) - 1) / 2) * width
        ax_mse.bar(x + offset, rows["mse_s2"], width, color=_COLORS[j % len(_COLORS)])
        ax_mean.bar(x + offset, rows["mean_simulated_s"] / 60, width, label=f"{name} (simulated)",
                    color=_COLORS[j % len(_COLORS)])
    if len(main):
        ax_mean.scatter(x, main["mean_observed_s"] / 60, marker="D", s=50, color="black", zorder=3,
                        label="observed")
    for ax, ylabel, title in [(ax_mse, "travel-time MSE (s²)", "Travel-time MSE by time of day"),
                              (ax_mean, "mean travel time (min)", "Mean trip travel time by time of day")]:
        ax.set_xticks(x, labels)
        ax.set_xlabel("time-of-day interval")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    # One legend for both panels, below them: inside, it covered bars and the observed markers.
    if names:
        fig.legend(*ax_mean.get_legend_handles_labels(), loc="outside lower center", ncol=min(len(names) + 1, 6))
    return fig


@_styled
def plot_count_profiles(fits: Mapping[str, ScenarioFit], *, max_links: int = 12) -> Figure:
    """Return each counted link's vehicles per hour: the counts against every scenario's simulation.

    One panel per counted link (the busiest ``max_links``), hours on x; the title gives the
    share of its windows with GEH < 5 in the first scenario that has it, Calibrated if present.
    """
    tables = [fit.counts.assign(scenario=name) for name, fit in fits.items() if len(fit.counts)]
    table = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
    observed = (table.drop_duplicates(["edge_id", "begin_s"]) if len(table) else table)
    links = (observed.groupby("edge_id")["observed"].sum().sort_values(ascending=False).index[:max_links].tolist()
             if len(observed) else [])
    n_cols = min(4, max(len(links), 1))
    n_rows = max(1, -(-len(links) // n_cols))
    fig = _figure(4.2 * n_cols, 3.0 * n_rows + 0.6)
    axes = fig.subplots(n_rows, n_cols, squeeze=False).ravel()
    headline = "Calibrated" if "Calibrated" in fits else next(iter(fits), None)
    for ax, edge_id in zip(axes, links, strict=False):
        mine = table[table["edge_id"] == edge_id]
        obs = mine.drop_duplicates("begin_s").sort_values("begin_s")
        hours = (obs["begin_s"] + obs["end_s"]) / 2 / 3600
        ax.plot(hours, obs["observed_vph"], "o-", color="black", markersize=3, linewidth=1.5, label="counted")
        for j, name in enumerate(fits):
            rows = mine[mine["scenario"] == name].sort_values("begin_s")
            if len(rows):
                ax.plot((rows["begin_s"] + rows["end_s"]) / 2 / 3600, rows["simulated_vph"],
                        color=_COLORS[j % len(_COLORS)], linewidth=1.2, label=name)
        geh = mine.loc[mine["scenario"] == headline, "geh"].dropna()
        share = f", GEH < 5 {np.mean(geh < 5):.0%}" if len(geh) else ""
        ax.set_title(f"{edge_id}{share}", fontsize=9)
        ax.set_xlim(0, 24)
        ax.set_xticks(range(0, 25, 6))
        ax.grid(alpha=0.3)
    for ax in axes[len(links):]:
        ax.set_visible(False)
    for ax in axes[::n_cols]:
        ax.set_ylabel("veh/h")
    if links:
        axes[0].legend(fontsize=7)
        fig.suptitle("Counted links: vehicles per hour, counted and simulated (hour of day on x)")
    else:
        axes[0].text(0.5, 0.5, "no counted link", ha="center", va="center", transform=axes[0].transAxes)
    return fig


# --- SPSA -----------------------------------------------------------------------------------

def _range_label(name: str) -> str:
    """Return a parameter's name with the physical range its normalised trace spans: ``meso_tauff (0.8-2.5 s)``."""
    spec = param_space.PARAMETER_SPACE.get(name)
    if spec is None or spec.categorical:
        return name
    return f"{name} ({spec.lower:g}-{spec.upper:g}{' ' + spec.unit if spec.unit else ''})"


@_styled
def plot_spsa_history(result: SPSAResult) -> Figure:
    """Return SPSA's history: L(θ ± c_k Δ_k), total travel time, and θ in normalised units.

    ``result`` is a ``calibration.spsa.SPSAResult``; the last point of the parameter
    traces is the final iterate (never simulated itself). When the final candidates were
    re-simulated, the chosen point (``result.calibrated``) is drawn as diamonds after it.
    """
    frame = result.history_frame()
    fig = _figure(16, 4.6)
    ax_loss, ax_tt, ax_theta = fig.subplots(1, 3)
    k = frame["k"].to_numpy()
    ax_loss.plot(k, frame["loss_plus"], marker="^", label="L(θ + c Δ)", color=_COLORS[3])
    ax_loss.plot(k, frame["loss_minus"], marker="v", label="L(θ − c Δ)", color=_COLORS[0])
    ax_loss.plot(k, frame["loss"], color="black", linewidth=2, label="mean")
    ax_loss.set_ylabel("travel-time loss L (s², log scale)")
    ax_loss.set_yscale("log")  # a gridlocked perturbation is orders of magnitude up
    ax_loss.set_title("SPSA loss")
    if frame["total_travel_time_s"].notna().any():
        ax_tt.plot(k, frame["total_travel_time_s"] / 3600, marker="o", color=_COLORS[2])
    ax_tt.set_ylabel("total travel time (veh·h)")
    ax_tt.set_title("Total travel time (stopping rule)")
    theta = np.vstack([np.asarray(rec.theta) for rec in result.history] + [np.asarray(result.x)])
    steps = np.arange(len(theta))
    for j, name in enumerate(result.names):
        ax_theta.plot(steps, theta[:, j], marker=".", label=_range_label(name), color=_COLORS[j % len(_COLORS)])
    if result.x_chosen is not None:
        chosen = np.asarray(result.calibrated, dtype=float)
        for j in range(len(result.names)):
            ax_theta.scatter([steps[-1] + 1], [chosen[j]], marker="D", s=40, color=_COLORS[j % len(_COLORS)],
                             edgecolors="black", zorder=3, label=f"calibrated: {result.chosen}" if j == 0 else None)
    ax_theta.set_ylim(-0.05, 1.05)
    ax_theta.set_ylabel("θ, normalised to its bounds (0-1)")
    ax_theta.set_title("Parameter traces")
    ax_theta.legend(ncol=2)
    for ax in (ax_loss, ax_tt, ax_theta):
        ax.set_xlabel("iteration k")
        ax.grid(alpha=0.3)
    ax_loss.legend()
    fig.suptitle(f"SPSA: {result.nit} iterations, {result.nfev} SUMO runs — {result.message}")
    return fig


def spsa_history_table(result: SPSAResult) -> pd.DataFrame:
    """Return one row per SPSA iteration: both losses, the step, and what the runs lost."""
    from calibration.supply import history_table

    frame = history_table(result)
    columns = {"k": "k", "loss_plus": "L(θ+cΔ) (s²)", "loss_minus": "L(θ−cΔ) (s²)", "step_max": "largest step",
               "total_travel_time_s": "total travel time (s)", "throughput_min": "lowest throughput",
               "teleports_max": "most teleports", "gridlocked_sum": "runs stopped as gridlocked"}
    return frame[[c for c in columns if c in frame.columns]].rename(columns=columns)


def _verification_html(result: SPSAResult) -> str:
    """Return the sentence saying which final candidate became the calibrated point, and why."""
    if not result.verification:
        return "<p>Calibrated: the final iterate (no re-simulation of the candidates).</p>"
    scores = ", ".join(f"{html.escape(name)} {loss:,.0f} s²" for name, loss in result.verification.items())
    return (f"<p>Calibrated: the <b>{html.escape(result.chosen)}</b>, the lowest mean loss of the final "
            f"candidates re-simulated on fresh seeds ({scores}).</p>")


def spsa_parameter_table(result: SPSAResult, fixed: Mapping[str, Any] | None = None) -> pd.DataFrame:
    """Return one row per calibrated parameter: SUMO name, unit, bounds, start, best iterate, calibrated value."""
    names = list(result.names)
    start = param_space.from_unit(np.asarray(result.history[0].theta), names) if result.history else {}
    final = param_space.from_unit(np.asarray(result.calibrated), names)
    best = param_space.from_unit(np.asarray(result.x_best), names)
    rows = []
    for name in names:
        spec = param_space.PARAMETER_SPACE[name]
        rows.append({
            "parameter": name, "SUMO": spec.sumo, "unit": spec.unit or "–",
            "bounds": (f"{list(spec.choices)}" if spec.categorical else f"[{spec.lower:g}, {spec.upper:g}]"),
            "SUMO default": spec.default, "start": start.get(name), "best iterate": best[name],
            "calibrated": final[name], "description": spec.description,
        })
    for name, value in (fixed or {}).items():
        spec = param_space.PARAMETER_SPACE[name]
        rows.append({"parameter": name, "SUMO": spec.sumo, "unit": spec.unit or "–", "bounds": "fixed",
                     "SUMO default": spec.default, "start": value, "best iterate": value,
                     "calibrated": value, "description": spec.description})
    return pd.DataFrame(rows)


# --- parameter screening --------------------------------------------------------------------

def screening_table(result: ScreeningResult) -> pd.DataFrame:
    """Return one row per screened parameter, largest effect first: where it moved, its effect, kept or not."""
    frame = result.report()
    design = result.design
    start = param_space.from_unit(design.points[0], result.names)
    moved_to = {}
    if design.method == "oat":
        moved_to = {result.names[m.index]: param_space.PARAMETER_SPACE[result.names[m.index]].from_unit(
            design.points[m.end, m.index]) for m in design.moves}
    rows = []
    for row in frame.itertuples(index=False):
        spec = param_space.PARAMETER_SPACE[row.parameter]
        rows.append({
            "parameter": row.parameter, "SUMO": spec.sumo, "unit": spec.unit or "–",
            "start": start[row.parameter],
            "moved to": moved_to.get(row.parameter, "grid") if design.method == "oat" else
            f"±{design.step:.2f} of range",
            "effect (s²)": row.effect_s2, "|effect| (s²)": row.abs_effect_s2,
            **({"σ (s²)": row.sigma_s2} if design.method == "morris" else {}),
            "effect ÷ threshold": row.effect_to_threshold,
            "kept": f"yes ({row.kept_because})" if row.kept else "no",
        })
    return pd.DataFrame(rows)


@_styled
def plot_screening(result: ScreeningResult) -> Figure:
    """Return the screening's bar chart: each parameter's effect on the loss against the keep threshold."""
    frame = result.report().iloc[::-1]  # largest at the top
    fig = _figure(10, 0.32 * len(frame) + 1.8)
    ax = fig.subplots()
    # log scale: a move that gridlocks is orders of magnitude above the rest; zero sits at the left edge
    positive = frame["abs_effect_s2"][frame["abs_effect_s2"] > 0]
    floor = 0.3 * min(positive.min() if len(positive) else 1.0, result.threshold_s2 or 1.0)
    values = np.maximum(np.nan_to_num(frame["abs_effect_s2"].to_numpy(), nan=0.0), floor)
    colors = [_COLORS[0] if kept else "#bbbbbb" for kept in frame["kept"]]
    bars = ax.barh(frame["parameter"], values, color=colors, left=0)
    regardless = [bar for bar, why in zip(bars, frame["kept_because"], strict=True)
                  if why == result.regardless_label]
    for bar in regardless:
        bar.set_hatch("//")
    if regardless:
        regardless[0].set_label(f"kept whatever its effect: {result.kept_reason}")
    if result.threshold_s2 > 0:
        ax.axvline(result.threshold_s2, color=_COLORS[3], linestyle="--",
                   label=f"threshold {result.threshold_s2:,.0f} s² ({result.keep_ratio:g} × √2 × seed noise)")
    if result.threshold_s2 > 0 or regardless:
        ax.legend(loc="lower right")
    ax.set_xscale("log")
    ax.set_xlim(left=floor)
    label = "|ΔL|" if result.method == "oat" else "μ* = mean |ΔL|"
    ax.set_xlabel(f"effect on the loss, {label} (s², log scale); blue: kept for SPSA")
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(f"Parameter screening ({result.method}, {result.nfev} SUMO runs): "
                 f"{len(result.kept)} of {len(result.names)} kept")
    return fig


# --- demand-side maps -----------------------------------------------------------------------

def _edge_lines(network: Network, edge_ids: Sequence[str] | None = None) -> list[np.ndarray]:
    shapes = network.edges["shape_lonlat"]
    if edge_ids is not None:
        shapes = shapes.reindex(list(edge_ids)).dropna()
    return [np.asarray(s, dtype=float) for s in shapes if len(s) >= 2]


def _geo_aspect(ax: Any, network: Network) -> None:
    lat0 = float(np.nanmean(network.edges["lat"]))
    ax.set_aspect(1.0 / np.cos(np.deg2rad(lat0)))
    ax.set_xlabel("longitude (°)")
    ax.set_ylabel("latitude (°)")


@_styled
def plot_zones(polygons: geopandas.GeoDataFrame, network: Network) -> Figure:
    """Return a map of the zones (polygons, EPSG:4326) over the network's edges."""
    fig = _figure(9, 8)
    ax = fig.subplots()
    patches, colors = [], []
    for i, (zone, geometry) in enumerate(zip(polygons["zone_id"], polygons.geometry, strict=True)):
        parts = getattr(geometry, "geoms", [geometry])
        for part in parts:
            patches.append(PolygonPatch(np.asarray(part.exterior.coords), closed=True))
            colors.append(_COLORS[i % len(_COLORS)])
        point = geometry.representative_point()
        ax.annotate(str(zone), (point.x, point.y), ha="center", va="center", fontsize=10,
                    fontweight="bold", zorder=4)
    ax.add_collection(PatchCollection(patches, facecolor=colors, edgecolor="white", alpha=0.35,
                                      linewidth=1.5, zorder=1))
    ax.add_collection(LineCollection(_edge_lines(network), colors="#444444", linewidths=0.6, zorder=2))
    ax.autoscale_view()
    _geo_aspect(ax, network)
    ax.set_title(f"Zones (TAZ): {len(polygons)} Gaussian-mixture zones over {len(network.edges):,} edges")
    return fig


@_styled
def plot_edge_errors(edges: pd.DataFrame, network: Network, name: str, *, top: int = 10) -> Figure:
    """Return a map of where the travel-time error sits: the edges whose trips carry most of it.

    ``edges`` is a fit's :func:`calibration.evaluation.edge_errors` table. Edges whose
    trips carry more of the squared error than of the trips are drawn, line width by
    that excess and colour by the trips' mean error (blue: the model too fast there,
    red: too slow); the ``top`` largest are numbered as in the report's table, and
    counted edges are ringed.
    """
    fig = _figure(10, 9)
    ax = fig.subplots()
    ax.add_collection(LineCollection(_edge_lines(network), colors="#cccccc", linewidths=0.5, zorder=1))
    shown = _over_represented(edges)
    shown = shown[shown["edge_id"].isin(network.edges.index)]
    if len(shown):
        shapes = network.edges["shape_lonlat"].reindex(shown["edge_id"])
        lines = [np.asarray(s, dtype=float) for s in shapes]
        limit = max(float(np.nanmax(np.abs(shown["mean_error_s"]))), 1.0)
        widths = 1.0 + 7.0 * shown["excess_share"].to_numpy(float) / float(shown["excess_share"].max())
        collection = LineCollection(lines, array=shown["mean_error_s"].to_numpy(float), cmap="RdBu_r",
                                    norm=Normalize(-limit, limit), linewidths=widths, zorder=3)
        ax.add_collection(collection)
        fig.colorbar(collection, ax=ax, shrink=0.7,
                     label="mean error of the trips that drove it, simulated − observed (s)")
        for rank, line in enumerate(lines[:top], start=1):
            middle = line[len(line) // 2] if len(line) > 2 else line.mean(axis=0)
            ax.annotate(str(rank), middle, ha="center", va="center", fontsize=9, fontweight="bold", zorder=5,
                        bbox={"boxstyle": "circle,pad=0.2", "facecolor": "white", "edgecolor": "#333333"})
    counted = edges.loc[edges["counted"].astype(bool), "edge_id"]
    counted_lines = _edge_lines(network, counted)
    if counted_lines:
        middles = np.array([line[len(line) // 2] for line in counted_lines])
        ax.scatter(middles[:, 0], middles[:, 1], s=120, facecolors="none", edgecolors="black", linewidths=1.5,
                   zorder=4, label="counted link")
        ax.legend(loc="lower right")
    ax.autoscale_view()
    _geo_aspect(ax, network)
    ax.set_title(f"{name}: where the travel-time error sits\n"
                 "edges whose trips carry more of the squared error than of the trips (width: how much more)")
    return fig


def edge_error_table(edges: pd.DataFrame, *, top: int = 10) -> pd.DataFrame:
    """Return the ``top`` edges of a fit's edge-error table, formatted for the report."""
    shown = _over_represented(edges).head(top)
    return pd.DataFrame({
        "#": np.arange(1, len(shown) + 1),
        "edge": shown["edge_id"].to_numpy(),
        "counted": np.where(shown["counted"].astype(bool), "yes", "no"),
        "trips through it": [f"{n:,} ({s:.1%})" for n, s in zip(shown["n_trips"], shown["trip_share"], strict=True)],
        "their share of the squared error": [f"{v:.1%}" for v in shown["error_share"]],
        "their MSE (s²)": [f"{v:,.0f}" for v in shown["mse_s2"]],
        "their mean error (s)": [f"{v:+,.0f}" for v in shown["mean_error_s"]],
    })


def edge_error_summary(edges: pd.DataFrame, *, top: int = 3) -> list[str]:
    """Return one sentence per edge of the ``top`` whose trips carry most of the error (for logs and artifacts)."""
    return [f"trips through edge {row.edge_id} ({'counted' if row.counted else 'not counted'}) carry "
            f"{row.error_share:.0%} of the squared error on {row.trip_share:.1%} of the trips, mean error "
            f"{row.mean_error_s:+.0f} s"
            for row in _over_represented(edges).head(top).itertuples(index=False)]


def _access_compared(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit]) -> pd.DataFrame:
    """Return the probes' waits to get on beside those of the fits that carry theirs."""
    return compare_access_waits(probes, {n: fit.access_waits for n, fit in fits.items() if len(fit.access_waits)})


def _access_shown(fits: Mapping[str, ScenarioFit]) -> list[str]:
    """Return the scenarios the access-wait table and figure show: the calibrated model and the floors."""
    return [n for n in (_CALIBRATED, _FLOOR, _TYPICAL_DAY_FLOOR) if n in fits and len(fits[n].access_waits)]


def access_wait_table(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit], *, top: int = 10) -> pd.DataFrame:
    """Return the ``top`` access edges and intervals by the probes' waiting hours, each model's wait beside."""
    compared = _access_compared(probes, fits)
    shown = _access_shown(fits)
    head = probes.head(top)
    table = pd.DataFrame({
        "#": np.arange(1, len(head) + 1),
        "edge": head["edge_id"].to_numpy(),
        "interval": [interval_label(b, e) for b, e in zip(head["begin_s"], head["end_s"], strict=True)],
        "probes": head["probes"].to_numpy(),
        "days over a minute": [f"{o} of {d}" for o, d in zip(head["days_over"], head["days"], strict=True)],
        "probes' mean wait (s)": [f"{v:,.0f}" for v in head["mean_wait_s"]],
        "probes' p90 (s)": [f"{v:,.0f}" for v in head["p90_wait_s"]],
    })
    for name in shown:
        rows = compared[compared["scenario"] == name].head(top)
        table[f"{name}: mean wait (s)"] = [f"{v:,.0f}" if np.isfinite(v) else "–" for v in rows["mean_wait_s"]]
        table[f"{name}: p90 (s)"] = [f"{v:,.0f}" if np.isfinite(v) else "–" for v in rows["p90_wait_s"]]
    if _CALIBRATED in shown:
        rows = compared[compared["scenario"] == _CALIBRATED].head(top)
        table["calibrated model"] = [
            "misses the queue" if p and not m else "queues, probes mostly not" if m and not p else
            "queues too" if p else "" for p, m in zip(rows["probes_queued"], rows["model_queued"], strict=True)]
    return table


def access_wait_summary(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit]) -> str:
    """Return one sentence on the queues to get on the probes saw on most days and the calibrated model misses."""
    if _CALIBRATED not in fits or not len(fits[_CALIBRATED].access_waits):
        return ""
    compared = _access_compared(probes, fits)
    calibrated = compared[compared["scenario"] == _CALIBRATED]
    queued = calibrated[calibrated["probes_queued"]]
    missed = queued[~queued["model_queued"]]
    if not len(queued):
        return "On no access edge did the probes wait over a minute to get on on most days."
    text = (f"The probes waited over a minute to get on on most days at {len(queued)} access edge-interval(s); "
            f"the calibrated model forms {len(queued) - len(missed)} of those queues")
    if len(missed):
        text += ", misses " + "; ".join(
            f"{r.edge_id} {interval_label(r.begin_s, r.end_s)} (probes {r.probe_mean_wait_s:.0f} s, model "
            f"{r.mean_wait_s:.0f} s)" for r in missed.head(3).itertuples())
    return text + "."


def access_correction_table(gaps: pd.DataFrame) -> pd.DataFrame:
    """Return the access correction's gaps (`calibration.access_demand.AccessCorrection.gaps`) for the report."""
    waits = [c for c in gaps.columns if c.startswith("wait_s_")]
    windows = gaps[["window_begin_s", "window_end_s"] if "window_begin_s" in gaps.columns else ["begin_s", "end_s"]]
    return pd.DataFrame({
        "edge": gaps["edge_id"].to_numpy(),
        "interval": [interval_label(b, e) for b, e in zip(gaps["begin_s"], gaps["end_s"], strict=True)],
        "probes' mean wait (s)": [f"{v:,.0f}" for v in gaps["probe_mean_wait_s"]],
        "model before (s)": [f"{v:,.0f}" for v in gaps["mean_wait_s"]],
        **{f"{c.removeprefix('wait_s_')} × se (s)": [f"{v:,.0f}" for v in gaps[c]] for c in waits},
        "hours moved": [interval_label(b, e) for b, e in windows.itertuples(index=False)],
        "sampling error": [f"{v:.1%}" for v in gaps["sampling_se"]],
        "kept": [f"{v:g} × se" for v in gaps["strength"]],
        "departures moved": [f"{v:+,d}" for v in gaps["moved"]],
    })


@_styled
def plot_access_waits(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit], *, top: int = 10) -> Figure:
    """Return the probes' mean wait to get on (p90 as a whisker) beside each model's, for the ``top`` access edges."""
    compared = _access_compared(probes, fits)
    shown = _access_shown(fits)
    head = probes.head(top)
    labels = [f"{r.edge_id}\n{interval_label(r.begin_s, r.end_s)} ({r.days_over} of {r.days} days > 1 min)"
              for r in head.itertuples()]
    fig = _figure(11, 1.0 + 0.55 * max(len(head), 1) * (1 + len(shown)) / 2)
    ax = fig.subplots()
    y = np.arange(len(head))[::-1].astype(float)
    height = 0.8 / (1 + len(shown))
    series = [("probes, every day", head["mean_wait_s"].to_numpy(float), head["p90_wait_s"].to_numpy(float))]
    for name in shown:
        rows = compared[compared["scenario"] == name].head(top)
        series.append((name, rows["mean_wait_s"].to_numpy(float), rows["p90_wait_s"].to_numpy(float)))
    for j, (name, mean, p90) in enumerate(series):
        offset = ((len(series) - 1) / 2 - j) * height
        color = "#333333" if j == 0 else _COLORS[(j - 1) % len(_COLORS)]
        ax.barh(y + offset, np.nan_to_num(mean), height, color=color, label=f"{name}: mean (whisker: p90)")
        ax.errorbar(np.nan_to_num(p90), y + offset, fmt="|", color=color, markersize=8, linestyle="none")
    ax.axvline(60.0, color="#999999", linestyle="--", linewidth=1, label="a minute")
    ax.set_yticks(y, labels)
    ax.set_xlabel("wait to get on: first edge's time beyond its time at the limit (s)")
    ax.set_title("Where cars waited to get on: the probes (every probe day) and the model (its one weekday)")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower right")
    return fig


def _edge_times_compared(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit]) -> pd.DataFrame:
    """Return the probes' edge times beside the calibrated model's, main intervals only, largest vehicle-hours first."""
    if _CALIBRATED not in fits or not len(fits[_CALIBRATED].edge_times):
        return pd.DataFrame()
    compared = compare_edge_times(probes, {_CALIBRATED: fits[_CALIBRATED].edge_times})
    last = len(fits[_CALIBRATED].by_interval) - 1  # the first interval is warm-up, the last cool-down
    return compared[(compared["interval"] > 0) & (compared["interval"] < last)].reset_index(drop=True)


def edge_time_table(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit], *, top: int = 10) -> pd.DataFrame:
    """Return the ``top`` edges and intervals where the calibrated model's time is furthest off the probes'."""
    compared = _edge_times_compared(probes, fits)
    head = compared[compared["off"]].head(top) if len(compared) else compared
    if not len(head):
        return pd.DataFrame()
    return pd.DataFrame({
        "#": np.arange(1, len(head) + 1),
        "edge": head["edge_id"].to_numpy(),
        "interval": [interval_label(b, e) for b, e in zip(head["begin_s"], head["end_s"], strict=True)],
        "probe traversals (days)": [f"{n:,} ({d})" for n, d in zip(head["traversals"], head["days"], strict=True)],
        "probes' mean (s)": [f"{v:,.1f} ± {n:,.1f}" for v, n in zip(head["probe_mean_time_s"], head["noise_s"],
                                                                    strict=True)],
        "model's mean (s)": [f"{v:,.1f}" if np.isfinite(v) else "–" for v in head["mean_time_s"]],
        "model − probes (s)": [f"{v:+,.1f}" for v in head["difference_s"]],
        "model vehicles": [f"{v:,}" for v in head["vehicles"]],
        "vehicle-hours off": [f"{v:+,.1f}" for v in head["difference_h"]],
    })


def edge_time_summary(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit], *, top: int = 3) -> str:
    """Return one sentence on where the calibrated model's time on the edges is furthest off the probes'."""
    compared = _edge_times_compared(probes, fits)
    if not len(compared):
        return ""
    off = compared[compared["off"]]
    if not len(off):
        return ("On every edge the probes cover, the calibrated model's mean time is within the probes' "
                "day-to-day noise (and 10 s) of theirs in every main interval.")
    faster, slower = off[off["difference_s"] < 0], off[off["difference_s"] > 0]
    text = (f"{len(off)} edge-interval(s) of {len(compared)} differ from the probes by more than their day-to-day "
            f"noise and 10 s: the calibrated model is faster on {len(faster)} "
            f"({-faster['difference_h'].sum():,.1f} vehicle-hours less), slower on {len(slower)} "
            f"({slower['difference_h'].sum():,.1f} more). Largest: ")
    return text + "; ".join(
        f"{r.edge_id} {interval_label(r.begin_s, r.end_s)} ({r.probe_mean_time_s:.0f} s in the probes, "
        f"{r.mean_time_s:.0f} s in the model)" for r in off.head(top).itertuples()) + "."


@_styled
def plot_edge_times(probes: pd.DataFrame, fits: Mapping[str, ScenarioFit], network: Network, *,
                    top: int = 10) -> Figure:
    """Return one map per main interval of where the calibrated model is slower (red) or faster (blue) than the probes.

    Edges whose difference passes the probes' noise and 10 s are drawn, colour by the
    difference a vehicle and width by the vehicle-hours it makes, the ``top`` numbered as
    in the report's table; the others grey.
    """
    compared = _edge_times_compared(probes, fits)
    intervals = (compared[["interval", "begin_s", "end_s"]].drop_duplicates().sort_values("interval")
                 if len(compared) else pd.DataFrame(columns=["interval", "begin_s", "end_s"]))
    n = max(len(intervals), 1)
    columns = 2 if n > 1 else 1
    rows = int(np.ceil(n / columns))
    fig = _figure(6.5 * columns, 6.0 * rows)
    axes = np.atleast_1d(fig.subplots(rows, columns)).ravel()
    off = compared[compared["off"]] if len(compared) else compared
    off = off.assign(rank=np.arange(1, len(off) + 1))  # as numbered in edge_time_table
    off = off[off["edge_id"].isin(network.edges.index)]
    limit = max(float(np.nanmax(np.abs(off["difference_s"]))) if len(off) else 1.0, 1.0)
    widest = max(float(off["difference_h"].abs().max()) if len(off) else 1.0, 1e-9)
    collection = None
    for ax, interval in zip(axes, intervals.itertuples(), strict=False):
        ax.add_collection(LineCollection(_edge_lines(network), colors="#cccccc", linewidths=0.5, zorder=1))
        shown = off[off["interval"] == interval.interval]
        if len(shown):
            lines = [np.asarray(s, dtype=float) for s in network.edges["shape_lonlat"].reindex(shown["edge_id"])]
            collection = LineCollection(lines, array=shown["difference_s"].to_numpy(float), cmap="RdBu_r",
                                        norm=Normalize(-limit, limit), zorder=3,
                                        linewidths=1.5 + 6.0 * shown["difference_h"].abs().to_numpy(float) / widest)
            ax.add_collection(collection)
            for rank, line in zip(shown["rank"], lines, strict=True):
                if rank <= top:
                    ax.annotate(str(rank), line[len(line) // 2] if len(line) > 2 else line.mean(axis=0),
                                ha="center", va="center", fontsize=8, fontweight="bold", zorder=5,
                                bbox={"boxstyle": "circle,pad=0.2", "facecolor": "white", "edgecolor": "#333333"})
        ax.autoscale_view()
        _geo_aspect(ax, network)
        ax.set_title(f"{interval_label(interval.begin_s, interval.end_s)}: {len(shown)} "
                     f"edge{'' if len(shown) == 1 else 's'} off")
    for ax in axes[len(intervals):]:
        ax.set_axis_off()
    if collection is not None:
        fig.colorbar(collection, ax=list(axes), shrink=0.6,
                     label="model − probes, mean time on the edge (s); width: vehicle-hours")
    fig.suptitle(f"{_CALIBRATED}: where its vehicles take longer (red) or less long (blue) on an edge than the probes")
    return fig


def _over_represented(edges: pd.DataFrame) -> pd.DataFrame:
    """Return the rows of an edge-error table whose trips carry more of the error than of the trips."""
    return edges[edges["excess_share"] > 0]


@_styled
def plot_path_clusters(path_set: PathSet, trips: pd.DataFrame, network: Network, od_id: int | None = None, *,
                       max_clusters: int = 6) -> Figure:
    """Return the observed route variants of one OD pair coloured by cluster, with the representatives.

    ``od_id`` None takes the OD pair with the most observed trips among those with
    more than one path (else the busiest one). Its ``max_clusters`` largest clusters
    are drawn: each representative path thick, the distinct edge sequences its
    trips drove thin in the same colour. ``trips`` needs ``trip_id`` and ``edges``.
    """
    od_pairs, paths = path_set.od_pairs, path_set.paths
    if od_id is None:
        multi = od_pairs[od_pairs["n_paths"] > 1]
        pool = multi if len(multi) else od_pairs
        od_id = int(pool.sort_values("n_trips", ascending=False, kind="stable")["od_id"].iloc[0])
    od = od_pairs.set_index("od_id").loc[od_id]
    own = paths[paths["od_id"] == od_id].sort_values("n_trips", ascending=False, kind="stable")
    shown = own.head(max_clusters)
    trip_path = path_set.trip_path
    of_od = trips[trips["trip_id"].map(trip_path).isin(shown["path_id"])]
    variants = (of_od.assign(path_id=of_od["trip_id"].map(trip_path), key=[tuple(e) for e in of_od["edges"]])
                .groupby(["path_id", "key"]).size().rename("n").reset_index())

    fig = _figure(10, 9)
    ax = fig.subplots()
    used = {e for edges in shown["edges"] for e in edges} | {e for key in variants["key"] for e in key}
    lines = _edge_lines(network, sorted(used))
    points = np.vstack(lines) if lines else np.zeros((1, 2))
    margin = 0.15 * max(np.ptp(points[:, 0]), np.ptp(points[:, 1]), 1e-3)
    ax.add_collection(LineCollection(_edge_lines(network), colors="#cccccc", linewidths=0.5, zorder=1))
    for j, row in enumerate(shown.itertuples(index=False)):
        color = _COLORS[j % len(_COLORS)]
        mine = variants[variants["path_id"] == row.path_id]
        for key in mine["key"]:
            ax.add_collection(LineCollection(_edge_lines(network, key), colors=color, linewidths=1.2,
                                             alpha=0.45, zorder=2))
        ax.add_collection(LineCollection(
            _edge_lines(network, row.edges), colors=color, linewidths=4, alpha=0.85, zorder=3,
            label=f"path {row.path_id}: {row.n_trips} trips, {len(mine)} variants, {row.length_m / 1000:.2f} km"))
    ax.set_xlim(points[:, 0].min() - margin, points[:, 0].max() + margin)
    ax.set_ylim(points[:, 1].min() - margin, points[:, 1].max() + margin)
    _geo_aspect(ax, network)
    fig.legend(loc="outside lower center", ncol=2,
               title="representative path (thick) and the routes its trips drove (thin)")
    more = f", the {len(shown)} largest of {len(own)} clusters" if len(own) > len(shown) else ""
    ax.set_title(f"Path clusters of OD pair {od_id} (zone {od['origin_zone']} → {od['destination_zone']})\n"
                 f"{int(od['n_trips'])} observed trips{more}")
    return fig


@_styled
def plot_assignment_matrix(system: IntervalSystem, od_pairs: pd.DataFrame | None = None, *, max_od: int = 12,
                           max_paths: int = 30) -> Figure:
    """Return G of one interval as a heat map: the busiest OD pairs (columns) and their paths (rows).

    The ``max_od`` OD pairs with the most observed trips in the interval are shown,
    each with its paths of largest share (about ``max_paths`` rows in all).
    """
    g = system.assignment_matrix.tocsc()
    n_paths, n_od = g.shape
    order = np.argsort(-np.asarray(system.od_prior, dtype=float), kind="stable")[:max_od]
    # Each OD pair shows its largest shares, so that one pair with many paths cannot fill the map.
    per_od = max(2, max_paths // max(len(order), 1))
    rows: list[int] = []
    for col in order:
        members = g.indices[g.indptr[col]:g.indptr[col + 1]]
        shares = g.data[g.indptr[col]:g.indptr[col + 1]]
        rows += [int(r) for r in members[np.argsort(-shares, kind="stable")][:per_od] if r not in rows]
    sub = g[rows][:, order].toarray() if rows else np.zeros((0, len(order)))
    if od_pairs is not None:
        zones = od_pairs.set_index("od_id")
        od_labels = [f"{zones.loc[o, 'origin_zone']}→{zones.loc[o, 'destination_zone']}"
                     for o in system.od_ids[order]]
    else:
        od_labels = [str(o) for o in system.od_ids[order]]
    fig = _figure(max(8, 0.7 * len(order) + 4), max(5, 0.3 * len(rows) + 2.5))
    ax = fig.subplots()
    image = ax.imshow(np.where(sub > 0, sub, np.nan), cmap="viridis", vmin=0, vmax=1, aspect="auto")
    fig.colorbar(image, ax=ax, label="share of the OD pair's trips on the path")
    if sub.size and sub.size <= 600:
        for (i, j), value in np.ndenumerate(sub):
            if value > 0:
                ax.text(j, i, f"{value:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if value < 0.6 else "black")
    ax.set_xticks(np.arange(len(order)), od_labels, rotation=45, ha="right")
    ax.set_yticks(np.arange(len(rows)), [str(p) for p in system.path_ids[rows]])
    ax.set_xlabel("OD pair (origin zone → destination zone)")
    ax.set_ylabel("path id")
    label = interval_label(system.begin_s, system.end_s)
    ax.set_title(f"Assignment matrix G, {label}\n{len(order)} busiest of {n_od} OD pairs, "
                 f"their {len(rows)} largest-share paths of {n_paths}")
    return fig


# --- tables ---------------------------------------------------------------------------------

_PERCENT = ("System throughput (trips)", "Inserted share", "MAPE", "Within 15%", "GEH < 5 share")
_THOUSANDS = ("MSE (travel time, s²)", "Loss L(θ) (s²)")
_INTEGER = ("Trips compared", "Full-scale trips", "Teleports")


# What a modeller reads first: the fit, then throughput and counts; the scenario's description last.
_ARTIFACT_FIRST = ["Scenario", "MSE (travel time, s²)", "RMSE (s)", "MAPE", "Within 15%",
                   "System throughput (trips)", "GEH < 5 share"]


def artifact_table(table: pd.DataFrame) -> pd.DataFrame:
    """Return the comparison table for the Prefect artifact: the fit's columns first, the rest after."""
    first = [c for c in _ARTIFACT_FIRST if c in table.columns]
    return table[first + [c for c in table.columns if c not in first]]


def format_comparison(table: pd.DataFrame) -> pd.DataFrame:
    """Return the comparison table as text: shares in %, MSE with thousands separators."""

    def fmt(column: str, value: Any) -> str:
        if isinstance(value, str):
            return value
        if value is None or (isinstance(value, float) and not np.isfinite(value)):
            return "–"
        if column in _PERCENT:
            return f"{value:.1%}"
        if column in _THOUSANDS:
            return f"{value:,.0f}"
        if column in _INTEGER:
            return f"{int(value):,}"
        return f"{value:,.1f}" if isinstance(value, float) else str(value)

    return pd.DataFrame({c: [fmt(c, v) for v in table[c]] for c in table.columns})


def markdown_table(frame: pd.DataFrame) -> str:
    """Return a DataFrame as a GitHub-flavoured markdown table (cells as text, pipes escaped)."""

    def cell(value: Any) -> str:
        return str(value).replace("|", "\\|").replace("\n", " ")

    header = "| " + " | ".join(cell(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *body])


def comparison_markdown(fits: Mapping[str, ScenarioFit]) -> str:
    """Return the comparison table of ``fits`` as markdown (for a Prefect artifact)."""
    return markdown_table(format_comparison(comparison_table(fits)))


# --- the report -----------------------------------------------------------------------------

def result_markdown(fits: Mapping[str, ScenarioFit], report_file: Path | None = None,
                    scenario_config: Path | None = None) -> str:
    """Return the run's key figures as markdown: the comparison, the calibrated fit, where its error sits."""
    lines = ["## Calibration result", "", comparison_markdown(fits), ""]
    if _CALIBRATED in fits:
        fit = fits[_CALIBRATED]
        lines += [
            f"- **Calibrated**: {fit.throughput:.1%} of {fit.n_trips:,} trips complete; travel-time MSE "
            f"{fit.mse_s2:,.0f} s² (RMSE {fit.rmse_s:.0f} s) over {fit.n_compared:,} tagged trips; "
            f"{fit.within_15pct:.0%} within 15% of the observed time; GEH < 5 on "
            f"{fit.geh_share_below_5:.0%} of {fit.n_count_windows} counted link windows.",
        ]
        if fit.n_slow:
            lines.append(f"- **Every tagged trip is scored**: {fit.n_slow:,} of them averaged below the speed "
                         f"rule (queued, not data errors); the paper's rule, without them, gives "
                         f"{fit.mse_s2_paper_rule:,.0f} s².")
        for sentence in edge_error_summary(fit.edges, top=1):
            lines.append(f"- **Where the error sits**: {sentence} (the report's table of that name lists "
                         "the next ones).")
        if _FLOOR in fits:
            floor = fits[_FLOOR]
            lines.append(f"- **Floor** (truth re-simulated): MSE {floor.mse_s2:,.0f} s²; the calibrated MSE "
                         f"is {fit.mse_s2 / floor.mse_s2:.2f} × the floor.")
        if _TYPICAL_DAY_FLOOR in fits:
            typical = fits[_TYPICAL_DAY_FLOOR]
            lines.append(f"- **Floor (typical day)** (another day's true demand): MSE {typical.mse_s2:,.0f} s²; "
                         f"the calibrated MSE is {fit.mse_s2 / typical.mse_s2:.2f} × it.")
    if report_file is not None:
        lines.append(f"- Report: `{report_file}`")
    if scenario_config is not None:
        lines.append(f"- SUMO scenario: `sumo -c {scenario_config}` (or `sumo-gui -c`)")
    return "\n".join(lines)


def report_figures(
    fits: Mapping[str, ScenarioFit],
    *,
    spsa: SPSAResult | None = None,
    zones: geopandas.GeoDataFrame | None = None,
    network: Network | None = None,
    path_set: PathSet | None = None,
    trips: pd.DataFrame | None = None,
    system: IntervalSystem | None = None,
    screening: ScreeningResult | None = None,
    access_waits: pd.DataFrame | None = None,
    edge_times: pd.DataFrame | None = None,
) -> list[ReportFigure]:
    """Return the report's figures as PNG: those whose inputs are given, in report order.

    Per scenario its trip comparison; the MSE by interval when there are fits and the
    counted links' hourly profiles when they have counts; the SPSA history with ``spsa``;
    the map of where the calibrated model's error sits with ``network``; the zone map
    with ``zones`` and ``network``; the path clusters with ``path_set``,
    ``trips`` and ``network``; G with ``system``; where cars waited to get on with
    ``access_waits`` (the probes') and fits that carry their own; where the calibrated model's
    time on the edges is off the probes' with ``edge_times`` (the probes') and ``network``.
    """
    figures: list[ReportFigure] = []

    def add(key: str, caption: str, fig: Figure) -> None:
        figures.append(ReportFigure(key, caption, figure_png(fig)))

    for name, fit in fits.items():
        add(f"trips-{_slug(name)}", f"{name}: simulated against observed trip distance, travel time and "
            "speed of the tagged probe trips, and the trip-length distribution.", plot_trip_comparison(fit, name))
    if fits:
        add("mse-by-interval", "Travel-time MSE and mean travel time by main time-of-day interval.",
            plot_mse_by_interval(fits))
        if any(len(fit.counts) for fit in fits.values()):
            add("count-profiles", "Counted links: vehicles per hour, counted against each scenario's "
                "simulation, the busiest links first.", plot_count_profiles(fits))
    if screening is not None:
        add("screening", "Parameter screening: each parameter's effect on the loss when moved alone "
            "(or its Morris μ*), against the seed-noise threshold; SPSA calibrates the blue ones.",
            plot_screening(screening))
    if spsa is not None and spsa.history:
        add("spsa-history", "SPSA: loss at the perturbed points, total travel time, and the parameters "
            "in normalised units, by iteration.", plot_spsa_history(spsa))
    if network is not None and _CALIBRATED in fits and len(fits[_CALIBRATED].edges):
        add("edge-errors", f"{_CALIBRATED}: where the travel-time error sits — the edges whose trips carry "
            "more of the squared error than of the trips, numbered as in the table of that name.",
            plot_edge_errors(fits[_CALIBRATED].edges, network, _CALIBRATED))
    if access_waits is not None and len(access_waits) and _access_shown(fits):
        add("access-waits", "Where cars waited to get on: the probes' mean wait on their first edge over every "
            "probe day beside each model's on its one weekday, the access edges with the most waiting first.",
            plot_access_waits(access_waits, fits))
    if edge_times is not None and network is not None and len(_edge_times_compared(edge_times, fits)):
        add("edge-times", f"{_CALIBRATED}: each edge's mean time beside the probes' (every probe day), by main "
            "interval — red where the model takes longer, blue where less long, beyond the probes' noise.",
            plot_edge_times(edge_times, fits, network))
    if zones is not None and network is not None:
        add("zones", "The zones (TAZ) over the network.", plot_zones(zones, network))
    if path_set is not None and trips is not None and network is not None and len(path_set.od_pairs):
        add("path-clusters", "Observed route variants of a busy OD pair, coloured by cluster, with the "
            "representative path of each cluster.", plot_path_clusters(path_set, trips, network))
    if system is not None and system.assignment_matrix.nnz:
        od_pairs = path_set.od_pairs if path_set is not None else None
        add("assignment-matrix", f"The assignment matrix G of "
            f"{interval_label(system.begin_s, system.end_s)} (busiest OD pairs).",
            plot_assignment_matrix(system, od_pairs))
    return figures


def write_report(
    path: Path,
    fits: Mapping[str, ScenarioFit],
    *,
    spsa: SPSAResult | None = None,
    fixed_parameters: Mapping[str, Any] | None = None,
    config_yaml: str | None = None,
    zones: geopandas.GeoDataFrame | None = None,
    network: Network | None = None,
    path_set: PathSet | None = None,
    trips: pd.DataFrame | None = None,
    system: IntervalSystem | None = None,
    title: str = "trajcal calibration report",
    figures: Sequence[ReportFigure] | None = None,
    screening: ScreeningResult | None = None,
    penetration: PenetrationCheck | None = None,
    match_quality: pd.DataFrame | None = None,
    targets: Sequence[IntervalTarget] = (),
    access_waits: pd.DataFrame | None = None,
    access_correction: pd.DataFrame | None = None,
    edge_times: pd.DataFrame | None = None,
) -> Path:
    """Write the run's report as ONE self-contained HTML file (atomically); return its path.

    It holds the comparison table (the paper's Table 1 and the extra figures), every
    figure of :func:`report_figures` embedded as base64 PNG (or ``figures`` when given),
    the SPSA parameter table start → end with units, and the configuration YAML; with
    ``match_quality`` (trips matched from raw GPS) a section on the matching. ``targets``
    (every probe day's trip times per interval) add the typical weekday's mean beside each
    interval's observed one; ``access_waits`` (where every probe day's probes waited to get on,
    :func:`calibration.access_waits.access_waits`) a section comparing them with the models';
    ``access_correction`` (the gaps of :mod:`calibration.access_demand`) what moved there;
    ``edge_times`` (every probe day's, :func:`calibration.edge_times.edge_times`) where the
    calibrated model's time on the edges is off theirs.
    """
    table = format_comparison(comparison_table(fits)) if fits else pd.DataFrame()
    if figures is None:
        figures = report_figures(fits, spsa=spsa, zones=zones, network=network, path_set=path_set,
                                 trips=trips, system=system, screening=screening, access_waits=access_waits,
                                 edge_times=edge_times)
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>", f"<style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p class='meta'>Written {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')}. "
        "Throughput is the share of the full-scale trips that complete by the end of the simulated "
        "day; travel-time figures are over the tagged probe trips of the main intervals that "
        "complete; GEH is on hourly flows of the counted links (the usual acceptance rule: GEH &lt; 5 on "
        "at least 85% of them).</p>",
        "<h2>Scenario comparison</h2>",
        table.to_html(index=False, escape=True, border=0, classes="table") if len(table) else "<p>No scenario.</p>",
    ]
    if fits:
        parts.append("<h2>By time-of-day interval</h2>")
        if targets:
            n_days = max(t.n_days for t in targets)
            parts.append(_TYPICAL_DAY_TEXT.format(days="one probe day" if n_days == 1 else f"{n_days} probe days"))
        for name, fit in fits.items():
            parts.append(f"<h3>{html.escape(name)}</h3>")
            parts.append(_interval_html(fit.by_interval, targets))
    if _CALIBRATED in fits and len(fits[_CALIBRATED].edges):
        parts += ["<h2>Where the travel-time error sits</h2>", _EDGE_ERRORS_TEXT,
                  edge_error_table(fits[_CALIBRATED].edges).to_html(index=False, escape=True, border=0,
                                                                    classes="table")]
    if access_waits is not None and len(access_waits) and _access_shown(fits):
        parts += ["<h2>Where cars waited to get on</h2>", _ACCESS_WAITS_TEXT,
                  f"<p>{html.escape(access_wait_summary(access_waits, fits))}</p>",
                  access_wait_table(access_waits, fits).to_html(index=False, escape=True, border=0, classes="table")]
    if access_correction is not None:
        parts += ["<h3>Access correction</h3>", _ACCESS_CORRECTION_TEXT,
                  access_correction_table(access_correction).to_html(index=False, escape=True, border=0,
                                                                     classes="table")
                  if len(access_correction) else "<p>No gap: nothing moved.</p>"]
    if edge_times is not None and len(_edge_times_compared(edge_times, fits)):
        shown = edge_time_table(edge_times, fits)
        parts += ["<h2>Where the model's time goes, edge by edge</h2>", _EDGE_TIMES_TEXT,
                  f"<p>{html.escape(edge_time_summary(edge_times, fits))}</p>",
                  shown.to_html(index=False, escape=True, border=0, classes="table") if len(shown) else ""]
    if screening is not None:
        parts += ["<h2>Parameter screening</h2>",
                  f"<p>{html.escape(screening.message)} {screening.nfev} SUMO runs "
                  f"({screening.method}, {screening.wall_time_s:,.0f} s); loss at the start "
                  f"{screening.base_loss_s2:,.0f} s², seed noise {screening.noise_s2:,.0f} s² "
                  f"(standard deviation over {len(screening.design.noise_rows)} seeds). SPSA calibrates: "
                  f"<b>{html.escape(', '.join(screening.kept))}</b>.</p>",
                  screening_table(screening).to_html(index=False, escape=True, border=0, classes="table",
                                                     float_format=lambda v: f"{v:.4g}")]
    if penetration is not None and len(penetration.links):
        parts += ["<h2>Probes against counts</h2>", penetration_html(penetration)]
    if match_quality is not None and len(match_quality):  # the trips came as raw GPS
        from calibration.match_report import match_quality_html

        parts.append(match_quality_html(match_quality, network))
    if spsa is not None:
        parts += ["<h2>Supply parameters (SPSA)</h2>",
                  f"<p>{html.escape(str(spsa.message))} {spsa.nit} iterations, {spsa.nfev} SUMO runs, "
                  f"best mean loss {spsa.fun:,.0f} s².</p>",
                  _verification_html(spsa),
                  spsa_parameter_table(spsa, fixed_parameters).to_html(index=False, escape=True, border=0,
                                                                       classes="table",
                                                                       float_format=lambda v: f"{v:.4g}"),
                  "<h3>Iterations</h3>",
                  spsa_history_table(spsa).to_html(index=False, escape=True, border=0, classes="table",
                                                   float_format=lambda v: f"{v:.4g}")]
    parts.append("<h2>Figures</h2>")
    for figure in figures:
        data = base64.b64encode(figure.png).decode("ascii")
        parts.append(f'<figure id="{html.escape(figure.key)}"><img alt="{html.escape(figure.caption)}" '
                     f'src="data:image/png;base64,{data}"><figcaption>{html.escape(figure.caption)}'
                     "</figcaption></figure>")
    if config_yaml:
        parts += ["<h2>Configuration</h2>", f"<pre>{html.escape(config_yaml)}</pre>"]
    parts.append("</body></html>")
    return io.write_text(Path(path), "\n".join(parts) + "\n")


def penetration_html(check: PenetrationCheck) -> str:
    """Return the report's section on the probes' implied penetration rate: warnings, then per link and interval."""
    text = ("<p>On each counted link, the probe trips that entered it in its count windows, per observed "
            "day, divided by the count: the penetration rate the counts imply there, against the configured "
            f"one. A link or interval more than {OFF_FACTOR:g} × off either way is named below; it is "
            "usually a count in another unit or window, the count of another edge, or a gap in one feed.</p>")
    if check.warnings:
        text += "<ul class='warnings'>" + "".join(f"<li>{html.escape(w)}</li>" for w in check.warnings) + "</ul>"
    else:
        text += "<p>No counted link or interval is far off.</p>"

    def table(frame: pd.DataFrame, key: str, name: str) -> str:
        shown = pd.DataFrame({
            name: frame[key], "counted vehicles/day": frame["count"].map(lambda v: f"{v:,.0f}"),
            "probe entries/day": frame["probe_entries"].map(lambda v: f"{v:,.1f}"),
            "implied rate": frame["implied_rate"].map(lambda v: f"{v:.2%}" if np.isfinite(v) else "–"),
            "configured rate": frame["configured_rate"].map(lambda v: f"{v:.2%}" if np.isfinite(v) else "–"),
            "implied ÷ configured": frame["ratio"].map(lambda v: f"{v:.2f}" if np.isfinite(v) else "–"),
            "named": frame["flagged"].map(lambda v: "yes" if v else ""),
        })
        return shown.to_html(index=False, escape=True, border=0, classes="table")

    return (text + "<h3>By counted link</h3>" + table(check.links, "edge_id", "edge")
            + "<h3>By interval</h3>" + table(check.intervals, "label", "interval"))


_TYPICAL_DAY_TEXT = (
    "<p><i>every probe day</i> is the mean trip time of the probe trips that depart in the interval, "
    "over the {days}: the typical weekday the model is of. The reference day's tagged trips (<i>mean "
    "observed</i>) are one day, and a sample of it: the day with the most probe trips, or with "
    "<code>departures.reference_day: typical</code> the day whose interval means come nearest every probe "
    "day's. With <code>supply.interval_targets: all_days</code> SPSA fits each interval's mean and spread "
    "to every probe day's.</p>")


def _interval_html(by_interval: pd.DataFrame, targets: Sequence[IntervalTarget] = ()) -> str:
    columns = {"label": "interval", "n_trips": "trips", "throughput": "throughput",
               "n_compared": "tagged trips compared", "mse_s2": "MSE (s²)", "mape": "MAPE",
               "within_15pct": "within 15%", "mean_simulated_s": "mean simulated (s)",
               "mean_observed_s": "mean observed (s)", "geh_share_below_5": "GEH < 5",
               "n_count_windows": "count windows"}
    frame = by_interval[list(columns)].rename(columns=columns).copy()
    seconds = ["MSE (s²)", "mean simulated (s)", "mean observed (s)"]
    if targets:
        typical = {interval_label(t.begin_s, t.end_s): t.mean_s for t in targets}
        frame.insert(int(frame.columns.get_loc("mean observed (s)")) + 1, "every probe day (s)",
                     [typical.get(label, np.nan) for label in frame["interval"]])
        seconds.append("every probe day (s)")
    for column in ("throughput", "MAPE", "within 15%", "GEH < 5"):
        frame[column] = [f"{v:.1%}" if np.isfinite(v) else "–" for v in frame[column]]
    for column in seconds:
        frame[column] = [f"{v:,.0f}" if np.isfinite(v) else "–" for v in frame[column]]
    return frame.to_html(index=False, escape=True, border=0, classes="table")


_EDGE_ERRORS_TEXT = (
    "<p>Near capacity most of the travel-time error is a few queues that form in the model but not in "
    "the observations, or the other way round. The edges below are those whose tagged trips carry a far "
    "larger share of the calibrated model's squared error than of the trips, largest gap first (the "
    "shares overlap: a trip drives many edges). A negative mean error means the model is too fast for "
    "the trips through the edge (a queue it does not form, or forms at another time), a positive one too "
    "slow. An edge near the top "
    "that is <b>not counted</b> is where a link count would tell the calibration the most: the probes "
    "alone decide its demand. The full table, every scenario, is <code>evaluation/edge_errors.parquet</code>; "
    "the calibrated one as a map layer, <code>evaluation/edge_errors.geojson</code>.</p>")


_EDGE_TIMES_TEXT = (
    "<p>Each edge's mean time, from leaving the previous edge to leaving this one, over every probe day's "
    "traversals beside the calibrated model's vehicles on its one weekday, by the interval they entered it "
    "(a trip's first edge, which holds its wait to get on, and its last, driven in part, left out). Where "
    "the model is faster by more than the probes' noise (± twice the standard error of their mean over "
    "the days) it misses a queue there or upstream of a bottleneck beyond; where slower, it forms one the "
    "probes did not meet. A chain of such edges ending at one junction points at that junction's capacity "
    "(its signal penalty, a very short approach edge) or at the demand through it. The full table is "
    "<code>evaluation/edge_times.csv</code>; the calibrated model's as a map layer, "
    "<code>evaluation/edge_times.geojson</code> (one feature per edge and interval).</p>")

_ACCESS_WAITS_TEXT = (
    "<p>A probe trip starts when its car is ready to leave, so its first edge's time beyond the time at the "
    "limit is its wait to get on. Near capacity an access edge queues on some days and not on others; the "
    "probes' columns are over every probe day (<i>days over a minute</i>: on how many of them the day's "
    "mean wait passed a minute), each model's over its one weekday's vehicles that arrived, read the same "
    "way from their scheduled departure. A queue the probes saw on most days that the calibrated model "
    "does not form is demand or capacity it is missing there. The full table, every scenario, is "
    "<code>evaluation/access_waits.csv</code>; the calibrated one as a map layer, "
    "<code>evaluation/access_waits.geojson</code>.</p>")


_ACCESS_CORRECTION_TEXT = (
    "<p>Where the calibrated model's mean wait to get on was off the probes' by more than a minute and more "
    "than twice the noise of both means (the probes' day-to-day spread, the model's over two seeds), that access "
    "edge's departures in the hours its probes queued moved by 1 or 2 × the sampling error of the probe count "
    "they were read from (1/√n), up where the model waited too little and down where too long, whichever SUMO "
    "runs at the calibrated parameters brought nearest the probes' wait (0: left). The tables above are of the "
    "corrected demand; <code>demand/access/access_correction.csv</code> holds this table "
    "(<code>access_demand</code> in the configuration).</p>")


def _slug(name: str) -> str:
    return "".join(c.lower() if c.isalnum() else "-" for c in name).strip("-")


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; }
.meta { color: #555; }
table.table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.92em; }
table.table th, table.table td { padding: 0.3em 0.7em; border-bottom: 1px solid #ddd; text-align: right; }
table.table th { background: #f3f3f3; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; }
figcaption { color: #444; font-size: 0.92em; }
pre { background: #f6f6f6; padding: 1em; overflow-x: auto; }
"""
