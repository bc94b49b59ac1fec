"""A bad data file exits with status 4 and one line on stderr from ``simulate``, ``train`` and
``evaluate`` (``pedpnp.cli._errors``); ``evaluate`` takes Lightning's ``epoch=0-step=2.ckpt``."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser
from tests.helpers.nuscenes_fixture import LYFT_QUIRKS, MISSING_BLOB, write_tiny_nuscenes
from tests.helpers.runs import run_env

from pedpnp.cli.evaluate import quote_ckpt_arg


def _env(tmp_path: Path) -> dict[str, str]:
    env = run_env(tmp_path)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _run(tmp_path: Path, module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m module args``; stdout and stderr decoded without newline translation (a
    progress bar's carriage returns stay in its line)."""
    proc = subprocess.run(
        [sys.executable, "-m", module, *args, f"hydra.run.dir={tmp_path}/run_{module}"],
        cwd=tmp_path, env=_env(tmp_path), capture_output=True, timeout=300,
    )  # fmt: skip
    proc.stdout = proc.stdout.decode(errors="replace")
    proc.stderr = proc.stderr.decode(errors="replace")
    return proc


def _error_lines(stderr: str) -> list[str]:
    """stderr's lines without the progress bar's redraws (they start with a carriage return)."""
    return [ln for ln in stderr.split("\n") if ln.strip() and not ln.startswith("\r")]


def _assert_one_data_error(
    proc: subprocess.CompletedProcess, *parts: str, only: bool = True
) -> None:
    """Status 4, no traceback, stderr ends with the one ``data error:`` line naming ``parts``
    (and holds nothing else if ``only``: ``train`` prints Lightning's start-up notices first)."""
    assert proc.returncode == 4, proc.stderr[-3000:] + proc.stdout[-3000:]
    assert "Traceback" not in proc.stderr
    lines = _error_lines(proc.stderr)
    assert [ln for ln in lines if "data error" in ln] == lines[-1:], lines
    if only:
        assert len(lines) == 1, lines
    assert lines[-1].startswith("data error: "), lines
    for part in parts:
        assert part in lines[-1], (part, lines[-1])


def _missing_blob(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root, quirks=["missing_blob"])
    return str(root / MISSING_BLOB), "LiDAR file missing", "sample_data scene-0061_s1_lidar_4"


def _missing_table(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    (root / "v1.0-mini" / "instance.json").unlink()
    return str(root / "v1.0-mini" / "instance.json"), "nuScenes table missing"


def _malformed_table(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    (root / "v1.0-mini" / "sample.json").write_text('[{"token": "x",')
    return str(root / "v1.0-mini" / "sample.json"), "not valid JSON"


def _broken_map(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    path = root / "maps" / "expansion" / "singapore-onenorth.json"
    path.write_text(path.read_text()[: len(path.read_text()) // 2])  # cut mid-way
    return str(path), "not valid JSON (line"


def _map_without_polygons(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    path = root / "maps" / "expansion" / "singapore-onenorth.json"
    path.write_text(json.dumps({"node": [], "line": []}))
    return str(path), "map expansion lacks its 'polygon' list"


def _dangling_log(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    path = root / "v1.0-mini" / "scene.json"
    rows = json.loads(path.read_text())
    rows[0]["log_token"] = "log_gone"
    path.write_text(json.dumps(rows))
    return str(root / "v1.0-mini" / "log.json"), "'log_gone'", "scene scene-0061"


def _dangling_ego_pose(root: Path) -> tuple[str, ...]:
    write_tiny_nuscenes(root)
    path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    next(r for r in rows if r["token"] == "scene-0061_s2_lidar_0")["ego_pose_token"] = "ep_gone"
    path.write_text(json.dumps(rows))
    return str(root / "v1.0-mini" / "ego_pose.json"), "'ep_gone'", "scene-0061_s2_lidar_0"


BROKEN: dict[str, Callable[[Path], tuple[str, ...]]] = {
    "missing_blob": _missing_blob,
    "missing_table": _missing_table,
    "malformed_table": _malformed_table,
    "broken_map": _broken_map,
    "map_without_polygons": _map_without_polygons,
    "dangling_log": _dangling_log,
    "dangling_ego_pose": _dangling_ego_pose,
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_simulate_exits_4_with_one_line_naming_file_and_record(tmp_path, case):
    parts = BROKEN[case](tmp_path / "db")
    proc = _run(
        tmp_path, "pedpnp.simulate", "data=nuscenes", f"data.root={tmp_path}/db", "scale=smoke"
    )
    _assert_one_data_error(proc, *parts)


@pytest.mark.parametrize("case", ["missing_blob", "missing_table"])
def test_train_exits_4_with_one_line(tmp_path, case):
    """``missing_table`` fails in the datamodule's constructor, ``missing_blob`` in prepare_data."""
    parts = BROKEN[case](tmp_path / "db")
    proc = _run(
        tmp_path, "pedpnp.train", "data=nuscenes", f"data.root={tmp_path}/db", "scale=smoke",
        "logger=csv",
    )  # fmt: skip
    _assert_one_data_error(proc, *parts, only=False)


def test_simulate_reads_a_lyft_like_database(tmp_path):
    write_tiny_nuscenes(tmp_path / "db", quirks=LYFT_QUIRKS)
    proc = _run(
        tmp_path, "pedpnp.simulate", "data=nuscenes", f"data.root={tmp_path}/db", "scale=smoke",
        "data.pedestrian_categories=[pedestrian]", "report=true", f"png={tmp_path}/f.png",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    assert "fewer sweeps" in proc.stdout  # the dangling prev's one warning (logged)
    assert "match no category" not in proc.stdout


@pytest.mark.parametrize(
    "path", ["runs/x/checkpoints/epoch=5-step=348.ckpt", "a b/it's=1.ckpt", "C:\\x\\e=1.ckpt"]
)
def test_ckpt_paths_with_equals_signs_parse_back_unchanged(path):
    (arg,) = quote_ckpt_arg([f"ckpt={path}"])
    override = OverridesParser.create().parse_override(arg)
    assert override.key_or_group == "ckpt" and override.value() == path
    assert quote_ckpt_arg(["ckpt='q=1'", "scale=smoke"]) == ["ckpt='q=1'", "scale=smoke"]


@pytest.mark.slow
def test_evaluate_takes_a_lightning_checkpoint_name_and_exits_4_on_bad_data(tmp_path):
    common = ["scale=smoke", "trainer.enable_progress_bar=false"]
    train = subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *common, "trainer.max_epochs=1", "logger=csv",
         f"hydra.run.dir={tmp_path}/train"],
        cwd=tmp_path, env=_env(tmp_path), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    (ckpt,) = sorted((tmp_path / "train" / "checkpoints").glob("epoch=*-step=*.ckpt"))
    assert "=" in ckpt.name  # Lightning's own name, e.g. epoch=0-step=2.ckpt
    proc = _run(
        tmp_path, "pedpnp.evaluate", f"ckpt={ckpt}", *common, f"out_dir={tmp_path}/eval",
        "log_mlflow=false",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["split"] == "test" and Path(metrics["ckpt"]).name == ckpt.name
    parts = _missing_table(tmp_path / "db")
    bad = _run(
        tmp_path, "pedpnp.evaluate", f"ckpt={ckpt}", *common, "data=nuscenes",
        f"data.root={tmp_path}/db", "log_mlflow=false", f"out_dir={tmp_path}/eval_bad",
    )  # fmt: skip
    _assert_one_data_error(bad, *parts)
