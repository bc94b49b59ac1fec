"""Where the checkout's folders are: the repository root and its ``conf/`` tree."""

from __future__ import annotations

from pathlib import Path

#: The repository root (``src/pedpnp/core/paths.py`` is three levels below it).
REPO_ROOT = Path(__file__).resolve().parents[3]
#: The Hydra config tree every command composes.
CONF_DIR = REPO_ROOT / "conf"
