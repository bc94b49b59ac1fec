"""Where the checkout's folders are: the repository root and its ``conf/`` tree, and the data
shipped inside the package (``pedpnp/resources/``: the ETH/UCY tracks, the paper's numbers)."""

from __future__ import annotations

import atexit
import contextlib
from importlib import resources
from pathlib import Path

#: The repository root (``src/pedpnp/core/paths.py`` is three levels below it).
REPO_ROOT = Path(__file__).resolve().parents[3]
#: The Hydra config tree every command composes.
CONF_DIR = REPO_ROOT / "conf"

_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def resource_path(*parts: str) -> Path:
    """A file system path to ``pedpnp/resources/<parts>``, found through :mod:`importlib.resources`
    (any working directory, editable or installed package); a package that is not on the file
    system (a zip) gets a temporary copy, kept until exit."""
    ref = resources.files("pedpnp").joinpath("resources")
    for part in parts:  # one at a time: Python 3.10's Traversable.joinpath takes one name
        ref = ref.joinpath(part)
    if isinstance(ref, Path):
        return ref
    return _EXTRACTED.enter_context(resources.as_file(ref))


def ucy_dir() -> Path:
    """The packaged ETH/UCY track files (``data=ucy``'s default ``data.root``)."""
    return resource_path("eth_ucy")


def paper_tables() -> Path:
    """The paper's reference numbers, ``paper_tables.csv`` (the nuScenes detection CSV beside it)."""
    return resource_path("paper", "paper_tables.csv")
