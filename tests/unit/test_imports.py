"""The package's import graph, read from the source (AST, lazy imports included): no cycles, no
module imports a CLI, and every arrow between layers points the allowed way (docs/design.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from tests.helpers.paths import ROOT

SRC = ROOT / "src"

#: layer -> the layers its modules may import (besides their own). A layer is the first package
#: under ``pedpnp``; ``data.types`` (the frame contract), ``data.spec`` (the frame spec) and
#: ``models.motion`` (the motion output types) are layers of their own because other layers read them.
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "data.types": {"core"},
    "data.spec": {"core"},
    "data": {"core", "data.types", "data.spec"},
    "models.motion": {"core"},
    "models": {"core", "data.types", "models.motion"},
    "metrics": {"core", "models.motion"},
    "viz": {"core", "data.types"},
    "training": {"core", "data.types", "models", "models.motion", "metrics", "viz"},
    "runs": {"core", "data.spec", "metrics"},  # metrics: the keys optimized_metric may name
    "report": {"core", "viz"},
    "cli": {
        "core",
        "data",
        "data.types",
        "models",
        "models.motion",
        "metrics",
        "viz",
        "training",
        "runs",
        "report",
    },
}
#: ``(importer prefix, imported prefix)`` arrows outside the rules that are known and allowed for now:
#: the UCY replay reuses SimTown's sensor, ego-motion and occluder knobs (``SimConfig``, the map
#: channel names, the box-occlusion test), and the config check validates ``data.sim`` against them.
#: The SimTown -> nuScenes export simulates SimTown scenes (its sweeps and tracks) to write them.
EXCEPTIONS = {
    ("pedpnp.data.ucy", "pedpnp.data.simtown"),
    ("pedpnp.runs.config_check", "pedpnp.data.simtown"),
    ("pedpnp.data.nuscenes.export", "pedpnp.data.simtown"),
}


def excepted(importer: str, imported: str) -> bool:
    return any(importer.startswith(a) and imported.startswith(b) for a, b in EXCEPTIONS)


#: the ``python -m pedpnp.<name>`` spellings of the CLIs; like cli/, nothing may import them
SPELLINGS = {"pedpnp.train", "pedpnp.evaluate", "pedpnp.simulate"}


def modules() -> dict[str, Path]:
    out = {}
    for f in sorted((SRC / "pedpnp").rglob("*.py")):
        parts = f.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


MODULES = modules()


def resolve(name: str) -> str:
    """The longest known module that ``name`` (a module, or a module plus an attribute) names."""
    while name not in MODULES and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def imports(name: str, path: Path) -> set[str]:
    """The pedpnp modules ``name`` imports anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        found |= {resolve(t) for t in targets if t.startswith("pedpnp.")}
    found.discard(name)
    return {m for m in found if m in MODULES and m != "pedpnp"}


GRAPH = {name: imports(name, path) for name, path in MODULES.items()}


def layer(name: str) -> str | None:
    parts = name.split(".")[1:]
    if not parts or name in SPELLINGS:
        return None
    for two in ("data.types", "data.spec", "models.motion"):
        if ".".join(parts[:2]) == two:
            return two
    return parts[0]


def test_the_graph_is_read_from_the_source():
    assert "pedpnp.core.geometry" in GRAPH["pedpnp.training.module"]
    assert GRAPH["pedpnp.train"] == {"pedpnp.cli.train"}


def test_no_import_cycle():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for dep in sorted(GRAPH[m]):
            if state.get(dep) == 1:
                cycle = [*stack[stack.index(dep) :], dep]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if dep not in state:
                visit(dep)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_nothing_imports_a_cli():
    bad = [
        f"{m} imports {d}"
        for m, deps in GRAPH.items()
        for d in deps
        if (layer(d) == "cli" or d in SPELLINGS) and layer(m) != "cli" and m not in SPELLINGS
    ]
    assert not bad, "\n".join(bad)


def test_every_arrow_between_layers_is_allowed():
    bad = []
    for m, deps in GRAPH.items():
        src = layer(m)
        if src is None:
            continue
        assert src in ALLOWED, f"{m}: layer {src!r} has no rule in ALLOWED"
        for d in deps:
            dst = layer(d)
            if dst is not None and dst != src and dst not in ALLOWED[src] and not excepted(m, d):
                bad.append(f"{m} ({src}) imports {d} ({dst})")
    assert not bad, "\n".join(bad)


def test_the_simulator_is_a_leaf():
    bad = [
        f"{m} imports {d}"
        for m, deps in GRAPH.items()
        for d in deps
        if d.startswith("pedpnp.data.simtown")
        and not m.startswith("pedpnp.data.simtown")
        and layer(m) != "cli"
        and not excepted(m, d)
    ]
    assert not bad, "\n".join(bad)
