"""The MLflow UI as a user sees it (``make mlflow-ui``): a finished sweep's parent run lists its
children, each with metrics, params and figures, and the runs-comparison page renders.

One tiny sweep (two FCN seeds, one epoch, ``scale=smoke``) goes into a temporary store; ``mlflow
ui`` serves it on a free local port; the REST API the web app reads is checked, then headless
Chromium screenshots the compare page (skipped when no Chromium is installed). Set
``PEDPNP_SCREENSHOT_OUT=docs/mlflow_compare.png`` to keep the screenshot.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from tests.helpers.runs import run_env

pytestmark = pytest.mark.slow  # about 1 min: two one-epoch smoke trainings, a server, a browser

SEEDS = ("0", "1")
SWEEP = [
    "scale=smoke",
    f"seed={','.join(SEEDS)}",
    "model=fcn",
    "trainer.max_epochs=1",
    "metrics.figures_every_n_epochs=0",  # figures on the last (only) validation epoch
    "trainer.enable_progress_bar=false",
]
FIGURES = {"bev_00.png", "pr_agg.png", "pr_scene.png", "reliability.png"}
CHROMIUM = next(
    (b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None
)
# No phoning home from the server or the trainings.
QUIET = {"MLFLOW_DISABLE_TELEMETRY": "true", "DO_NOT_TRACK": "true"}


@dataclass
class Ui:
    url: str  # http://127.0.0.1:<port>
    root: Path  # the store: mlflow.db and mlartifacts/

    def get(self, route: str, **query: str) -> dict:
        with urllib.request.urlopen(f"{self.url}{route}?{urllib.parse.urlencode(query)}") as r:
            return json.load(r)

    def post(self, route: str, body: dict) -> dict:
        req = urllib.request.Request(
            f"{self.url}{route}",
            data=json.dumps(body).encode(),
            headers={"Content-Type": "application/json"},
        )
        with urllib.request.urlopen(req) as r:
            return json.load(r)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep(root: Path) -> None:
    """``python -m pedpnp.train -m <SWEEP>`` with the store in ``root`` (PEDPNP_MLFLOW_DIR)."""
    env = run_env(root, **QUIET)
    proc = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", "-m", *SWEEP],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.fixture(scope="module")
def ui(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Ui]:
    """A finished sweep in a temporary store, served by ``mlflow ui`` until the module ends."""
    root = tmp_path_factory.mktemp("mlflow_ui")
    _sweep(root)
    port = _free_port()
    log = open(root / "mlflow_ui.log", "w")  # noqa: SIM115 (closed in finally)
    server = subprocess.Popen(
        [
            *(sys.executable, "-m", "mlflow", "ui"),
            *("--backend-store-uri", f"sqlite:///{root}/mlflow.db"),
            *("--host", "127.0.0.1", "--port", str(port), "--workers", "1"),
        ],
        cwd=root,
        env=dict(os.environ, **QUIET),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: the uvicorn workers go with it
    )
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while True:
            assert server.poll() is None, (root / "mlflow_ui.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "mlflow ui not up after 120 s"
            time.sleep(0.5)
        yield Ui(url, root)
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGTERM)
            try:
                server.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
                server.wait()
        log.close()


def _sweep_runs(ui: Ui) -> tuple[str, dict, list[dict]]:
    """(experiment id, parent run, child runs) as the UI's REST API lists them."""
    experiments = ui.post("/api/2.0/mlflow/experiments/search", {"max_results": 100})
    (exp,) = [e for e in experiments["experiments"] if e["name"] == "pedpnp"]
    runs = ui.post(
        "/api/2.0/mlflow/runs/search",
        {"experiment_ids": [exp["experiment_id"]], "max_results": 100},
    )["runs"]
    for run in runs:  # key/value lists into dicts
        run["tags"] = {t["key"]: t["value"] for t in run["data"].get("tags", [])}
        run["params"] = {p["key"]: p["value"] for p in run["data"].get("params", [])}
        run["metrics"] = {m["key"]: m["value"] for m in run["data"].get("metrics", [])}
    (parent,) = [r for r in runs if r["tags"].get("kind") == "sweep-parent"]
    pid = parent["info"]["run_id"]
    children = [r for r in runs if r["tags"].get("mlflow.parentRunId") == pid]
    assert len(children) == len(runs) - 1 == len(SEEDS)  # every job's run nests under the parent
    return exp["experiment_id"], parent, children


def test_parent_run_lists_children_with_metrics_params_and_figures(ui: Ui):
    _, parent, children = _sweep_runs(ui)
    assert parent["info"]["status"] == "FINISHED"
    assert f"seed={','.join(SEEDS)}" in parent["params"]["overrides"].split()  # the sweep's command
    assert sorted(r["tags"]["seed"] for r in children) == list(SEEDS)
    for child in children:
        run_id = child["info"]["run_id"]
        assert child["info"]["status"] == "FINISHED"
        assert child["tags"]["model"] == "fcn" and child["tags"]["scale"] == "smoke"
        assert {"val/scene_avg_map", "test/scene_avg_map"} <= child["metrics"].keys()
        assert child["params"]  # the flattened config
        epochs = ui.get("/api/2.0/mlflow/artifacts/list", run_id=run_id, path="figures/val")
        (epoch,) = [f["path"] for f in epochs["files"] if f["is_dir"]]  # the one val epoch
        files = ui.get("/api/2.0/mlflow/artifacts/list", run_id=run_id, path=epoch)["files"]
        names = {Path(f["path"]).name for f in files if f["file_size"] > 0}
        assert names >= FIGURES, names
        # what the artifact viewer fetches: a real PNG
        query = urllib.parse.urlencode({"run_id": run_id, "path": f"{epoch}/pr_agg.png"})
        with urllib.request.urlopen(f"{ui.url}/get-artifact?{query}") as r:
            assert r.read(8) == b"\x89PNG\r\n\x1a\n"


def _chromium(url: str, *args: str, profile: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            *(CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars"),
            *("--window-size=1600,1000", "--virtual-time-budget=15000"),
            f"--user-data-dir={profile}",
            *args,
            url,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (apt-get install chromium)")
def test_compare_page_renders(ui: Ui):
    from PIL import Image

    exp_id, _, children = _sweep_runs(ui)
    ids = sorted(r["info"]["run_id"] for r in children)
    # MLflow 3's route: Routes.getCompareRunPageRoute(runUuids, experimentIds)
    query = urllib.parse.urlencode({"runs": json.dumps(ids), "experiments": json.dumps([exp_id])})
    url = f"{ui.url}/#/compare-runs?{query}"
    profile = ui.root / "chromium"

    dom = _chromium(url, "--dump-dom", profile=profile)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert f"Comparing {len(ids)} Runs" in dom.stdout  # the app rendered, not its loading page
    assert all(i in dom.stdout for i in ids)

    shot = ui.root / "compare.png"
    proc = _chromium(url, f"--screenshot={shot}", profile=profile)
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    with Image.open(shot) as img:
        assert img.size == (1600, 1000)
        colours = img.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 50  # text, plot and links: not a blank page
    top = max(count for count, _ in colours)
    assert top < 0.95 * 1600 * 1000  # no single colour fills the page

    if out := os.environ.get("PEDPNP_SCREENSHOT_OUT"):
        with Image.open(shot) as img:
            img.save(out, optimize=True)
