"""File writes that a kill cannot leave half-done, and stable content hashes.

Every write goes to a temporary file in the destination's folder (same filesystem, so the final
``os.replace`` is an atomic rename) and replaces the destination only once complete: a reader sees
the old file or the new one, never a mix. The temporary name keeps the destination's suffix, so
writers that infer a format from it (``np.savez``, ``Figure.savefig``) work.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then move it onto ``path``; on any
    error the temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(
    path: str | os.PathLike[str], obj: Any, *, indent: int = 2, sort_keys: bool = True
) -> Path:
    """Write ``obj`` as JSON (NaN/Inf refused: write them as ``null``) to ``path`` atomically."""
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def stable_hash(obj: Any, length: int = 12) -> str:
    """The first ``length`` hex digits of the sha256 of ``obj`` as sorted-key JSON (``default=str``
    for values JSON lacks): equal for equal content, whatever the dict order."""
    blob = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 hex digest of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
