"""Reading and sealing checkpoint files: no code runs from a pickle, no changed weight loads.

A ``.ckpt`` is a pickle, and torch's unrestricted unpickler runs whatever callable its
``__reduce__`` names, so a checkpoint fetched from a shared MLflow store or a download could run
commands. Every checkpoint pedpnp reads goes through :func:`load_checkpoint`: ``weights_only=True``
(torch's restricted unpickler: tensors, their dtypes and storages, ``OrderedDict`` and the Python
primitives) plus :data:`ALLOWED_GLOBALS`; a file whose pickle names any other global is refused
with :class:`UnsafeCheckpointError` before anything of it is built. What every pedpnp checkpoint
holds (Lightning's ``state_dict``, loops, callbacks, optimizer and scheduler states and the
module's plain hyper-parameters) needs nothing beyond torch's own set (``tests/unit/core/
test_checkpoint_file.py`` scans real checkpoints of every model for it), so the allow-list is
empty: a type only goes in when a checkpoint pedpnp writes needs it.

:func:`seal` adds :data:`DIGEST_KEY`, the sha256 of the checkpoint's content (:func:`content_digest`,
every tensor's bytes, dtype and shape and every other value, in a fixed key order) before it is
written; :func:`load_checkpoint` recomputes it and refuses a file whose weights or states changed
since (:class:`CorruptCheckpointError`: a flipped bit, an edit). A checkpoint without the key
(written by another tool or an older pedpnp) loads with one warning that it is unverified.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import pickle
from pathlib import Path
from typing import Any

import torch

from pedpnp.core.io import atomic_write

log = logging.getLogger(__name__)

#: globals a pedpnp checkpoint may hold beyond torch's weights-only set (none are needed today)
ALLOWED_GLOBALS: tuple[Any, ...] = ()
#: the top-level key holding :func:`content_digest` of the rest of the checkpoint
DIGEST_KEY = "pedpnp_content_sha256"


class UnsafeCheckpointError(ValueError):
    """A checkpoint whose pickle names a global outside the allow-list: refused unread."""


class CorruptCheckpointError(ValueError):
    """A checkpoint whose content does not match its :data:`DIGEST_KEY`."""


def _feed(h: Any, obj: Any) -> None:
    """Feed ``obj`` to the hash ``h`` with its type, so equal content in other shapes differs."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        items = sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, repr(kv[0])))
        h.update(f"D{len(items)}".encode())
        for key, value in items:
            _feed(h, key)
            _feed(h, value)
    elif isinstance(obj, list | tuple):
        h.update(f"{type(obj).__name__[0]}{len(obj)}".encode())
        for value in obj:
            _feed(h, value)
    else:  # None, bool, int, float, str, bytes, torch.dtype / device
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def content_digest(checkpoint: dict[str, Any]) -> str:
    """The sha256 hex digest of ``checkpoint``'s content without :data:`DIGEST_KEY`."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in checkpoint.items() if k != DIGEST_KEY})
    return h.hexdigest()


def seal(checkpoint: dict[str, Any]) -> dict[str, Any]:
    """``checkpoint`` with :data:`DIGEST_KEY` set to its :func:`content_digest` (in place)."""
    checkpoint[DIGEST_KEY] = content_digest(checkpoint)
    return checkpoint


def load_checkpoint(
    source: str | os.PathLike[str] | bytes,
    *,
    map_location: Any = "cpu",
    verify: bool = True,
    name: str | None = None,
) -> Any:
    """The unpickled content of the checkpoint file (or its bytes) ``source``, read with
    ``weights_only=True`` and :data:`ALLOWED_GLOBALS`; messages name ``name`` (default: the
    path, ``<bytes>`` for bytes).

    Raises :class:`UnsafeCheckpointError` (naming the file and the refused globals) when the
    pickle needs anything else, :class:`CorruptCheckpointError` when ``verify`` and a stored
    :data:`DIGEST_KEY` disagrees with the content; other read errors (a truncated file, not a
    torch file) propagate as torch raises them."""
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if name is None:
        name = "<bytes>" if isinstance(source, bytes) else str(source)
    try:
        with torch.serialization.safe_globals(list(ALLOWED_GLOBALS)):
            checkpoint = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        try:  # reads the pickle's opcodes only, runs nothing
            names = torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(data))
        except Exception:  # not a zip checkpoint: torch's message names the global
            names = []
        what = ", ".join(names) if names else " ".join(str(err).split())[:200]
        raise UnsafeCheckpointError(
            f"{name}: refused: its pickle needs {what}, which no pedpnp checkpoint "
            "holds (nothing of it was run); pass a checkpoint written by pedpnp.train"
        ) from err
    if verify and isinstance(checkpoint, dict):
        stored = checkpoint.get(DIGEST_KEY)
        if stored is None:
            log.warning("%s carries no content hash; loaded unverified", name)
        elif stored != content_digest(checkpoint):
            raise CorruptCheckpointError(
                f"{name}: content hash mismatch: its weights or states changed after it "
                "was written (a damaged or edited file); use another checkpoint of the run or "
                "train again"
            )
    return checkpoint


def save_checkpoint(checkpoint: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``checkpoint`` :func:`seal`-ed to ``path`` atomically; returns ``path``."""
    seal(checkpoint)
    return atomic_write(path, lambda tmp: torch.save(checkpoint, tmp))
