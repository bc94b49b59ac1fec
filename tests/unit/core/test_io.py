"""Atomic writes leave the old file on failure; hashes depend on content only."""

from __future__ import annotations

import hashlib
import json

import pytest

from pedpnp.core.io import (
    atomic_write,
    atomic_write_json,
    atomic_write_text,
    file_sha256,
    stable_hash,
)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write_text(path, "old")

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write(path, broken)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_temporary_keeps_the_suffix_and_parents_are_created(tmp_path):
    seen = []
    atomic_write(
        tmp_path / "a" / "b.npz", lambda tmp: (seen.append(tmp.suffix), tmp.write_bytes(b"x"))
    )
    assert seen == [".npz"] and (tmp_path / "a" / "b.npz").read_bytes() == b"x"


def test_json_refuses_nan_and_sorts_keys(tmp_path):
    atomic_write_json(tmp_path / "m.json", {"b": 1, "a": None})
    assert list(json.loads((tmp_path / "m.json").read_text())) == ["a", "b"]
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "m.json", {"x": float("nan")})
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": None, "b": 1}


def test_hashes_depend_on_content_only(tmp_path):
    assert stable_hash({"a": 1, "b": [1, 2]}) == stable_hash({"b": [1, 2], "a": 1})
    assert stable_hash({"a": 1}) != stable_hash({"a": 2})
    assert len(stable_hash({}, length=16)) == 16
    f = tmp_path / "f.bin"
    f.write_bytes(b"abc" * 1_000_000)
    assert file_sha256(f) == hashlib.sha256(b"abc" * 1_000_000).hexdigest()
