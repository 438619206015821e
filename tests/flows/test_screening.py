"""The parameter screening with real SUMO on the small twin: it keeps what moves the loss, drops what cannot."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from calibration import io
from calibration.config import ScreeningConfig, SimulationConfig, SupplyConfig
from calibration.supply import observed_travel_times

pytestmark = pytest.mark.sumo


@pytest.fixture()
def twin_day(small_twin, tmp_path):
    """The small twin's full-scale weekday (true demand of day 0) and its probes' observed travel times."""
    truth = pd.read_parquet(small_twin / "truth" / "trips.parquet")
    probes = truth[(truth["day"] == 0) & truth["is_probe"] & truth["arrived"]]
    observed = io.write_table(tmp_path / "observed.parquet", observed_travel_times(probes))
    return small_twin / "input" / "network.net.xml", small_twin / "truth" / "routes" / "day0.rou.xml", observed


def test_screening_keeps_the_signal_penalty_and_drops_what_cannot_act(prefect_harness, twin_day, tmp_path):
    from flows.supply import screen_supply

    net_file, routes, observed = twin_day
    # rerouting_period without rerouting devices (probability stays 0, not screened) and the
    # depart speed (meso gives a vehicle its segment's speed) cannot change a run
    screening = ScreeningConfig(parameters=["meso_tls_penalty", "rerouting_period", "depart_speed"],
                                noise_replicates=2)
    result = screen_supply.with_options(result_storage=tmp_path / "cache")(
        net_file, [routes], observed, SupplyConfig(screening=screening), SimulationConfig(), seed=3)
    table = result.report().set_index("parameter")
    assert result.nfev == 1 + 3 + 2
    assert result.kept == ("meso_tls_penalty",), table
    # not merely below the noise: exactly nothing, the same trips to the second
    assert table.loc["rerouting_period", "abs_effect_s2"] == 0.0
    assert table.loc["depart_speed", "abs_effect_s2"] == 0.0
    assert result.noise_s2 > 0 and table.loc["meso_tls_penalty", "abs_effect_s2"] > result.threshold_s2
    # the same loss SPSA minimises: the base run is SPSA's evaluation at its start point
    from calibration.supply import evaluate_parameters, screening_seed

    start = evaluate_parameters({}, net_file=net_file, route_files=[routes], observed=pd.read_parquet(observed),
                                seed=screening_seed(3, 0))
    assert result.losses[0] == start.loss


def test_screening_keeps_a_jam_headway_when_the_probes_show_queues(prefect_harness, twin_day, tmp_path):
    from flows.supply import screen_supply

    net_file, routes, observed = twin_day
    probes = pd.read_parquet(observed)
    # the slowest 5 % of the probe trips flagged slow, as cleaning's speed rule flags queued trips
    probes["slow"] = probes["observed_s"] >= probes["observed_s"].quantile(0.95)
    queued = io.write_table(tmp_path / "queued.parquet", probes)
    screening = ScreeningConfig(parameters=["rerouting_period", "meso_taujj"], noise_replicates=1, queue_share=0.02)
    result = screen_supply.with_options(result_storage=tmp_path / "cache")(
        net_file, [routes], queued, SupplyConfig(screening=screening), SimulationConfig(), seed=3)
    assert result.nfev == 1 + 2 + 1
    assert result.kept_regardless == ("meso_taujj",) and "meso_taujj" in result.kept
    assert result.kept_reason.startswith("the probes show queues: 5.")
    # rerouting_period cannot act without rerouting devices, and is not a queue parameter
    assert "rerouting_period" in result.dropped
    # without the rule the same runs (from the cache) are screened on their effects alone
    alone = screen_supply.with_options(result_storage=tmp_path / "cache")(
        net_file, [routes], queued, SupplyConfig(screening=screening.model_copy(update={"queue_share": None})),
        SimulationConfig(), seed=3)
    assert alone.kept_regardless == () and np.array_equal(alone.losses, result.losses)
