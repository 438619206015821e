"""Tasks that turn raw GPS points into map-matched trips: validate, match in chunks, write, publish."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from prefect import task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from prefect.logging import get_run_logger

from calibration import gps, io, map_matching
from calibration.config import MatchingConfig
from calibration.network import read_network
from tasks.caching import COMPACT_PICKLE, ContentInputs
from tasks.writing import writer


@dataclass(frozen=True)
class MatchedGps:
    """GPS points matched: the trip table, per-trip quality, and what was rejected where.

    ``rejected`` holds the trips the GPS contract rejected (``stage`` ``validation``) and
    those matching could not use (``stage`` ``matching``), each with its reason.
    """

    trips: pd.DataFrame
    quality: pd.DataFrame
    rejected: pd.DataFrame
    summary: dict


# The table folder only holds the matchers' road tables (named by network content): not part of the key.
@task(cache_policy=ContentInputs(exclude=["table_dir"]), persist_result=True, result_serializer=COMPACT_PICKLE)
def match_gps(gps_file: Path, net_file: Path, settings: MatchingConfig, workers: int, table_dir: str) -> MatchedGps:
    """Return the GPS points of ``gps_file`` validated and matched onto ``net_file`` (chunks on ``workers``)."""
    logger = get_run_logger()
    network = read_network(net_file)
    raw = gps.read_gps_table(Path(gps_file), settings.gps_settings())
    valid = gps.validate_points(raw, gps.network_bounds_lonlat(network.edges["shape_lonlat"]),
                                settings.gps_settings())
    logger.info("GPS: %d fixes read, %d trips valid, %d rejected %s, %d outlier fixes dropped",
                valid.n_input_points, valid.n_trips, len(valid.rejected), valid.rejected_counts() or "",
                valid.n_outliers_dropped)
    if valid.n_trips == 0:
        from calibration._errors import InputError

        msg = f"{gps_file}: no GPS trip passed validation ({valid.rejected_counts()}); see the reasons above."
        raise InputError(msg)
    result = map_matching.match_trips_parallel(
        valid.points, Path(net_file), settings.match_settings(), cache_dir=Path(table_dir), workers=workers,
        chunk_trips=settings.chunk_trips, progress=logger.info)
    quality = result.quality
    rejected_match = quality[quality["status"] == "rejected"]
    rejected = pd.concat([
        valid.rejected.assign(stage="validation"),
        rejected_match[["trip_id", "reason", "n_fixes"]].rename(columns={"n_fixes": "n_points"})
        .assign(detail="", stage="matching"),
    ], ignore_index=True)
    summary = {
        "points": int(valid.n_input_points), "trips_valid": int(valid.n_trips),
        "trips_matched": int(len(result.trips)), "rejected_validation": valid.rejected_counts(),
        "rejected_matching": {str(k): int(v) for k, v in rejected_match["reason"].str.split(
            " (", regex=False).str[0].value_counts().items()},
        "outlier_fixes_dropped": int(valid.n_outliers_dropped), "matcher": settings.matcher,
        "table_bound_m": result.table_bound_m, "table_build_s": round(result.table_build_s, 2),
        "match_s": round(result.match_s, 2),
        "points_per_s": round(len(valid.points) / max(result.match_s, 1e-9)),
        "median_mean_distance_m": float(quality.loc[quality["status"] == "matched", "mean_distance_m"].median()),
        "inserted_edges": int(quality["inserted_edges"].sum()),
    }
    logger.info("matching: %d of %d trips matched in %.1f s (%s points/s, table %.1f s, bound %.0f m)",
                summary["trips_matched"], valid.n_trips, result.match_s, f"{summary['points_per_s']:,}",
                result.table_build_s, result.table_bound_m)
    return MatchedGps(trips=result.trips, quality=quality, rejected=rejected, summary=summary)


@writer()
def write_matched(matched: MatchedGps, out_dir: Path) -> dict[str, Path]:
    """Write the matched trip table, the quality table and the rejected trips into ``out_dir``."""
    out_dir = Path(out_dir)
    files = {
        "trips": io.write_trips(out_dir / "matched_trips.parquet", matched.trips),
        "quality": io.write_table(out_dir / "match_quality.parquet", matched.quality),
        "rejected": io.write_table(out_dir / "rejected_trips.parquet", matched.rejected.astype({"detail": str})),
        "summary": io.write_json(out_dir / "matching.json", matched.summary),
    }
    return files


@task(cache_policy=NO_CACHE)
def publish_match_artifacts(matched: MatchedGps) -> None:
    """Publish the match quality to Prefect: a summary and a table of the worst-matched trips."""
    s = matched.summary
    lines = [f"**{s['trips_matched']:,}** of {s['trips_valid']:,} valid GPS trips matched "
             f"({s['points']:,} fixes; {s['points_per_s']:,} points/s with {s['matcher']}, table bound "
             f"{s['table_bound_m']:.0f} m built in {s['table_build_s']} s)."]
    for stage in ("rejected_validation", "rejected_matching"):
        if s[stage]:
            lines.append(f"- {stage.replace('_', ' ')}: " + ", ".join(f"{k}: {v}" for k, v in s[stage].items()))
    create_markdown_artifact("\n".join(lines), key="match-summary", description="GPS map matching")
    worst = (matched.quality.sort_values(["status", "mean_distance_m"], ascending=[True, False]).head(50)
             [["trip_id", "status", "n_fixes", "matched_share", "mean_distance_m", "p95_distance_m",
               "inserted_edges", "reason"]].round(2))
    create_table_artifact(worst.to_dict(orient="records"), key="match-quality",
                          description="per-trip match quality: rejected first, then the furthest from the road")
