"""Traffic analysis zones from trip ends: a Gaussian mixture, edge zones by majority vote, polygons.

Stage 3 of the method. Every trip origin and destination is one sample; a Gaussian
mixture groups them by local density (the paper finds 60 zones for Birmingham). Each
edge then takes the zone most of the trip ends on it fall in, and every trip gets the
zones of its first and last edge.
"""

from __future__ import annotations

from typing import Self

import geopandas as gpd
import numpy as np
import pandas as pd
import shapely
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator
from sklearn.mixture import GaussianMixture
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted

from calibration._arrays import first_and_last, index_codes, list_offsets
from calibration._errors import InputError
from calibration._validate import reject_trips, require_columns

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius (IUGG), for the local equirectangular frame."""

_COARSE_CANDIDATES = 8
_REFINE_CANDIDATES = 4
_PREDICT_CHUNK = 32_768  # points per chunk when predicting zones


class ZoneModel(BaseEstimator):
    """A Gaussian mixture over trip-end points whose components are the zones.

    Points are given as (lon, lat) in degrees and projected to a local equirectangular
    frame in metres around their mean before fitting, so that distances mean the same
    east-west and north-south.

    Parameters
    ----------
    n_zones : number of zones, or None to choose it by BIC within ``n_zones_range``.
    n_zones_range : smallest and largest number of zones tried when ``n_zones`` is None.
        The search is coarse to stay fast: eight numbers spread geometrically over the
        range, then up to four between the neighbours of the best one (at most twelve
        fits); a range of at most eight numbers is searched in full.
    covariance_type : ``GaussianMixture`` covariance type ("full", "tied", "diag", "spherical").
    min_zone_std_m : floor on a zone's spread, in metres: its square is added to every
        variance (``GaussianMixture``'s ``reg_covar``), so a zone cannot collapse onto
        one repeated point such as a car park, which would win on likelihood and make a
        useless zone.
    max_fit_points : fit (and score BIC) on a random sample of at most this many
        points, or None for all. A month of probe trips gives close to a million trip
        ends, and one 60-zone fit on all of them takes minutes; 50,000 points are still
        over 800 per zone at 60 zones. BIC on a sample penalises extra zones relatively
        more than on the full set, so the choice leans to fewer zones.
    random_state : seed of the sample and of the k-means initialisation of every fit.

    Attributes
    ----------
    n_zones_ : number of zones of the fitted mixture.
    bic_ : number of zones tried → BIC of that fit (lower is better).
    gmm_ : the fitted ``GaussianMixture`` (in the local metric frame).
    center_lonlat_ : (lon, lat) in degrees of the local frame's origin.
    """

    def __init__(
        self,
        n_zones: int | None = None,
        *,
        n_zones_range: tuple[int, int] = (4, 60),
        covariance_type: str = "full",
        min_zone_std_m: float = 50.0,
        max_fit_points: int | None = 50_000,
        random_state: int | None = 0,
    ) -> None:
        self.n_zones = n_zones
        self.n_zones_range = n_zones_range
        self.covariance_type = covariance_type
        self.min_zone_std_m = min_zone_std_m
        self.max_fit_points = max_fit_points
        self.random_state = random_state

    def fit(self, points_lonlat: ArrayLike, y: None = None) -> Self:
        """Fit the mixture to (lon, lat) points, choosing the number of zones if not given.

        Parameters
        ----------
        points_lonlat : array of shape (n_points, 2), longitude then latitude in degrees.
        y : ignored; present for the scikit-learn API.

        Returns
        -------
        ZoneModel
            The fitted model (self).
        """
        lonlat = _check_lonlat(points_lonlat)
        self.center_lonlat_ = (float(lonlat[:, 0].mean()), float(lonlat[:, 1].mean()))
        xy_m = _to_local_m(lonlat, self.center_lonlat_)
        if self.max_fit_points is not None and len(xy_m) > self.max_fit_points:
            rng = check_random_state(self.random_state)
            xy_m = xy_m[rng.choice(len(xy_m), self.max_fit_points, replace=False)]
        n_points = len(xy_m)
        if self.n_zones is not None:
            if not 1 <= self.n_zones <= n_points:
                msg = f"n_zones must lie in [1, {n_points}] (the number of points), got {self.n_zones}."
                raise InputError(msg)
            fits = {self.n_zones: self._fit_one(self.n_zones, xy_m)}
        else:
            low, high = self.n_zones_range
            if not 1 <= low <= high:
                msg = f"n_zones_range must be (low, high) with 1 <= low <= high, got {self.n_zones_range}."
                raise InputError(msg)
            if low > n_points:
                msg = (
                    f"only {n_points} points for at least {low} zones; give more trips or "
                    f"lower n_zones_range."
                )
                raise InputError(msg)
            fits = self._search(low, min(high, n_points), xy_m)
        self.bic_ = {n: bic for n, (_, bic) in sorted(fits.items())}
        self.n_zones_ = min(self.bic_, key=self.bic_.__getitem__)
        self.gmm_ = fits[self.n_zones_][0]
        return self

    def predict(self, points_lonlat: ArrayLike) -> np.ndarray:
        """Return the zone (0 .. n_zones_ - 1) of each (lon, lat) point."""
        check_is_fitted(self, "gmm_")
        return _most_likely_component(self.gmm_, _to_local_m(_check_lonlat(points_lonlat), self.center_lonlat_))

    def _fit_one(self, n_zones: int, xy_m: np.ndarray) -> tuple[GaussianMixture, float]:
        gmm = GaussianMixture(
            n_components=n_zones,
            covariance_type=self.covariance_type,
            reg_covar=self.min_zone_std_m**2,
            random_state=self.random_state,
        ).fit(xy_m)
        return gmm, float(gmm.bic(xy_m))

    def _search(self, low: int, high: int, xy_m: np.ndarray) -> dict[int, tuple[GaussianMixture, float]]:
        """Fit a coarse geometric grid, then the numbers between the best one's neighbours."""
        grid = _spread(low, high, _COARSE_CANDIDATES, geometric=True)
        fits = {n: self._fit_one(n, xy_m) for n in grid}
        best = grid.index(min(grid, key=lambda n: fits[n][1]))
        below = grid[best - 1] if best > 0 else grid[best]
        above = grid[best + 1] if best + 1 < len(grid) else grid[best]
        # The two neighbours are fitted already; up to four new numbers lie between them.
        for n in _spread(below, above, _REFINE_CANDIDATES + 2, geometric=False):
            if n not in fits:
                fits[n] = self._fit_one(n, xy_m)
        return fits


def assign_edge_zones(edges: pd.DataFrame, trips: pd.DataFrame, model: ZoneModel) -> pd.Series:
    """Return edge id → zone, by majority vote of the trip ends on each edge.

    A trip's origin point votes for its first edge and its destination point for its
    last edge, each with the zone ``model`` predicts for the point. A tie goes to the
    smaller zone id. An edge that no trip starts or ends on takes the zone ``model``
    predicts for its midpoint (``lon``, ``lat``).

    Parameters
    ----------
    edges : edge table indexed by ``edge_id`` with ``lon``, ``lat`` (midpoint, degrees).
    trips : trips with ``edges``, ``origin_lon``, ``origin_lat``, ``destination_lon``,
        ``destination_lat``.
    model : a fitted :class:`ZoneModel`.

    Returns
    -------
    pandas.Series
        Zone of every edge of ``edges``, indexed by ``edge_id``, named ``zone``.
    """
    require_columns(edges, ("lon", "lat"), "edges")
    require_columns(trips, ("trip_id", "edges", "origin_lon", "origin_lat",
                            "destination_lon", "destination_lat"), "trips")
    end_edge = np.concatenate(_end_edges(trips))
    point_edge = index_codes(end_edge, edges.index.astype(str))
    if (point_edge < 0).any():
        at = int(np.flatnonzero(point_edge < 0)[0])
        msg = (
            f"trip_id {trips['trip_id'].iloc[at % len(trips)]!r} starts or ends on edge "
            f"{end_edge[at]!r}, which is not in the edge table; clean the trips first."
        )
        raise InputError(msg)
    points = np.concatenate([
        trips[["origin_lon", "origin_lat"]].to_numpy(dtype=float),
        trips[["destination_lon", "destination_lat"]].to_numpy(dtype=float),
    ])
    zone, unvoted = _majority(point_edge, model.predict(points), len(edges), model.n_zones_)
    if unvoted.any():
        zone[unvoted] = model.predict(edges.loc[unvoted, ["lon", "lat"]].to_numpy(dtype=float))
    return pd.Series(zone.astype(np.int64), index=edges.index.astype(str), name="zone").rename_axis("edge_id")


def trip_zones(trips: pd.DataFrame, edge_zone: pd.Series) -> pd.DataFrame:
    """Return ``trip_id``, ``origin_zone`` and ``destination_zone`` (zones of the first and last edge).

    The result has the index of ``trips``, so its columns can be assigned to it directly.
    """
    require_columns(trips, ("trip_id", "edges"), "trips")
    first, last = _end_edges(trips)
    index = edge_zone.index.astype(str)
    origin_code, destination_code = index_codes(first, index), index_codes(last, index)
    missing = (origin_code < 0) | (destination_code < 0)
    if missing.any():
        at = int(np.flatnonzero(missing)[0])
        msg = (
            f"trip_id {trips['trip_id'].iloc[at]!r} starts or ends on an edge without a zone "
            f"({first[at]!r} or {last[at]!r}); edge_zone must cover every edge trips use."
        )
        raise InputError(msg)
    return pd.DataFrame({
        "trip_id": trips["trip_id"].to_numpy(),
        "origin_zone": edge_zone.to_numpy(dtype=np.int64)[origin_code],
        "destination_zone": edge_zone.to_numpy(dtype=np.int64)[destination_code],
    }, index=trips.index)


def zone_polygons(edges: pd.DataFrame, edge_zone: pd.Series, *, buffer_m: float = 200.0) -> gpd.GeoDataFrame:
    """Return one polygon per zone: the union of the Voronoi cells of its edge midpoints.

    The Voronoi diagram of all edge midpoints is clipped to their convex hull grown by
    ``buffer_m``; each zone is the union of the cells of its edges, so the zones tile
    the network area without gaps or overlaps, and a zone whose edges lie apart is a
    MultiPolygon. Opposite edges share a midpoint; its cell goes to the zone most of
    them have (ties to the smaller id). A zone left with no cell that way gets its
    midpoints grown by ``buffer_m`` instead, overlapping its neighbours. Computed in
    the local metric frame, returned in EPSG:4326.

    Parameters
    ----------
    edges : edge table indexed by ``edge_id`` with ``lon``, ``lat`` (midpoint, degrees).
    edge_zone : edge id → zone, as from :func:`assign_edge_zones`.
    buffer_m : how far the outer boundary reaches beyond the outermost midpoints.

    Returns
    -------
    geopandas.GeoDataFrame
        ``zone_id``, ``n_edges`` and ``geometry`` (valid polygons), sorted by zone_id.
    """
    require_columns(edges, ("lon", "lat"), "edges")
    if buffer_m <= 0:
        msg = f"buffer_m must be positive, got {buffer_m}."
        raise InputError(msg)
    if edge_zone.empty:
        msg = "edge_zone is empty; give the zone of at least one edge."
        raise InputError(msg)
    unknown = ~edge_zone.index.isin(edges.index)
    if unknown.any():
        msg = f"edge_zone names edges not in the edge table, e.g. {edge_zone.index[unknown][:5].tolist()}."
        raise InputError(msg)
    lonlat = _check_lonlat(edges.loc[edge_zone.index, ["lon", "lat"]].to_numpy(dtype=float))
    center = (float(lonlat[:, 0].mean()), float(lonlat[:, 1].mean()))
    xy_m = _to_local_m(lonlat, center)
    zone_of_edge = edge_zone.to_numpy(dtype=np.int64)

    zone_ids, zone_code, n_edges = np.unique(zone_of_edge, return_inverse=True, return_counts=True)
    sites, site_of_edge = np.unique(xy_m, axis=0, return_inverse=True)
    site_zone, _ = _majority(site_of_edge.ravel(), zone_code, len(sites), len(zone_ids))
    region = shapely.buffer(shapely.convex_hull(shapely.multipoints(sites)), buffer_m)
    if len(sites) >= 2:
        cells = shapely.get_parts(
            shapely.voronoi_polygons(shapely.multipoints(sites), extend_to=region, ordered=True))
        cells = shapely.intersection(cells, region)
    else:
        cells = np.array([region])

    shapes = []
    for code in range(len(zone_ids)):
        own = cells[site_zone == code]
        if len(own):
            shape = shapely.union_all(own)
        else:
            shape = shapely.buffer(shapely.multipoints(xy_m[zone_code == code]), buffer_m)
        shape = shapely.transform(shape, lambda xy: _to_lonlat(xy, center))
        shapes.append(shape if shape.is_valid else shapely.make_valid(shape, method="structure"))
    return gpd.GeoDataFrame(
        {"zone_id": zone_ids.astype(np.int64), "n_edges": n_edges.astype(np.int64)},
        geometry=shapes, crs="EPSG:4326",
    )


def _end_edges(trips: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Return the first and the last edge id of every trip; raise on an empty route."""
    routes = trips["edges"]
    reject_trips(trips, np.diff(list_offsets(routes)) == 0,
                 "have no edges", "drop them with calibration.cleaning.clean_trips")
    return first_and_last(routes)


def _majority(
    item: np.ndarray, label: np.ndarray, n_items: int, n_labels: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Return the most frequent label (0 .. n_labels - 1) of each item and which items had none.

    A tie goes to the smaller label; an item without any label gets 0.
    """
    votes = np.bincount(item * n_labels + label, minlength=n_items * n_labels).reshape(n_items, n_labels)
    return votes.argmax(axis=1), votes.sum(axis=1) == 0


def _most_likely_component(gmm: GaussianMixture, xy_m: np.ndarray, chunk: int = _PREDICT_CHUNK) -> np.ndarray:
    """Return ``gmm.predict(xy_m)``: the argmax over k of ``log w_k + log N(x | μ_k, Σ_k)``, in chunks.

    ``GaussianMixture.predict`` loops over the components with one BLAS product each and
    holds several (n_points, n_zones) arrays at once: on a month of probe trip ends
    (840,000 points, 60 zones) that took 20-30 s on a busy 2-core machine and 750 MB.
    For full covariances the same sum is one matrix product over all components per chunk
    of points, a few times faster and tens of MB; other covariance types go to sklearn by
    chunk (same time, bounded memory).
    """
    labels = np.empty(len(xy_m), dtype=np.int64)
    if gmm.covariance_type != "full":
        for start in range(0, len(xy_m), chunk):
            labels[start:start + chunk] = gmm.predict(xy_m[start:start + chunk])
        return labels
    prec = gmm.precisions_cholesky_  # (k, d, d): Σ_k⁻¹ = prec_k prec_kᵀ
    n_zones, dim = gmm.means_.shape
    shift = np.einsum("ki,kij->kj", gmm.means_, prec)
    # log w_k + log det(prec_k); the −d/2 log 2π term is the same for every k.
    const = np.log(gmm.weights_) + np.log(np.diagonal(prec, axis1=1, axis2=2)).sum(axis=1)
    # One matrix product per chunk gives x·prec_k for every k at once: (n, k·d).
    stacked = prec.transpose(1, 0, 2).reshape(dim, n_zones * dim)
    for start in range(0, len(xy_m), chunk):
        part = xy_m[start:start + chunk]
        y = (part @ stacked).reshape(len(part), n_zones, dim) - shift
        labels[start:start + chunk] = (const - 0.5 * np.einsum("nkj,nkj->nk", y, y)).argmax(axis=1)
    return labels


def _spread(low: int, high: int, count: int, *, geometric: bool) -> list[int]:
    """Return up to ``count`` distinct integers spread over [low, high], both ends included."""
    if high - low + 1 <= count:
        return list(range(low, high + 1))
    space = np.geomspace if geometric else np.linspace
    return sorted({int(n) for n in np.round(space(low, high, count))})


def _check_lonlat(points_lonlat: ArrayLike) -> np.ndarray:
    """Return the points as a float (n, 2) array; raise if they are not finite lon/lat degrees."""
    lonlat = np.asarray(points_lonlat, dtype=float)
    if lonlat.ndim != 2 or lonlat.shape[1] != 2 or len(lonlat) == 0:
        msg = f"points must be an array of shape (n_points, 2) as (lon, lat), got shape {lonlat.shape}."
        raise InputError(msg)
    bad = ~np.isfinite(lonlat).all(axis=1) | (np.abs(lonlat[:, 0]) > 180) | (np.abs(lonlat[:, 1]) > 90)
    if bad.any():
        at = int(np.flatnonzero(bad)[0])
        msg = (
            f"{int(bad.sum())} point(s) are not finite (lon, lat) degrees, e.g. row {at}: "
            f"{lonlat[at].tolist()}. A network that is not geo-referenced has x/y metres "
            f"in lon/lat; zones need real coordinates."
        )
        raise InputError(msg)
    return lonlat


def _to_local_m(lonlat: np.ndarray, center_lonlat: tuple[float, float]) -> np.ndarray:
    """Project (lon, lat) degrees to (x, y) metres, equirectangular around ``center_lonlat``."""
    lon0, lat0 = np.radians(center_lonlat)
    lon, lat = np.radians(lonlat[:, 0]), np.radians(lonlat[:, 1])
    return np.column_stack([
        EARTH_RADIUS_M * (lon - lon0) * np.cos(lat0),
        EARTH_RADIUS_M * (lat - lat0),
    ])


def _to_lonlat(xy_m: np.ndarray, center_lonlat: tuple[float, float]) -> np.ndarray:
    """Invert :func:`_to_local_m`."""
    lon0, lat0 = np.radians(center_lonlat)
    return np.degrees(np.column_stack([
        lon0 + xy_m[:, 0] / (EARTH_RADIUS_M * np.cos(lat0)),
        lat0 + xy_m[:, 1] / EARTH_RADIUS_M,
    ]))
