"""Folders the tests read: the checkout's root and config tree, and the data packaged with pedpnp."""

from __future__ import annotations

from pathlib import Path

from pedpnp.core.paths import paper_tables, ucy_dir

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"
#: The packaged ETH/UCY tracks and the paper's reference numbers (``pedpnp/resources/``).
UCY = ucy_dir()
PAPER = paper_tables()
