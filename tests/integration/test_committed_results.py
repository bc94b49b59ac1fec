"""The committed result tables rebuild byte for byte from the per-seed files committed beside them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from tests.helpers.paths import ROOT

from pedpnp.report import tables
from pedpnp.report.spec import TABLE_SETS

RESULTS = ROOT / "docs" / "results"
PIPELINE = RESULTS / "pipeline-simtown-cpu-1ep"


def test_the_pipeline_tables_rebuild_from_their_eval_tree(tmp_path: Path) -> None:
    """``python -m pedpnp.cli.tables --data simtown --eval <folder>/eval --out <out>`` (what the
    ``tables`` stage runs) gives the committed Markdown, LaTeX, CSV and flat metrics."""
    assert (PIPELINE / "eval").is_dir(), f"{PIPELINE / 'eval'}: the per-seed files are missing"
    out = tmp_path / "tables"
    tables.make_tables(PIPELINE / "eval", out, metrics_path=out / "metrics.json", data="simtown")
    names = [f"{s.name}.{ext}" for s in TABLE_SETS["simtown"] for ext in ("md", "tex", "csv")]
    for name in [*names, "metrics.json"]:
        assert (out / name).read_bytes() == (PIPELINE / name).read_bytes(), name


@pytest.mark.parametrize(
    ("folder", "script"),
    [("scene-grad-cpu-3ep", "compare.py"), ("evidence-cpu-1ep", "summarize.py")],
)
def test_a_study_table_rebuilds(tmp_path: Path, folder: str, script: str) -> None:
    """``docs/results/<folder>/<script>`` run on a copy gives the committed ``table.md``."""
    study = RESULTS / folder
    copy = Path(shutil.copytree(study, tmp_path / study.name))
    (copy / "table.md").unlink()
    subprocess.run([sys.executable, str(copy / script)], check=True, capture_output=True)
    assert (copy / "table.md").read_bytes() == (study / "table.md").read_bytes()


@pytest.mark.parametrize("folder", sorted(p.name for p in RESULTS.iterdir() if p.is_dir()))
def test_every_results_folder_says_how_it_was_made(folder: str) -> None:
    readme = RESULTS / folder / "README.md"
    assert readme.is_file() and "python" in readme.read_text(), f"{readme}: no command"
