"""The mixed-precision boundary (``trainer.precision=bf16-mixed``).

Layers run under autocast in bfloat16; what a head or the detector hands on (logits, mixture
parameters, samples, scores) is cast back to float32 (:func:`upcast`), and the code that scores
those outputs (discretisation, matching, metrics) runs with autocast off (:func:`full_precision`),
so a bf16 run differs from an fp32 one only inside the network. Both are no-ops in fp32.
"""

from __future__ import annotations

import torch
from torch import Tensor

HALF_TYPES = (torch.bfloat16, torch.float16)


def upcast(x: Tensor) -> Tensor:
    """``x`` as float32 where autocast left it in a 16-bit float type; otherwise ``x`` itself."""
    return x.float() if x.dtype in HALF_TYPES else x


def full_precision(device: torch.device | str) -> torch.autocast:
    """Context manager: autocast off for ``device``'s type (CPU or CUDA)."""
    return torch.autocast(device_type=torch.device(device).type, enabled=False)
