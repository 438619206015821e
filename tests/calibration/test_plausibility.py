"""The probes' implied penetration rate: a counted link or interval far off is named, the rest not."""

from __future__ import annotations

import pytest

from calibration import io
from calibration.config import PAPER_INTERVALS_H
from calibration.plausibility import check_penetration
from calibration.report import penetration_html

pytestmark = pytest.mark.sumo  # on the small twin, simulated once per session

INTERVALS_S = [(b * 3600.0, e * 3600.0) for b, e in PAPER_INTERVALS_H]


@pytest.fixture(scope="module")
def twin(small_twin):
    import json

    rate = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]["penetration_rate"]
    trips = io.read_trips(small_twin / "input" / "trips.parquet")
    counts = io.read_counts(small_twin / "input" / "counts.parquet")
    return trips, counts, [rate] * len(INTERVALS_S)


def test_the_twin_probes_agree_with_its_counts(twin):
    trips, counts, rates = twin
    check = check_penetration(trips, counts, rates, INTERVALS_S)
    assert check.warnings == []
    assert len(check.links) == counts["edge_id"].nunique()
    # the twin draws its probes uniformly: every well-observed link's implied rate is near the true one
    busy = check.links[check.links["probe_entries"] >= 20]
    assert len(busy) >= 8 and busy["ratio"].between(0.7, 1.4).all(), busy
    assert check.intervals["ratio"].between(0.7, 1.4).all()


def test_a_link_counted_ten_times_too_high_is_named(twin):
    trips, counts, rates = twin
    edge = counts.groupby("edge_id")["count"].sum().idxmax()
    counts = counts.assign(count=counts["count"].where(counts["edge_id"] != edge, counts["count"] * 10))
    check = check_penetration(trips, counts, rates, INTERVALS_S)
    assert list(check.links.loc[check.links["flagged"], "edge_id"]) == [edge]
    assert len(check.warnings) == 1 and f"counted link {edge}" in check.warnings[0]
    assert "less than the configured penetration_rate" in check.warnings[0]
    html = penetration_html(check)
    assert f"<li>counted link {edge}" in html


def test_counts_a_thousand_times_too_high_name_every_link(twin):
    trips, counts, rates = twin
    check = check_penetration(trips, counts.assign(count=counts["count"] * 1000), rates, INTERVALS_S)
    assert check.links["flagged"].all()
    assert len([w for w in check.warnings if w.startswith("counted link")]) == len(check.links)
    assert all("less than the configured" in w for w in check.warnings if w.startswith("counted link"))


def test_an_interval_whose_probe_share_is_far_from_the_rest_is_named(twin):
    trips, counts, rates = twin
    pm = (counts["begin_s"] >= 15 * 3600) & (counts["end_s"] <= 19 * 3600)
    check = check_penetration(trips, counts.assign(count=counts["count"].where(~pm, counts["count"] * 10)),
                              rates, INTERVALS_S)
    flagged = check.intervals.loc[check.intervals["flagged"], "label"]
    assert list(flagged) == ["15:00-19:00"]
    assert any(w.startswith("interval 15:00-19:00") for w in check.warnings)
