"""A killed or pre-empted run continues from its last checkpoint, in the same MLflow run, and ends
exactly where an uninterrupted run ends (CPU, same seed): weights, optimiser state, global step,
test metrics, and the per-step training losses (which include scheduled sampling's draws). Also
when MLflow was unreachable from the start (resumed from the folder, imported later); a second
live process is kept out of a run's folder; resuming a finished run changes nothing."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch
from tests.helpers.runs import run_env

from pedpnp.runs.logger import OFFLINE_LOG
from pedpnp.runs.resume import (
    CONFIG_HASH_TAG,
    OUT_DIR_TAG,
    RUN_LOCK,
    RUN_RECORD,
    ResumeError,
    find_resume,
)

# 4 batches per epoch, a checkpoint every step, scheduled sampling moving every step
# (scale=smoke: warmup 1, step_every 1), so a kill lands mid-epoch with random draws in play.
ARGS = [
    "scale=smoke",
    "trainer.max_epochs=2",
    "data.splits.train=[0,4]",
    "ckpt_every_n_steps=1",
    "curriculum=paper",
    "trainer.enable_progress_bar=false",
]


def _env(root: Path, cache: Path) -> dict[str, str]:
    return run_env(root, cache)


def _train(
    root: Path, cache: Path, *extra: str, timeout: float = 300
) -> subprocess.CompletedProcess:
    root.mkdir(parents=True, exist_ok=True)
    return subprocess.run(
        [sys.executable, "-m", "pedpnp.train", *ARGS, *extra],
        cwd=root,
        env=_env(root, cache),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,  # Hydra logs to stdout, Lightning to stderr
        text=True,
        timeout=timeout,
    )


def _start(root: Path, cache: Path, *extra: str) -> subprocess.Popen:
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "first.log", "w") as log:  # a file: a full pipe would block the child
        return subprocess.Popen(
            [sys.executable, "-m", "pedpnp.train", *ARGS, *extra],
            cwd=root,
            env=_env(root, cache),
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def _wait_for(pattern: str, root: Path, proc: subprocess.Popen, timeout: float = 240) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        hits = sorted(root.glob(pattern))
        if hits:
            return hits[0]
        if proc.poll() is not None:
            raise AssertionError(f"run ended (rc {proc.returncode}) before {pattern}")
        time.sleep(0.05)
    raise AssertionError(f"no {pattern} after {timeout} s")


def _numbers(path: Path) -> dict[str, float]:
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if isinstance(v, float | int) and not isinstance(v, bool)}


def _assert_same_metrics(a: Path, b: Path) -> float:
    ma, mb = _numbers(a), _numbers(b)
    assert ma.keys() == mb.keys() and len(ma) > 20
    worst = 0.0
    for key, va in ma.items():
        vb = mb[key]
        if math.isnan(va) or math.isnan(vb):
            assert math.isnan(va) and math.isnan(vb), key
            continue
        worst = max(worst, abs(va - vb))
        assert abs(va - vb) <= 1e-6, (key, va, vb)
    return worst


def _assert_same_state(a: Path, b: Path) -> int:
    ca = torch.load(a, map_location="cpu", weights_only=True)
    cb = torch.load(b, map_location="cpu", weights_only=True)
    assert ca["global_step"] == cb["global_step"] and ca["epoch"] == cb["epoch"]
    for key, value in ca["state_dict"].items():
        other = cb["state_dict"][key]  # NaN == NaN: the operating point may be none yet
        assert torch.equal(value.isnan(), other.isnan()), key
        assert torch.equal(value.nan_to_num(), other.nan_to_num()), key
    sa, sb = ca["optimizer_states"][0]["state"], cb["optimizer_states"][0]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa[i][name], sb[i][name]), (i, name)
    return int(ca["global_step"])


def _losses(root: Path) -> tuple[str, dict[int, set[float]]]:
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    runs = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert len(runs) == 1, [r.info.run_id for r in runs]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.params["seed"] == "0" and run.data.tags["seed"] == "0"  # seed logged
    history: dict[int, set[float]] = {}
    for m in client.get_metric_history(run.info.run_id, "train/loss"):
        history.setdefault(m.step, set()).add(round(m.value, 9))
    return run.info.run_id, history


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, cache: Path) -> Path:
    """An uninterrupted run; returns its output folder."""
    root = tmp_path_factory.mktemp("reference")
    proc = _train(root, cache, f"hydra.run.dir={root}/run")
    assert proc.returncode == 0, proc.stdout[-4000:]
    return root / "run"


@pytest.mark.slow  # about 60 s alone, 140 s on a loaded 2-core machine: three runs
def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path, cache, reference):
    proc = _start(tmp_path, cache)
    last = _wait_for("outputs/*/checkpoints/last.ckpt", tmp_path, proc)
    proc.kill()  # SIGKILL: no handler runs
    proc.wait(timeout=30)
    out_dir = last.parents[1]
    killed_at = torch.load(last, map_location="cpu", weights_only=True)["global_step"]
    assert 1 <= killed_at < 7  # mid-run
    assert not (out_dir / "metrics.json").exists()

    resumed = _train(tmp_path, cache, "resume=true")
    assert resumed.returncode == 0, resumed.stdout[-4000:]
    assert "resuming MLflow run" in resumed.stdout
    steps = _assert_same_state(
        out_dir / "checkpoints" / "last.ckpt", reference / "checkpoints" / "last.ckpt"
    )
    assert (
        steps
        == torch.load(reference / "checkpoints" / "last.ckpt", weights_only=True)["global_step"]
    )
    worst = _assert_same_metrics(out_dir / "metrics.json", reference / "metrics.json")
    print(f"killed at step {killed_at}; max |metric difference| {worst:.2e}")
    run_id, history = _losses(tmp_path)
    assert json.loads((out_dir / "metrics.json").read_text())["run_id"] == run_id
    _, ref_history = _losses(reference.parent)
    assert sorted(ref_history) == list(range(8))  # 2 epochs x 4 batches
    # every step's loss in the one run, a step checkpointed before it was logged included
    assert sorted(history) == list(range(8))
    for step, values in history.items():  # a re-run step logs the same value again
        assert values == ref_history[step], step


@pytest.mark.slow  # about 45 s: two more runs
def test_sigterm_saves_exits_143_and_resumes(tmp_path, cache, reference):
    out = tmp_path / "run"  # a fixed output folder, as the DVC stage runs train
    proc = _start(tmp_path, cache, f"hydra.run.dir={out}")
    _wait_for("run/checkpoints/last.ckpt", tmp_path, proc)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)
    err = (tmp_path / "first.log").read_text()
    assert proc.returncode == 143, err[-3000:]
    assert "SIGTERM: stopped at global step" in err and "resume=true" in err
    saved = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert 1 <= saved["global_step"] < 8
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    (run,) = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert run.info.status == "FAILED"  # until resumed

    resumed = _train(tmp_path, cache, f"hydra.run.dir={out}", "resume=true")
    assert resumed.returncode == 0, resumed.stdout[-4000:]
    _assert_same_state(out / "checkpoints" / "last.ckpt", reference / "checkpoints" / "last.ckpt")
    _assert_same_metrics(out / "metrics.json", reference / "metrics.json")
    run_id, _ = _losses(tmp_path)
    assert run_id == run.info.run_id


@pytest.mark.slow  # about 45 s: two more runs
def test_ctrl_c_marks_the_run_killed_and_resumes_to_the_same_end(tmp_path, cache, reference):
    """k08: SIGINT (Ctrl-C) mid-epoch. Lightning shuts down gracefully (no checkpoint of its
    own); exit status 130 with one warning, the run record says ``killed`` and the MLflow run
    KILLED, the lock is released; the
    same command plus ``resume=true`` continues from ``last.ckpt`` in the same MLflow run and
    ends with the uninterrupted run's weights, optimiser state and test metrics."""
    out = tmp_path / "run"
    proc = _start(tmp_path, cache, f"hydra.run.dir={out}")
    _wait_for_step(out / "checkpoints" / "last.ckpt", 2, proc)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    said = (tmp_path / "first.log").read_text()
    assert proc.returncode == 130, said[-3000:]  # the shell's 128 + SIGINT
    assert "Ctrl-C: stopped at global step" in said and "resume=true" in said, said[-3000:]
    assert "Traceback" not in said, said[-3000:]
    assert json.loads((out / RUN_RECORD).read_text())["status"] == "killed"
    assert not (out / RUN_LOCK).exists() and not (out / "metrics.json").exists()
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    (run,) = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    assert run.info.status == "KILLED"

    resumed = _train(tmp_path, cache, f"hydra.run.dir={out}", "resume=true")
    assert resumed.returncode == 0, resumed.stdout[-4000:]
    _assert_same_state(out / "checkpoints" / "last.ckpt", reference / "checkpoints" / "last.ckpt")
    _assert_same_metrics(out / "metrics.json", reference / "metrics.json")
    run_id, history = _losses(tmp_path)
    assert run_id == run.info.run_id and all(len(v) == 1 for v in history.values())


def test_resume_without_an_earlier_run_is_refused(tmp_path):
    out = tmp_path / "run"  # its siblings (other runs of the config) are this test's own
    out.mkdir()
    with pytest.raises(
        ResumeError, match=r"no run of this config \(hash abc\).*without resume=true"
    ):
        find_resume("abc", out, f"sqlite:///{tmp_path}/mlflow.db", "pedpnp")
    # a fixed output folder recording another config is not resumed either
    (out / RUN_RECORD).write_text(json.dumps({"run_id": "r1", "config_hash": "other"}))
    with pytest.raises(ResumeError):
        find_resume("abc", out, f"sqlite:///{tmp_path}/mlflow.db", "pedpnp")
    (out / RUN_RECORD).write_text(json.dumps({"run_id": "r1", "config_hash": "abc"}))
    assert find_resume("abc", out, "sqlite:////nonexistent/x.db", "pedpnp") == ("r1", out)
    # a run that started while MLflow was unreachable has no run id: its folder is enough
    (out / RUN_RECORD).write_text(json.dumps({"run_id": None, "config_hash": "abc"}))
    assert find_resume("abc", out, "sqlite:////nonexistent/x.db", "pedpnp") == (None, out)


def test_resume_finds_the_newest_run_of_the_config_in_mlflow(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("pedpnp", artifact_location=str(tmp_path / "art"))
    ids = []
    for where, h in (("old", "abc"), ("other", "xyz"), ("new", "abc")):
        tags = {CONFIG_HASH_TAG: h, OUT_DIR_TAG: str(tmp_path / where)}
        ids.append(client.create_run(exp, tags=tags).info.run_id)
        time.sleep(0.01)  # distinct start times
    assert find_resume("abc", tmp_path / "cwd", uri, "pedpnp") == (ids[2], tmp_path / "new")
    assert find_resume("xyz", tmp_path / "cwd", uri, "pedpnp") == (ids[1], tmp_path / "other")


@pytest.mark.slow  # about 25 s: one more run
def test_two_runs_with_the_same_seed_give_identical_metrics(tmp_path_factory, cache, reference):
    root = tmp_path_factory.mktemp("again")
    proc = _train(root, cache, f"hydra.run.dir={root}/run")
    assert proc.returncode == 0, proc.stdout[-4000:]
    _assert_same_state(
        root / "run" / "checkpoints" / "last.ckpt", reference / "checkpoints" / "last.ckpt"
    )
    assert _assert_same_metrics(root / "run" / "metrics.json", reference / "metrics.json") == 0.0


def _rows(uri: str) -> dict[str, dict[str, int]]:
    """``{run id: {metric: values logged}}`` of the experiment."""
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("pedpnp")
    runs = client.search_runs([exp.experiment_id]) if exp is not None else []
    return {
        r.info.run_id: {k: len(client.get_metric_history(r.info.run_id, k)) for k in r.data.metrics}
        for r in runs
    }


def _step(ckpt: Path) -> int:
    try:
        return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])
    except (OSError, RuntimeError, EOFError):  # not there yet
        return -1


def _wait_for_step(ckpt: Path, step: int, proc: subprocess.Popen, timeout: float = 240) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (now := _step(ckpt)) >= step:
            return now
        if proc.poll() is not None:
            raise AssertionError(f"run ended (rc {proc.returncode}) before step {step}")
        time.sleep(0.05)
    raise AssertionError(f"{ckpt} not at step {step} after {timeout} s")


@pytest.mark.slow  # about 90 s on a loaded 2-core machine: three partial runs, imports, evaluate
def test_mlflow_down_from_the_start_kill_resume_from_the_folder_then_import(
    tmp_path, cache, reference
):
    """The review's m04: a run started while MLflow is unreachable, SIGKILLed, is resumed from its
    folder (while MLflow is still down, and again once it is back: it goes on with its offline
    log), ends exactly as an uninterrupted run, and the import brings the whole run into one
    MLflow run, checkpoints included, that ``evaluate ckpt=<run id>`` can use; twice changes
    nothing."""
    ml = tmp_path / "ml"
    ml.write_text("")  # the store's folder is a file: MLflow cannot open it
    env = {**_env(tmp_path, cache), "PEDPNP_MLFLOW_DIR": str(ml)}

    def start(*extra: str, log: str) -> subprocess.Popen:
        with open(tmp_path / log, "w") as fh:
            return subprocess.Popen(
                [sys.executable, "-m", "pedpnp.train", *ARGS, *extra],
                cwd=tmp_path, env=env, stdout=fh, stderr=subprocess.STDOUT,
            )  # fmt: skip

    first = start(log="first.log")
    last = _wait_for("outputs/*/checkpoints/last.ckpt", tmp_path, first)
    first.kill()
    first.wait(timeout=30)
    out_dir = last.parents[1]
    assert "MLflow unreachable" in (tmp_path / "first.log").read_text()
    record = json.loads((out_dir / RUN_RECORD).read_text())
    assert record["run_id"] is None and record["checkpoint"] == str(last.resolve())
    assert record["config_hash"] and record["out_dir"] == str(out_dir.resolve())
    assert (out_dir / RUN_LOCK).exists()  # a SIGKILL leaves its lock: taken over below
    killed_at = _step(last)
    assert 1 <= killed_at < 6

    # resume while MLflow is still down, without naming the folder: found beside the new one
    second = start("resume=true", log="second.log")
    _wait_for_step(last, killed_at + 2, second)
    second.kill()
    second.wait(timeout=30)
    text = (tmp_path / "second.log").read_text()
    assert f"resuming the run in {out_dir} from its folder" in text, text[-3000:]
    assert "taking over the stale lock" in text

    ml.unlink()  # MLflow is back; the run still has no MLflow run: it stays offline
    ml.mkdir()
    third = _run_cmd(tmp_path, env, "-m", "pedpnp.train", *ARGS, f"hydra.run.dir={out_dir}",
                     "resume=true")  # fmt: skip
    assert third.returncode == 0, third.stdout[-4000:]
    assert "has no MLflow run yet" in third.stdout
    assert not any(_rows(f"sqlite:///{ml}/mlflow.db").values())  # nothing logged online
    _assert_same_state(
        out_dir / "checkpoints" / "last.ckpt", reference / "checkpoints" / "last.ckpt"
    )
    _assert_same_metrics(out_dir / "metrics.json", reference / "metrics.json")
    assert not (out_dir / RUN_LOCK).exists()
    assert json.loads((out_dir / RUN_RECORD).read_text())["status"] == "finished"
    assert (out_dir / OFFLINE_LOG).is_file()

    imported = _run_cmd(tmp_path, env, "-m", "pedpnp.cli.mlflow_import", str(out_dir))
    assert imported.returncode == 0, imported.stdout
    run_id, history = _losses(ml)  # one run, FINISHED, seed logged
    _, ref_history = _losses(reference.parent)
    assert sorted(history) == list(range(8))
    for step, values in history.items():
        assert values == ref_history[step], step
    assert json.loads((out_dir / RUN_RECORD).read_text())["run_id"] == run_id
    rows = _rows(f"sqlite:///{ml}/mlflow.db")
    again = _run_cmd(tmp_path, env, "-m", "pedpnp.cli.mlflow_import", str(out_dir))
    assert again.returncode == 0 and "0 metric values" in again.stdout, again.stdout
    assert _rows(f"sqlite:///{ml}/mlflow.db") == rows  # the same run, nothing doubled

    evaluated = _run_cmd(tmp_path, env, "-m", "pedpnp.evaluate", "scale=smoke",
                         f"ckpt={run_id}", "log_mlflow=false", f"hydra.run.dir={tmp_path}/eval")  # fmt: skip
    assert evaluated.returncode == 0, evaluated.stdout[-4000:]
    assert (tmp_path / "eval" / "metrics.json").is_file()


def _run_cmd(root: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], cwd=root, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, timeout=300,
    )  # fmt: skip


def test_a_second_live_process_in_the_run_folder_is_refused(tmp_path, cache):
    """The review's k09: ``resume=true`` while the run is still training used to train a second
    time into the same folder and MLflow run. Now: exit 2, one line on stderr naming the folder
    and the PID, and nothing touched; the first run goes on (here: stopped by SIGTERM)."""
    out = tmp_path / "run"
    args = [a for a in ARGS if not a.startswith("trainer.max_epochs")]
    args += ["trainer.max_epochs=50", f"hydra.run.dir={out}"]  # still training when asked
    with open(tmp_path / "first.log", "w") as log:
        first = subprocess.Popen(
            [sys.executable, "-m", "pedpnp.train", *args], cwd=tmp_path,
            env=_env(tmp_path, cache), stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        _wait_for("run/checkpoints/last.ckpt", tmp_path, first)
        record = (out / RUN_RECORD).read_text()
        before = _rows(f"sqlite:///{tmp_path}/mlflow.db")
        second = subprocess.run(
            [sys.executable, "-m", "pedpnp.train", *args, "resume=true"], cwd=tmp_path,
            env=_env(tmp_path, cache), capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert first.poll() is None, "the first run ended before the second was refused"
        assert second.returncode == 2, second.stdout[-3000:] + second.stderr[-3000:]
        lines = [x for x in second.stderr.splitlines() if x.strip()]
        assert len(lines) == 1, second.stderr
        assert str(out) in lines[0] and f"PID {first.pid}" in lines[0], lines[0]
        assert (out / RUN_RECORD).read_text() == record  # the record is the first run's
        (run_id,) = before
        after = _rows(f"sqlite:///{tmp_path}/mlflow.db")
        assert list(after) == [run_id]  # no second run
        client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
        assert client.get_run(run_id).info.status == "RUNNING"
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=120)
    assert first.returncode == 143
    assert not (out / RUN_LOCK).exists()  # released on the way out


def test_resuming_a_finished_run_says_so_and_changes_nothing(cache, reference):
    """The review's k10: ``resume=true`` of a finished run used to re-test it and log every test
    metric a second time. Now: one line naming the metrics, exit 0, nothing tested or logged."""
    root = reference.parent
    uri = f"sqlite:///{root}/mlflow.db"
    before = _rows(uri)
    files = {p.name: p.read_bytes() for p in (reference / "metrics.json", reference / "model.ckpt")}
    record = (reference / RUN_RECORD).read_text()
    t0 = time.monotonic()
    proc = _train(root, cache, f"hydra.run.dir={reference}", "resume=true")
    assert proc.returncode == 0, proc.stdout[-4000:]
    said = [x for x in proc.stdout.splitlines() if "is finished" in x]
    assert len(said) == 1 and str(reference / "metrics.json") in said[0], proc.stdout[-3000:]
    assert "Testing" not in proc.stdout and "resuming" not in proc.stdout
    assert _rows(uri) == before  # no metric logged again, no run added
    client = mlflow.MlflowClient(tracking_uri=uri)
    (run_id,) = before
    assert client.get_run(run_id).info.status == "FINISHED"
    assert {n: (reference / n).read_bytes() for n in files} == files
    assert (reference / RUN_RECORD).read_text() == record
    assert not (reference / RUN_LOCK).exists()
    print(f"finished-run resume took {time.monotonic() - t0:.1f} s")


#: ``python -c`` with this: ``pedpnp.train`` with one more callback, which SIGKILLs the process
#: at its first test batch (a deterministic "kill during test", as test_failures.py injects).
KILL_IN_TEST = (
    "import os, signal, sys\n"
    "import lightning as L\n"
    "import pedpnp.cli.train as t\n"
    "class KillInTest(L.Callback):\n"
    "    def on_test_batch_start(self, *args, **kwargs):\n"
    "        os.kill(os.getpid(), signal.SIGKILL)\n"
    "make = t.make_callbacks\n"
    "t.make_callbacks = lambda cfg: [*make(cfg), KillInTest()]\n"
    "sys.argv = ['train', *sys.argv[1:]]\n"
    "t.cli()\n"
)
SMOKE = ["scale=smoke", "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]


def _smoke(root: Path, cache: Path, *extra: str, code: str | None = None):
    head = [sys.executable, "-c", code] if code else [sys.executable, "-m", "pedpnp.train"]
    return subprocess.run(
        [*head, *SMOKE, *extra], cwd=root, env=run_env(root, cache, OMP_NUM_THREADS="1"),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def _status(root: Path) -> str:
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    (run,) = client.search_runs([client.get_experiment_by_name("pedpnp").experiment_id])
    return run.info.status


@pytest.mark.slow  # three smoke runs and a refused resume: 36 s on the loaded 2-core machine
def test_kill_during_test_leaves_running_and_an_unreadable_last_ckpt_falls_back(tmp_path, cache):
    """k04: a run SIGKILLed during its test phase was already FINISHED in MLflow (Lightning ends
    the run after ``fit``); now it is RUNNING, with no metrics.json, and resumable. r03: its
    ``last.ckpt`` cut in half, ``resume=true`` exits 4 with one line naming it while no checkpoint
    of the folder is readable (nothing changed), else warns once and resumes from the newest
    readable one (the epoch checkpoint), keeping the bad file; the run then ends FINISHED."""
    out = tmp_path / "run"
    proc = _smoke(tmp_path, cache, f"hydra.run.dir={out}", code=KILL_IN_TEST)
    assert proc.returncode == -signal.SIGKILL, (proc.stdout + proc.stderr)[-4000:]
    assert _status(tmp_path) == "RUNNING"  # k04: not FINISHED without test metrics
    assert not (out / "metrics.json").exists()
    assert json.loads((out / RUN_RECORD).read_text())["status"] == "running"

    ckpts = out / "checkpoints"
    last = ckpts / "last.ckpt"
    others = sorted(p for p in ckpts.glob("*.ckpt") if p != last)
    assert others, sorted(ckpts.iterdir())  # ModelCheckpoint's epoch checkpoint
    saved = {p: p.read_bytes() for p in others}
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    for p in others:
        p.write_bytes(saved[p][: len(saved[p]) // 2])
    before = {p.name: p.read_bytes() for p in ckpts.iterdir()}
    proc = _smoke(tmp_path, cache, f"hydra.run.dir={out}", "resume=true")
    assert proc.returncode == 4, (proc.stdout + proc.stderr)[-4000:]
    lines = [x for x in proc.stderr.splitlines() if x.startswith("data error:")]
    assert len(lines) == 1, proc.stderr[-4000:]
    assert f"data error: {last}: not a readable checkpoint" in lines[0]
    assert lines[0].endswith("delete it or start without resume=true")
    assert "Traceback" not in proc.stdout + proc.stderr
    assert {p.name: p.read_bytes() for p in ckpts.iterdir()} == before  # nothing changed

    for p, data in saved.items():
        p.write_bytes(data)
    proc = _smoke(tmp_path, cache, f"hydra.run.dir={out}", "resume=true")
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    warned = [x for x in text.splitlines() if "is not a readable checkpoint" in x]
    assert len(warned) == 1 and str(last) in warned[0], text[-4000:]
    assert f"resuming from {others[-1].name}" in warned[0] or any(
        f"resuming from {p.name}" in warned[0] for p in others
    )
    assert list(ckpts.glob("last.ckpt.unreadable-*"))  # kept, not deleted
    assert (out / "metrics.json").is_file() and (out / "model.ckpt").is_file()
    assert _status(tmp_path) == "FINISHED"
    assert not (out / RUN_LOCK).exists()


@pytest.mark.slow  # two smoke runs
def test_sigterm_during_test_exits_143_failed_and_resumes(tmp_path, cache):
    """k07: SIGTERM while the test phase runs (at its first of several batches): exit 143, the
    MLflow run FAILED, no metrics.json; ``resume=true`` then tests it and ends FINISHED. (A SIGTERM
    during the last test batch lets that batch and the outputs finish: Lightning checks its flag
    between batches.)"""
    out = tmp_path / "run"
    code = KILL_IN_TEST.replace("signal.SIGKILL", "signal.SIGTERM")
    several = "data.splits.test=[200000,4]"
    proc = _smoke(tmp_path, cache, several, f"hydra.run.dir={out}", code=code)
    assert proc.returncode == 143, (proc.stdout + proc.stderr)[-4000:]
    assert "SIGTERM during test" in proc.stdout + proc.stderr
    assert _status(tmp_path) == "FAILED"
    assert not (out / "metrics.json").exists()
    proc = _smoke(tmp_path, cache, several, f"hydra.run.dir={out}", "resume=true")
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert (out / "metrics.json").is_file() and _status(tmp_path) == "FINISHED"


def _runs(uri: str) -> dict[str, tuple[str, str, dict[str, str]]]:
    """``{run id: (seed tag, status, tags)}`` of the experiment."""
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("pedpnp")
    return {
        r.info.run_id: (r.data.tags.get("seed"), r.info.status, r.data.tags)
        for r in client.search_runs([exp.experiment_id])
    }


@pytest.mark.slow  # four smoke runs, two killed at their test: about 80 s on the 2-core machine
def test_resume_auto_continues_reports_then_replaces_with_nothing_lost(tmp_path, cache):
    """v01 (``resume=auto``, the DVC train stage's mode) in one fixed folder: a fresh run killed
    in its test is continued in the same MLflow run; then it is reported finished; a run of
    another config moves the finished one aside (its MLflow run stays FINISHED); a third config
    moves aside that killed run too, whose MLflow run a kill had left RUNNING: now KILLED."""
    out, uri = tmp_path / "run", f"sqlite:///{tmp_path}/mlflow.db"
    auto = [f"hydra.run.dir={out}", "resume=auto"]

    first = _smoke(tmp_path, cache, *auto, code=KILL_IN_TEST)
    assert first.returncode == -signal.SIGKILL, first.stderr[-3000:]
    ((run0, (_, status0, _)),) = _runs(uri).items()
    assert status0 == "RUNNING" and (out / "checkpoints" / "last.ckpt").is_file()

    cont = _smoke(tmp_path, cache, *auto)
    said = cont.stdout + cont.stderr
    assert cont.returncode == 0, said[-3000:]
    assert "holds this config's unfinished run" in said and f"resuming MLflow run {run0}" in said
    assert {k: v[1] for k, v in _runs(uri).items()} == {run0: "FINISHED"}
    assert not list(tmp_path.glob("run.replaced-*"))

    again = _smoke(tmp_path, cache, *auto)
    assert again.returncode == 0 and "is finished, nothing to resume" in again.stdout
    assert "Testing" not in again.stdout + again.stderr

    other = _smoke(tmp_path, cache, *auto, "seed=1", code=KILL_IN_TEST)
    assert other.returncode == -signal.SIGKILL, other.stderr[-3000:]
    (aside,) = tmp_path.glob("run.replaced-*")
    assert (aside / "metrics.json").is_file() and (aside / "model.ckpt").is_file()
    assert json.loads((aside / RUN_RECORD).read_text())["run_id"] == run0
    runs = _runs(uri)
    (run1,) = set(runs) - {run0}
    assert runs[run0][1] == "FINISHED" and runs[run1][:2] == ("1", "RUNNING")

    third = _smoke(tmp_path, cache, *auto, "seed=2")
    said = third.stdout + third.stderr
    assert third.returncode == 0, said[-3000:]
    assert "a run of another config" in said and "marked KILLED" in said
    asides = sorted(tmp_path.glob("run.replaced-*"))
    assert len(asides) == 2
    (newer,) = set(asides) - {aside}
    assert (newer / "checkpoints" / "last.ckpt").is_file() and not (newer / "metrics.json").exists()
    runs = _runs(uri)
    (run2,) = set(runs) - {run0, run1}
    assert runs[run1][1] == "KILLED" and runs[run1][2]["pedpnp.replaced"] == str(newer.resolve())
    assert runs[run0][1] == "FINISHED" and runs[run2][:2] == ("2", "FINISHED")
    assert json.loads((out / RUN_RECORD).read_text())["run_id"] == run2
