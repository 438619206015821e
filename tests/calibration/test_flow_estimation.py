"""Known-answer tests for the flow QP (program 2): analytic optima, bounds, lazy capacity rows, failures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp

import calibration.flow_estimation as flow_estimation
from calibration._errors import EstimationError, InputError
from calibration.assignment import IntervalSystem, build_interval_systems
from calibration.flow_estimation import FlowEstimate, estimate_flows, objective_terms
from calibration.rounding import round_path_flows

TIGHT = {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 100_000}


def two_path_system(
    *, capacity_c: float = np.inf, od_upper: float = 1000.0, count_a: float = 40.0
) -> IntervalSystem:
    """One OD pair, two paths over links a–c and b–c (both use c).

    x̃ = 100, G = (½, ½), link a counted at ``count_a`` with weight 1. With
    γ = ρ = 1 the objective is (S − 100)² + D²/2 + (y₀ − 40)², S = y₀ + y₁,
    D = y₀ − y₁; its stationary point is y = (320/7, 360/7).
    """
    return IntervalSystem(
        interval=1,
        begin_s=7 * 3600.0,
        end_s=10 * 3600.0,
        od_ids=np.array([0]),
        path_ids=np.array([0, 1]),
        edge_ids=np.array(["a", "b", "c"], dtype=object),
        od_path_incidence=sp.csr_matrix(np.array([[1.0, 1.0]])),
        link_path_incidence=sp.csr_matrix(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])),
        assignment_matrix=sp.csr_matrix(np.array([[0.5], [0.5]])),
        total_trips=100.0,
        od_prior=np.array([100.0]),
        link_count=np.array([count_a, 0.0, 0.0]),
        link_weight=np.array([1.0, 0.0, 0.0]),
        od_upper=np.array([od_upper]),
        path_upper=np.array([np.inf, np.inf]),
        link_capacity=np.array([np.inf, np.inf, capacity_c]),
    )


@pytest.mark.parametrize("formulation", ["lifted", "naive"])
def test_unconstrained_optimum_is_analytic(formulation):
    estimate = estimate_flows(two_path_system(), formulation=formulation, **TIGHT)

    np.testing.assert_allclose(estimate.path_flow, [320 / 7, 360 / 7], atol=1e-3)
    np.testing.assert_allclose(estimate.od_flow, [680 / 7], atol=1e-3)
    np.testing.assert_allclose(estimate.link_flow, [320 / 7, 360 / 7, 680 / 7], atol=1e-3)
    assert estimate.success and estimate.status == "solved"
    # Terms at the optimum: (S − 100)² = (20/7)², D²/2 = (40/7)²/2, (y₀ − 40)² = (40/7)².
    terms = estimate.objective
    assert terms.total_trips == pytest.approx((20 / 7) ** 2, rel=1e-4)
    assert terms.assignment == pytest.approx((40 / 7) ** 2 / 2, rel=1e-4)
    assert terms.link_count == pytest.approx((40 / 7) ** 2, rel=1e-4)
    assert terms.value == pytest.approx(terms.total_trips + terms.assignment + terms.link_count)


@pytest.mark.parametrize("formulation", ["lifted", "naive"])
def test_od_upper_bound_binds(formulation):
    # With S fixed at α = 80 the rest is D²/2 + (D/2)² → D = 0.
    estimate = estimate_flows(two_path_system(od_upper=80.0), formulation=formulation, **TIGHT)

    np.testing.assert_allclose(estimate.path_flow, [40.0, 40.0], atol=1e-3)


def test_lazy_capacity_row_is_added_and_binds():
    # C_c = 90 < 680/7: with S = 90, minimising D²/2 + ((90 + D)/2 − 40)² gives D = −10/3.
    expected = [130 / 3, 140 / 3]

    lazy = estimate_flows(two_path_system(capacity_c=90.0), **TIGHT)

    np.testing.assert_allclose(lazy.path_flow, expected, atol=1e-3)
    assert lazy.link_flow[2] <= 90.0 + 1e-3
    assert (lazy.rounds, lazy.capacity_rows_added) == (2, 1)
    report = lazy.history_frame()
    assert report["capacity_rows"].tolist() == [0, 1]
    assert report["max_capacity_excess_veh"].iloc[0] == pytest.approx(680 / 7 - 90, abs=1e-3)
    for options in ({"formulation": "naive"}, {"capacity_rows": "all"}):
        full = estimate_flows(two_path_system(capacity_c=90.0), **options, **TIGHT)
        np.testing.assert_allclose(full.path_flow, lazy.path_flow, atol=1e-3)
        assert full.rounds == 1


def test_without_counts_the_up_sampled_probes_are_returned():
    # x̃ = Σx̂ and y = Gx̂ zero every term: the warm start is an optimum and stays put.
    system = dataclasses.replace(two_path_system(), link_weight=np.zeros(3))

    estimate = estimate_flows(system)

    np.testing.assert_allclose(estimate.path_flow, [50.0, 50.0], atol=1e-6)
    assert estimate.objective.value == pytest.approx(0.0, abs=1e-8)


def test_objective_terms_match_formula():
    system = two_path_system()

    terms = objective_terms(system, np.array([30.0, 60.0]), gamma=2.0, rho=3.0)

    assert terms.total_trips == pytest.approx(100.0)
    assert terms.assignment == pytest.approx(2.0 * (15.0**2 + 15.0**2))
    assert terms.link_count == pytest.approx(3.0 * 10.0**2)


def test_negative_bound_is_rejected_naming_the_od():
    system = dataclasses.replace(two_path_system(), od_upper=np.array([-5.0]))

    with pytest.raises(InputError, match=r"interval 2 \(07:00-10:00\): α .* OD 0 is -5.0"):
        estimate_flows(system)


def test_non_convergence_raises_naming_interval_and_fix():
    with pytest.raises(EstimationError, match=r"interval 2 \(07:00-10:00\).*raise max_iter"):
        estimate_flows(two_path_system(), eps_abs=1e-12, eps_rel=1e-12, max_iter=3)


def test_infeasible_status_names_bounds_to_relax():
    # Program 2 with bounds >= 0 is feasible at y = 0, so this branch is reached
    # only through solver trouble; check the message it gives.
    expected = r"interval 2 .*relax the OD bound α.*path bound β.*capacity C"
    with pytest.raises(EstimationError, match=expected):
        flow_estimation._raise_for_status(two_path_system(), "primal infeasible", object(), 100)


def test_inaccurate_solve_warns_and_reports(monkeypatch):
    real_solve = flow_estimation._solve

    def inaccurate(*args, **kwargs):
        x, dual, _, iterations, run_time = real_solve(*args, **kwargs)
        return x, dual, "solved inaccurate", iterations, run_time

    monkeypatch.setattr(flow_estimation, "_solve", inaccurate)

    with pytest.warns(RuntimeWarning, match=r"interval 2 \(07:00-10:00\).*solved inaccurate"):
        estimate = estimate_flows(two_path_system())

    assert not estimate.success
    assert estimate.status == "solved inaccurate"
    assert estimate.path_flow.sum() > 0  # the flows are kept, not zeroed


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("gamma", -1.0),
        ("rho", float("nan")),
        ("formulation", "dense"),
        ("capacity_rows", "some"),
        ("max_iter", 0),
    ],
)
def test_bad_options_raise(option, value):
    with pytest.raises(InputError, match=option):
        estimate_flows(two_path_system(), **{option: value})


def random_system(
    *, n_od: int = 300, n_paths: int = 1200, n_links: int = 800, n_counted: int = 40, seed: int = 0
) -> IntervalSystem:
    """Return a random interval system.

    Paths of 10-20 links, counts that conflict with the probes and with capacity, about 3% of
    links over capacity under the prior.
    """
    rng = np.random.default_rng(seed)
    path_od = np.sort(np.concatenate([np.arange(n_od), rng.integers(0, n_od, n_paths - n_od)]))
    rows, cols = [], []
    for od in range(n_od):
        base = rng.choice(n_links, size=int(rng.integers(10, 21)), replace=False)
        for j in np.flatnonzero(path_od == od):
            links = base.copy()
            swap = rng.random(len(links)) < 0.3
            links[swap] = rng.integers(0, n_links, int(swap.sum()))
            links = np.unique(links)
            rows.extend(links)
            cols.extend([j] * len(links))
    omega = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_links, n_paths))
    used = np.flatnonzero(omega.getnnz(axis=1))
    omega = omega[used]
    phi = sp.csr_matrix((np.ones(n_paths), (path_od, np.arange(n_paths))), shape=(n_od, n_paths))

    probes = rng.poisson(rng.lognormal(0.0, 1.0, n_paths)).astype(float)
    probes_od = phi @ probes
    seen = probes_od > 0
    per_od = np.bincount(path_od, minlength=n_od)
    shares = np.where(seen[path_od], probes / np.where(seen, probes_od, 1.0)[path_od], 1.0 / per_od[path_od])
    assignment = sp.csr_matrix((shares, (np.arange(n_paths), path_od)), shape=(n_paths, n_od))
    od_prior = probes_od * 10.0
    prior_link = omega @ (assignment @ od_prior)

    counted = rng.choice(len(used), n_counted, replace=False)
    link_weight = np.zeros(len(used))
    link_weight[counted] = rng.uniform(0.5, 2.0, n_counted)
    link_count = np.where(link_weight > 0, prior_link * rng.uniform(0.5, 1.5, len(used)), 0.0)
    capacity = np.maximum(prior_link, 1.0) * rng.uniform(1.05, 3.0, len(used))
    tight = rng.random(len(used)) < 0.03
    capacity[tight] = np.maximum(prior_link[tight], 1.0) * 0.8
    # Five counts above capacity keep the optimum away from 0, so relative comparisons mean something.
    capacity[counted[:5]] = 0.8 * np.maximum(link_count[counted[:5]], 1.0)
    return IntervalSystem(
        interval=2,
        begin_s=10 * 3600.0,
        end_s=15 * 3600.0,
        od_ids=np.arange(n_od),
        path_ids=np.arange(n_paths),
        edge_ids=used.astype(str).astype(object),
        od_path_incidence=phi,
        link_path_incidence=omega,
        assignment_matrix=assignment,
        total_trips=float(od_prior.sum()),
        od_prior=od_prior,
        link_count=link_count,
        link_weight=link_weight,
        od_upper=3.0 * np.maximum(probes_od, 1.0) * 10.0,
        path_upper=np.full(n_paths, np.inf),
        link_capacity=capacity,
    )


def test_lifted_and_naive_agree_on_a_medium_instance():
    system = random_system()
    tolerances = {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 100_000}

    lifted = estimate_flows(system, **tolerances)
    naive = estimate_flows(system, formulation="naive", **tolerances)

    assert lifted.success and naive.success
    assert lifted.capacity_rows_added < len(system.edge_ids) == naive.capacity_rows_added
    assert lifted.objective.value > 1e3
    assert lifted.objective.value == pytest.approx(naive.objective.value, rel=1e-3)
    for estimate in (lifted, naive):
        assert (estimate.link_flow <= system.link_capacity * (1 + 1e-4) + 1e-3).all()
        assert (estimate.od_flow <= system.od_upper * (1 + 1e-4) + 1e-3).all()
        assert (estimate.path_flow >= 0).all()


def test_flows_are_aligned_and_consistent():
    system = random_system(n_od=60, n_paths=200, n_links=150, n_counted=10, seed=3)

    estimate = estimate_flows(system)

    assert isinstance(estimate, FlowEstimate)
    assert estimate.path_flow.shape == (200,)
    np.testing.assert_allclose(estimate.od_flow, system.od_path_incidence @ estimate.path_flow)
    np.testing.assert_allclose(estimate.link_flow, system.link_path_incidence @ estimate.path_flow)
    assert estimate.iterations == estimate.history_frame()["iterations"].sum()


def test_from_probe_trips_to_whole_vehicles():
    paths = pd.DataFrame(
        {
            "path_id": [0, 1, 2],
            "origin_zone": [1, 1, 2],
            "destination_zone": [2, 2, 1],
            "edges": [["a", "c"], ["b", "c"], ["d"]],
        }
    )
    od_pairs = pd.DataFrame({"od_id": [0, 1], "origin_zone": [1, 2], "destination_zone": [2, 1]})
    edges = pd.DataFrame({"lanes": [1, 1, 2, 1]}, index=["a", "b", "c", "d"])
    trips = pd.DataFrame(
        {
            "trip_id": range(7),
            "date": ["d1", "d1", "d1", "d2", "d2", "d2", "d2"],
            "depart_s": [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0],
            "path_id": [0, 1, 2, 0, 1, 2, 2],
        }
    )
    counts = pd.DataFrame({"edge_id": ["a"], "begin_s": [0.0], "end_s": [3600.0], "count": [30.0]})

    (system,) = build_interval_systems(
        trips, paths, od_pairs, counts, edges, intervals=[(0.0, 3600.0)], penetration_rate=0.1
    )
    estimate = estimate_flows(system)
    rounded = round_path_flows(estimate.path_flow, system.od_ids[system.path_od_index])

    assert system.total_trips == pytest.approx(35.0)
    assert rounded.vehicles.sum() == round(estimate.path_flow.sum())
    assert rounded.rounding_error.max_abs_path_veh < 1.0
