"""The report's GPS map-matching section: how well the trips were matched, and where they were not."""

from __future__ import annotations

import base64
import html

import numpy as np
import pandas as pd

from calibration.network import Network
from calibration.report import figure_png

POOR_MEAN_DISTANCE_M = 20.0  # matched, but the fixes lie this far from the road on average


def plot_match_quality(quality: pd.DataFrame, network: Network | None):
    """Return a figure: the histogram of fix-to-road distances, and a map of rejected and poorly matched trips."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax_hist, ax_map = fig.subplots(1, 2, width_ratios=[1, 1.3])
    matched = quality[quality["status"] == "matched"]
    bins = np.linspace(0, max(60.0, float(np.nanpercentile(quality["p95_distance_m"], 99)) if len(quality) else 60), 40)
    ax_hist.hist(matched["mean_distance_m"].dropna(), bins=bins, color="#4c72b0", alpha=0.8, label="mean, per trip")
    ax_hist.hist(matched["p95_distance_m"].dropna(), bins=bins, color="#dd8452", alpha=0.5,
                 label="95th percentile, per trip")
    ax_hist.axvline(POOR_MEAN_DISTANCE_M, color="k", lw=0.8, ls="--")
    ax_hist.set_xlabel("distance from fix to matched road, m")
    ax_hist.set_ylabel("trips")
    ax_hist.set_title(f"{len(matched):,} trips matched, {int((quality['status'] == 'rejected').sum()):,} rejected")
    ax_hist.legend(frameon=False)
    if network is not None:
        for shape in network.edges["shape_lonlat"]:
            pts = np.asarray(shape)
            ax_map.plot(pts[:, 0], pts[:, 1], color="#cccccc", lw=0.6)
        ax_map.set_aspect(1 / np.cos(np.deg2rad(float(network.edges["lat"].mean()))))
    poor = matched[matched["mean_distance_m"] > POOR_MEAN_DISTANCE_M]
    rejected = quality[quality["status"] == "rejected"]
    ax_map.scatter(poor["lon"], poor["lat"], s=12, color="#dd8452", label=f"poorly matched ({len(poor)})")
    ax_map.scatter(rejected["lon"], rejected["lat"], s=14, marker="x", color="#c44e52",
                   label=f"rejected ({len(rejected)})")
    ax_map.set_title("where trips start that were rejected or poorly matched")
    ax_map.legend(frameon=False, loc="lower left")
    ax_map.set_xticks([])
    ax_map.set_yticks([])
    return fig


def match_quality_html(quality: pd.DataFrame, network: Network | None) -> str:
    """Return the report section on map matching: summary, reasons, the figure."""
    matched = quality[quality["status"] == "matched"]
    reasons = (quality.loc[quality["status"] == "rejected", "reason"].str.split(" (", regex=False).str[0]
               .value_counts().rename_axis("reason").reset_index(name="trips"))
    summary = pd.DataFrame([{
        "trips": len(quality), "matched": len(matched),
        "median share of fixes matched": f"{matched['matched_share'].median():.1%}" if len(matched) else "",
        "median mean distance, m": round(float(matched["mean_distance_m"].median()), 1) if len(matched) else "",
        "median 95th pct distance, m": round(float(matched["p95_distance_m"].median()), 1) if len(matched) else "",
        "edges inserted by repair": int(quality["inserted_edges"].sum()),
    }])
    png = base64.b64encode(figure_png(plot_match_quality(quality, network))).decode("ascii")
    caption = ("Distance from each fix to its matched road (left); where the rejected and the poorly matched "
               f"(mean distance over {POOR_MEAN_DISTANCE_M:g} m) trips start (right). Per-trip figures: "
               "matching/match_quality.parquet.")
    parts = ["<h2>GPS map matching</h2>",
             "<p>The trips were given as raw GPS points and matched onto the network (fastmm HMM on the SUMO "
             "network's passenger edges, every route made drivable with SUMO's router).</p>",
             summary.to_html(index=False, escape=True, border=0, classes="table")]
    if len(reasons):
        parts += ["<h3>Rejected after matching</h3>", reasons.to_html(index=False, escape=True, border=0,
                                                                     classes="table")]
    parts.append(f'<figure id="match-quality"><img alt="{html.escape(caption)}" src="data:image/png;base64,'
                 f'{png}"><figcaption>{html.escape(caption)}</figcaption></figure>')
    return "\n".join(parts)
