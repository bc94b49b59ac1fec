"""Environments for the tests that run the CLIs in a subprocess."""

from __future__ import annotations

import os
from pathlib import Path


def run_env(root: Path, cache: Path | None = None, **extra: str) -> dict[str, str]:
    """This process's environment with the MLflow store in ``root``, the data cache in ``cache``
    (default ``root / "cache"``), and ``extra`` variables on top."""
    return dict(
        os.environ,
        PEDPNP_CACHE=str(cache if cache is not None else root / "cache"),
        PEDPNP_MLFLOW_DIR=str(root),
        **extra,
    )
