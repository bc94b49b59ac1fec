"""Result sets appear whole: staged in ``.partial/``, published with ``metrics.json`` last."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pedpnp.core.results import (
    ResultsError,
    headline,
    publish,
    read_bootstrap,
    read_curves,
    staging,
    write_bootstrap,
    write_curves,
)


def test_a_staged_set_replaces_the_old_one_metrics_last(tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "eval"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "old.png").write_text("old")
    (out / "metrics.json").write_text("old")
    (out / "evaluate.log").write_text("log")  # not part of the set: left alone
    stage = staging(out)
    (stage / "figures").mkdir()
    (stage / "figures" / "new.png").write_text("new")
    (stage / "curves.npz").write_text("new")
    (stage / "metrics.json").write_text("new")
    order = []
    real = __import__("os").replace
    monkeypatch.setattr(
        "pedpnp.core.results.os.replace", lambda a, b: (order.append(Path(b).name), real(a, b))
    )
    publish(stage)
    assert order[-1] == "metrics.json" and set(order) == {"figures", "curves.npz", "metrics.json"}
    assert [p.name for p in (out / "figures").iterdir()] == ["new.png"]
    assert (out / "metrics.json").read_text() == "new" and (
        out / "evaluate.log"
    ).read_text() == "log"
    assert not stage.exists()


def test_an_interrupted_writer_leaves_the_old_set_and_its_leftovers_go(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "metrics.json").write_text("old")
    stage = staging(out)
    (stage / "metrics.json").write_text("half")  # killed before publish
    assert (out / "metrics.json").read_text() == "old"
    assert list(staging(out).iterdir()) == []  # the next writer starts from an empty stage


def test_bootstrap_round_trip_and_a_bad_file(tmp_path: Path) -> None:
    path = tmp_path / "bootstrap.npz"
    write_bootstrap(path, ["a", "b"], np.arange(6.0).reshape(3, 2), ["s0", "s1"], seed=7)
    boot = read_bootstrap(path)
    np.testing.assert_array_equal(boot["values"]["b"], [1.0, 3.0, 5.0])
    assert boot["scenes"] == ["s0", "s1"] and boot["seed"] == 7
    with pytest.raises(ValueError, match="for 3 keys"):
        write_bootstrap(path, ["a", "b", "c"], np.zeros((3, 2)), ["s0"], 0)
    path.write_bytes(b"not a zip")
    with pytest.raises(ResultsError, match="cannot read the bootstrap"):
        read_bootstrap(path)


def test_headline_reads_the_numbers_a_person_looks_at_first() -> None:
    scalars = {
        "op_threshold": 0.6218, "op_recall": 0.701, "op_precision": 0.742,
        "scene_avg_map": 0.1918, "scene_final_map": 0.1301, "scene_ace": 7.22, "agg_avg_map": 0.19,
        "motion_nll_final": 5.01, "motion_ade_argmax": 1.234, "motion_fde_argmax": 2.1,
        "motion_ade_stationary": 1.5, "motion_fde_stationary": 2.6,
        "reference_cv_ade_argmax": float("nan"), "det_ap_0.5": 0.845,
    }  # fmt: skip
    text = "\n".join(headline(scalars))
    assert "cut at 0.62 (test recall 70.10 %, precision 74.20 %)" in text
    assert "Avg. mAP 19.18 %, Final mAP 13.01 %, ACE 7.22 %; its P_agg Avg. mAP 19.00 %" in text
    assert "ADE/FDE 1.23/2.10 m; stationary 1.50/2.60 m" in text
    assert "constant velocity (oracle) n/a/n/a m" in text  # NaN and absent alike
    assert "AP@0.5 m 84.50 %" in text


def _corruptions(good: bytes) -> dict[str, bytes]:
    """A valid .npz cut short, with its compressed data bit-flipped, empty, and not a zip."""
    flipped = bytearray(good)
    for i in range(60, min(len(good) - 30, 200)):  # inside the first member's deflate stream
        flipped[i] ^= 0xFF
    return {
        "truncated": good[: len(good) // 2],
        "flipped": bytes(flipped),
        "empty": b"",
        "text": b"not an archive\n",
    }


@pytest.mark.parametrize("kind", ["truncated", "flipped", "empty", "text"])
def test_a_broken_curves_or_bootstrap_file_is_one_results_error(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(0)
    write_curves(tmp_path / "c.npz", {"scene": {"precision": rng.random((6, 500))}})
    write_bootstrap(tmp_path / "b.npz", ["k"], rng.random((50, 1)), ["s0"], 0)
    for name, read in (("c.npz", read_curves), ("b.npz", read_bootstrap)):
        bad = tmp_path / f"{kind}-{name}"
        bad.write_bytes(_corruptions((tmp_path / name).read_bytes())[kind])
        with pytest.raises(ResultsError, match=str(bad)):
            read(bad)
