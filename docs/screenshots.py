"""Regenerate the screenshots in docs/img/: a calibration's run page, the deployment's form, the report.

    .venv/bin/python docs/screenshots.py            # about 5 minutes on 2 cores

Builds the small twin city in a temporary folder, starts a Prefect server (with its UI) on a
free loopback port, the pool, two workers and the deployments from the twin's
configuration file (`make server pool workers deploy`), runs one calibration through the
deployment, takes the three screenshots with headless Chromium (Debian's `chromium`), and
stops everything (`make stop`). The PNGs are reduced to a 256-colour palette to stay small.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
OUT = ROOT / "docs" / "img"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make(target: str, env: dict, **variables: str) -> None:
    args = [f"{k}={v}" for k, v in variables.items()]
    subprocess.run(["make", "--no-print-directory", "-o", ".venv/.trajcal-installed", target, *args],
                   cwd=ROOT, env=env, check=True, timeout=600)


def screenshot(url: str, out: Path, *, width: int, height: int, wait_ms: int = 20000) -> Path:
    """Save Chromium's rendering of ``url`` (JavaScript given ``wait_ms`` to settle) as a small PNG."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        msg = "headless Chromium is needed: apt-get install -y chromium"
        raise SystemExit(msg)
    with tempfile.TemporaryDirectory() as profile:
        raw = Path(profile) / "shot.png"
        subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
                        f"--virtual-time-budget={wait_ms}", f"--screenshot={raw}", url],
                       check=True, timeout=180, capture_output=True)
        from PIL import Image

        Image.open(raw).convert("RGB").quantize(colors=256).save(out, optimize=True)
    print(f"{out}: {out.stat().st_size / 1000:.0f} kB")
    return out


def main() -> int:
    """Build a twin, run it, and take the screenshots; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", action="store_true", help="leave the temporary folder (the twin, the run)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="trajcal-screenshots-"))
    port = _free_port()
    # no promotional pop-up over the page
    env = dict(os.environ, PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT="false")
    env.pop("PREFECT_API_URL", None)
    ops = {"PREFECT_PORT": str(port), "PREFECT_DIR": str(work / "prefect")}
    try:
        subprocess.run([BIN / "trajcal", "twin", "--out", work / "city", "--preset", "small", "--city", "twin-small"],
                       check=True, env=env, timeout=600)
        config = work / "city" / "config.yaml"
        # short enough for a docs run: two SPSA iterations, no screening, a fixed number of zones
        import yaml

        settings = yaml.safe_load(config.read_text())
        settings["supply"].update({"max_iter": 2, "gain_replications": 1, "verify_replications": 1,
                                   "screening": {"enabled": False}})
        settings["zoning"]["n_zones"] = 8
        config.write_text(yaml.safe_dump(settings, sort_keys=False))
        _make("server", env, **ops)
        _make("pool", env, **ops)
        _make("deploy", env, TRAJCAL_CONFIG=str(config), **ops)
        _make("workers", env, **ops)
        api = f"http://127.0.0.1:{port}/api"
        client_env = env | {"PREFECT_API_URL": api, "PREFECT_HOME": ops["PREFECT_DIR"]}
        done = subprocess.run([BIN / "prefect", "deployment", "run", "trajcal-calibrate/trajcal-calibrate",
                               "--watch", "--watch-timeout", "1200"], env=client_env, capture_output=True,
                              text=True, timeout=1300, check=False)
        flow_run_id = done.stdout.split("UUID: ", 1)[1].split()[0]
        from prefect import get_client
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with temporary_settings({PREFECT_API_URL: api}), get_client(sync_client=True) as client:
            deployment_id = client.read_deployment_by_name("trajcal-calibrate/trajcal-calibrate").id
        ui = f"http://127.0.0.1:{port}/v2"  # the UI a user lands on from http://127.0.0.1:<port>
        OUT.mkdir(parents=True, exist_ok=True)
        screenshot(f"{ui}/runs/flow-run/{flow_run_id}", OUT / "run-page.png", width=1400, height=1100)
        screenshot(f"{ui}/deployments/deployment/{deployment_id}/run", OUT / "form.png", width=1400, height=1600)
        screenshot((work / "city" / "run" / "report.html").as_uri(), OUT / "report.png", width=1400, height=1800,
                   wait_ms=5000)
    finally:
        subprocess.run(["make", "--no-print-directory", "stop", *(f"{k}={v}" for k, v in ops.items())],
                       cwd=ROOT, env=env, timeout=180, check=False)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
