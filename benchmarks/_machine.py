"""What every benchmark JSON records about the machine it ran on."""

from __future__ import annotations

import json
import os
import platform
from datetime import datetime, timezone
from pathlib import Path


def machine_info() -> dict:
    """Python/torch versions, CPU, cores, torch threads, device and the 1-minute load average
    (timings on a shared machine are only comparable as ratios within one run)."""
    import torch

    cuda = torch.cuda.is_available()
    return {
        "host": platform.node(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "device": f"cuda:{torch.cuda.get_device_name(0)}" if cuda else "cpu",
        "load_average_1m": os.getloadavg()[0],
    }


def write_results(out: str, name: str, results: list) -> Path:
    """``<out>/<UTC date>-<name>-<host>.json`` with ``machine_info()`` and ``results``; prints and
    returns the path."""
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{stamp}-{name}-{platform.node() or 'host'}.json"
    path.write_text(json.dumps({"machine": machine_info(), "results": results}, indent=2))
    print(f"wrote {path}")
    return path
