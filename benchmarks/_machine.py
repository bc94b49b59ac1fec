"""What every benchmark JSON records about the machine it ran on."""

from __future__ import annotations

import os
import platform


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
