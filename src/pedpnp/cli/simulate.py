"""``python -m pedpnp.simulate``: write every split of the configured dataset to its cache.

Composes the same ``conf/`` tree as :mod:`pedpnp.train` (``scale=...``, ``data=...``, any
``data.*`` override) and calls the DataModule's ``prepare_data``: for SimTown, scene files written
by parallel worker processes (``data.generate_workers``; ``workers=N`` here overrides it) with a
progress bar, atomic writes, resume and a manifest per split (:func:`pedpnp.data.cache.write_split`);
for ``data=ucy`` the replayed-track files, for ``data=nuscenes`` the converted keyframes.

Extra keys (no ``+`` needed; they are not part of the training config):

* ``report=true``: afterwards print the dataset report (:mod:`pedpnp.data.summary`) and write a BEV
  picture of one frame (:func:`pedpnp.viz.scene.plot_frame`) to ``png=PATH`` (default:
  ``<hydra run dir>/<dataset>_frame.png``).
* ``workers=N``: generation worker processes.

A bad data file (a truncated cache file, a malformed source row, any nuScenes reader error) exits
with status 4 and one line on stderr naming the file (:mod:`pedpnp.cli._errors`). A bad config
(what ``pedpnp.train`` refuses, a value a constructor refuses, ``workers`` not an int >= 1) exits
with status 2 and one ``config error:`` line on stderr, before anything is generated.

Examples::

    python -m pedpnp.simulate scale=cpu
    python -m pedpnp.simulate scale=cpu report=true png=docs/simtown_frame.png
    python -m pedpnp.simulate data=ucy scale=smoke report=true
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from pedpnp.cli._errors import (
    constructor_errors_exit,
    data_errors_exit,
    exit_config_error,
    stop_signals,
)
from pedpnp.core.paths import CONF_DIR

_EXTRA = ("report", "png", "workers")


def _plus_extras(argv: list[str]) -> list[str]:
    """``report=true`` -> ``+report=true`` (and ``png``, ``workers``) so Hydra accepts them."""
    return [f"+{a}" if a.split("=", 1)[0] in _EXTRA and "=" in a else a for a in argv]


def run(cfg: DictConfig) -> dict:
    """Generate the splits described by ``cfg.data``; report if ``cfg.report``."""
    overrides = {}
    if cfg.get("workers") is not None:
        overrides["generate_workers"] = int(cfg.workers)
    datamodule = instantiate(cfg.data, **overrides)
    datamodule.prepare_data()
    root = getattr(datamodule, "root", None)
    print(f"{type(datamodule).__name__}: splits {list(datamodule.splits)} ready in {root}")
    if not cfg.get("report", False):
        return {}
    from pedpnp.data.summary import pick_frame, run_report
    from pedpnp.viz.scene import plot_frame

    png = cfg.get("png")
    if png is None:
        name = Path(str(root)).parent.name if root is not None else "dataset"
        png = Path(HydraConfig.get().runtime.output_dir) / f"{name}_frame.png"
    stats = run_report(datamodule)
    first = next(iter(datamodule.splits))
    path = plot_frame(pick_frame(datamodule.load(first).frames), png)
    print(f"BEV picture of one {first} frame: {path.resolve()}")
    return stats


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def _main(cfg: DictConfig) -> None:
    OmegaConf.set_struct(cfg, False)
    after = "the scene files written are complete; rerun the same command to generate the rest"
    with stop_signals("simulate", after), data_errors_exit(), constructor_errors_exit(cfg):
        run(cfg)


def check_args(args: list[str]) -> None:
    """The checks ``pedpnp.train`` runs before anything starts (composition and
    :func:`pedpnp.runs.config_check.check_config`), and ``workers``: exit status 2 with one
    ``config error:`` line on stderr. Multiruns are left to Hydra."""
    from pedpnp.cli.train import check_single_run

    if any(a.startswith("-") for a in args):
        return
    extras = {a.split("=", 1)[0].lstrip("+"): a.split("=", 1)[1] for a in args if "=" in a}
    extras = {k: v for k, v in extras.items() if k in _EXTRA}
    check_single_run([a for a in args if a.split("=", 1)[0].lstrip("+") not in _EXTRA])
    workers = extras.get("workers")
    if workers is not None and not (workers.isdigit() and int(workers) >= 1):
        exit_config_error(f"workers = {workers!r}: expected an int >= 1 (generation processes)")


def main() -> None:
    check_args(sys.argv[1:])
    sys.argv = [sys.argv[0], *_plus_extras(sys.argv[1:])]
    _main()


if __name__ == "__main__":
    main()
