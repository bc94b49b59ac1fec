"""evaluate's own MLflow run is never left RUNNING: a stop signal or a store error mid-upload
ends it KILLED / FAILED and goes on up."""

from __future__ import annotations

import signal
from types import SimpleNamespace

import pytest
from omegaconf import OmegaConf

import pedpnp.cli.evaluate as ev
from pedpnp.cli._errors import Stopped


class FakeClient:
    def __init__(self, fail: BaseException | None) -> None:
        self.fail, self.ended = fail, []

    def create_run(self, exp_id, run_name, tags):
        return SimpleNamespace(info=SimpleNamespace(run_id="r1"))

    def log_batch(self, run_id, metrics):
        if self.fail is not None:
            raise self.fail

    def log_artifacts(self, run_id, path, artifact_path):
        pass

    def set_terminated(self, run_id, status="FINISHED"):
        self.ended.append((run_id, status))


CFG = OmegaConf.create({"ckpt": "x.ckpt", "experiment_name": "e",
                        "logger": {"tracking_uri": "sqlite:///m.db", "artifact_location": None}})  # fmt: skip


@pytest.mark.parametrize(
    ("fail", "status"),
    [
        (None, "FINISHED"),
        (Stopped(signal.SIGTERM), "KILLED"),
        (KeyboardInterrupt(), "KILLED"),
        (OSError("store gone"), "FAILED"),
    ],
)
def test_the_evaluate_run_ends_with_a_status(fail, status, monkeypatch, tmp_path) -> None:
    client = FakeClient(fail)
    monkeypatch.setattr(ev, "_client", lambda cfg: client)
    monkeypatch.setattr("pedpnp.runs.sweep.ensure_experiment", lambda *a: "0")
    if fail is None:
        assert ev.log_to_mlflow(CFG, None, tmp_path, {"a": 1.0}) == "r1"
    else:
        with pytest.raises(type(fail)):
            ev.log_to_mlflow(CFG, None, tmp_path, {"a": 1.0})
    assert client.ended == [("r1", status)]


def test_a_given_training_run_is_not_ended_by_evaluate(monkeypatch, tmp_path) -> None:
    client = FakeClient(Stopped(signal.SIGTERM))
    monkeypatch.setattr(ev, "_client", lambda cfg: client)
    with pytest.raises(Stopped):
        ev.log_to_mlflow(CFG, "train-run", tmp_path, {"a": 1.0})
    assert client.ended == []  # the training run's status is its own
