"""Each paper-table row is declared once, in ``conf/experiment/``: the pipeline (params.yaml), the
sweeps (sweeps/*.yaml) and the report (pedpnp.report.spec) name experiments that exist, and
params.yaml trains exactly the tables' rows."""

from __future__ import annotations

import pytest
import yaml
from hydra import compose, initialize_config_dir
from tests.helpers.paths import CONF, ROOT

from pedpnp.report import spec

SHIPPED = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))


def _params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def _swept() -> dict[str, list[str]]:
    out = {}
    for path in sorted((ROOT / "sweeps").glob("*.yaml")):
        params = (yaml.safe_load(path.read_text()).get("hydra") or {}).get("sweeper", {})
        value = (params.get("params") or {}).get("+experiment")
        if value is not None:
            out[path.stem] = [v.strip() for v in str(value).split(",")]
    return out


def test_params_lists_are_exactly_the_tables_rows() -> None:
    params = _params()
    listed = params["experiments"] + params["more_experiments"]
    assert len(listed) == len(set(listed)), "an experiment is listed twice in params.yaml"
    assert set(listed) == set(spec.experiments())
    assert sorted(listed) == SHIPPED  # no experiment config left out of the pipeline


@pytest.mark.parametrize(
    ("where", "names"),
    [
        ("params.yaml", _params()["experiments"] + _params()["more_experiments"]),
        ("report/spec.py", spec.experiments()),
        *((f"sweeps/{name}.yaml", names) for name, names in _swept().items()),
    ],
)
def test_every_named_experiment_exists(where: str, names: list[str]) -> None:
    missing = sorted(set(names) - set(SHIPPED))
    assert not missing, f"{where} names experiments without conf/experiment/<name>.yaml: {missing}"


def test_table_sweeps_are_their_tables_rows() -> None:
    swept = _swept()
    for name in ("ablation", "lambdas", "scheduled_sampling"):
        rows = [r.experiments[0] for r in spec.table(name).rows if r.motion_from is None]
        assert sorted(swept[name]) == sorted(rows), name
    main = spec.table("main").rows
    assert sorted(swept["baselines"]) == sorted(r.experiments[0] for r in main if not r.motion_from)


def test_experiments_compose_distinct_and_match_their_rows() -> None:
    lambdas = {r.experiments[0]: r.lambdas for r in spec.table("lambdas").rows}
    seen: dict[tuple[str, ...], str] = {}
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        for name in SHIPPED:
            cfg = compose("config", overrides=[f"+experiment={name}"])
            key = (str(cfg.model), str(cfg.loss), str(cfg.curriculum))
            assert key not in seen, f"{name} duplicates {seen.get(key)}"
            seen[key] = name
            if name in lambdas:
                w = cfg.loss.weights
                assert (w.class_, w.reg, w.pred, w.scene) == lambdas[name], name
        assert compose("config", overrides=["+experiment=sagnn_no_ss"]).curriculum.start == 0.0
