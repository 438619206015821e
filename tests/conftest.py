"""Shared fixtures: the bundled real network, small real demands, an isolated Prefect."""

from __future__ import annotations

import datetime as dt
import os
import random
import xml.etree.ElementTree as ET
from pathlib import Path

import pandas as pd
import pytest

from calibration.network import Network, bundled_network, read_network


@pytest.fixture(scope="session")
def adlershof_file() -> Path:
    return bundled_network()


@pytest.fixture(scope="session")
def adlershof(adlershof_file) -> Network:
    return read_network(adlershof_file)


def random_walk(network: Network, rng: random.Random, length: int) -> list[str]:
    """Return a connected edge sequence of up to ``length`` edges, from a random start."""
    edges = [e for e, succ in network.successors.items() if succ]
    route = [rng.choice(edges)]
    while len(route) < length:
        nxt = sorted(network.successors.get(route[-1], ()))
        nxt = [e for e in nxt if e not in route]
        if not nxt:
            break
        route.append(rng.choice(nxt))
    return route


@pytest.fixture()
def route_file_factory(adlershof, tmp_path):
    """Write a small SUMO route file of random connected routes; return its path."""

    def make(n_vehicles: int = 200, *, seed: int = 1, horizon_s: float = 1800.0, name="demand") -> Path:
        rng = random.Random(seed)
        root = ET.Element("routes")
        departs = sorted(rng.uniform(0, horizon_s) for _ in range(n_vehicles))
        for i, depart in enumerate(departs):
            v = ET.SubElement(root, "vehicle", id=f"v{i}", depart=f"{depart:.1f}")
            ET.SubElement(v, "route", edges=" ".join(random_walk(adlershof, rng, 12)))
        path = tmp_path / f"{name}.rou.xml"
        ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
        return path

    return make


@pytest.fixture()
def trips_frame(adlershof) -> pd.DataFrame:
    """A small valid trip table on Adlershof (contract columns only)."""
    rng = random.Random(7)
    rows = []
    for i in range(30):
        edges = random_walk(adlershof, rng, 6)
        depart = rng.uniform(6 * 3600, 20 * 3600)
        length = adlershof.edges.loc[edges, "length_m"].sum()
        duration = length / 8.0
        exits = list(depart + duration * (pd.Series(range(1, len(edges) + 1)) / len(edges)))
        rows.append({"trip_id": f"t{i}", "date": dt.date(2026, 11, 2 + i % 3), "depart_s": depart,
                     "arrival_s": depart + duration, "edges": edges, "exit_times_s": exits})
    return pd.DataFrame(rows)


@pytest.fixture()
def counts_frame(adlershof) -> pd.DataFrame:
    edges = list(adlershof.edges.index[:3])
    return pd.DataFrame({"edge_id": edges * 2, "begin_s": [25200.0] * 3 + [28800.0] * 3,
                         "end_s": [28800.0] * 3 + [32400.0] * 3, "count": [120.0, 80, 40, 100, 70, 30]})


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    """A throw-away Prefect database for the session (results are isolated per test by config)."""
    from prefect.testing.utilities import prefect_test_harness

    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"  # no network here
    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def small_twin(tmp_path_factory) -> Path:
    """The twin city at its small preset, built once per session with real SUMO."""
    from twincity.spec import TwinSpec
    from twincity.twin import build_twin

    out = tmp_path_factory.mktemp("twin-small")
    build_twin(TwinSpec.small(), out)
    return out


@pytest.fixture()
def small_twin_config(small_twin, tmp_path):
    """A RunConfig on the small twin with its own output and cache folders.

    It names no ``truth_dir``: the run treats the twin as a real city, without floors.
    """
    import json

    from calibration.config import RunConfig

    spec = json.loads((small_twin / "truth" / "parameters.json").read_text())["spec"]
    return RunConfig(
        trips=small_twin / "input" / "trips.parquet", counts=small_twin / "input" / "counts.parquet",
        network=small_twin / "input" / "network.net.xml", output_dir=tmp_path / "run",
        result_storage=tmp_path / "cache", penetration_rate=spec["penetration_rate"], seed=spec["seed"],
    )


@pytest.fixture(scope="session")
def uncached_tasks() -> set[str]:
    """The names of trajcal's tasks that run every time by design (checks, plans, run bookkeeping, UI artifacts).

    Writers (`tasks.writing.WriterTask`) are not among them: they come from the cache while
    their outputs are unchanged.
    """
    import importlib
    import pkgutil

    from prefect import Task
    from prefect.cache_policies import NO_CACHE

    import tasks
    from tasks.writing import WriterTask

    names = set()
    for module in pkgutil.iter_modules(tasks.__path__):
        for value in vars(importlib.import_module(f"tasks.{module.name}")).values():
            if isinstance(value, Task) and value.cache_policy is NO_CACHE and not isinstance(value, WriterTask):
                names.add(value.name)
    return names
