"""Package layout rules: command lines live in ``pedpnp.cli``, and nothing else imports it."""

from __future__ import annotations

import ast
import re
from importlib import import_module

from tests.helpers.paths import ROOT

SRC = ROOT / "src" / "pedpnp"
#: ``python -m pedpnp.train`` etc.: one-line spellings of the cli modules (README, dvc.yaml).
SPELLINGS = {"train.py", "evaluate.py", "simulate.py"}
#: Modules not yet moved by their owners (remove an entry once its module is moved).
PENDING: set[str] = set()


def _outside_cli() -> list[tuple[str, ast.Module]]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel.startswith("cli/") or rel in SPELLINGS or rel in PENDING:
            continue
        out.append((rel, ast.parse(path.read_text())))
    return out


def test_main_blocks_and_cli_imports_only_in_cli() -> None:
    bad = []
    for rel, tree in _outside_cli():
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
                bad.append(f"{rel}: __main__ block")
            if isinstance(node, ast.FunctionDef) and node.name == "main":
                bad.append(f"{rel}: def main")
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pedpnp.cli"):
                bad.append(f"{rel}: imports {node.module}")
            if isinstance(node, ast.Import) and any(
                a.name.startswith("pedpnp.cli") for a in node.names
            ):
                bad.append(f"{rel}: imports pedpnp.cli")
    assert not bad, bad


def test_console_scripts_point_at_cli_functions() -> None:
    text = (ROOT / "pyproject.toml").read_text()  # tomllib is 3.11+; the project supports 3.10
    section = text.split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    scripts = dict(re.findall(r'^([\w-]+) = "([\w.:]+)"', section, re.M))
    assert {"pedpnp-train", "pedpnp-tables", "pedpnp-mlflow-import"} <= set(scripts)
    for name, target in scripts.items():
        module, func = target.split(":")
        assert module.startswith("pedpnp.cli."), name
        assert callable(getattr(import_module(module), func)), name
