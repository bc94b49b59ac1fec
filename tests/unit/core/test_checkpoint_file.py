"""Checkpoint reads run no code from the pickle, and a sealed checkpoint that changed is refused."""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import pytest
import torch

from pedpnp.core.checkpoint_file import (
    DIGEST_KEY,
    CorruptCheckpointError,
    UnsafeCheckpointError,
    content_digest,
    load_checkpoint,
    save_checkpoint,
)


class Payload:
    """Unpickling this calls ``open(path, "w")``: it creates ``path``, harmless but visible."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def malicious(tmp_path: Path) -> tuple[Path, Path]:
    """A checkpoint-shaped file whose pickle would create ``marker``; ``(file, marker)``."""
    marker = tmp_path / "ran"
    path = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(3)}, "x": Payload(marker)}, path)
    return path, marker


def flip_byte_in_tensor_data(path: Path, at: int = 100) -> None:
    """Flip one bit of the largest tensor record of the torch zip ``path`` (stored uncompressed)."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_len + extra_len
    assert at < info.file_size
    raw[start + at] ^= 0x10
    path.write_bytes(bytes(raw))


def test_the_payload_is_real_and_the_safe_load_runs_nothing(tmp_path):
    path, marker = malicious(tmp_path)
    # control: the unrestricted unpickler runs it (so the test below could fail)
    torch.load(path, weights_only=False)  # the point of the control
    assert marker.exists()
    marker.unlink()
    with pytest.raises(UnsafeCheckpointError) as err:
        load_checkpoint(path)
    assert not marker.exists()
    assert str(path) in str(err.value) and "io.open" in str(err.value)  # open pickles as io.open
    with pytest.raises(UnsafeCheckpointError):
        load_checkpoint(path.read_bytes())  # the bytes path too
    assert not marker.exists()


def test_a_sealed_checkpoint_round_trips_and_carries_its_digest(tmp_path):
    state = {"state_dict": {"w": torch.arange(6.0).reshape(2, 3)}, "global_step": 4}
    path = save_checkpoint(state, tmp_path / "a.ckpt")
    got = load_checkpoint(path)
    assert got[DIGEST_KEY] == content_digest(got)
    assert torch.equal(got["state_dict"]["w"], torch.arange(6.0).reshape(2, 3))


def test_a_flipped_bit_in_the_weights_is_refused(tmp_path):
    path = save_checkpoint({"state_dict": {"w": torch.randn(1000)}}, tmp_path / "a.ckpt")
    flip_byte_in_tensor_data(path)
    # torch itself loads it with the changed weights: only the digest notices
    changed = torch.load(path, weights_only=True)
    assert changed[DIGEST_KEY] != content_digest(changed)
    with pytest.raises(CorruptCheckpointError, match="content hash mismatch"):
        load_checkpoint(path)
    assert load_checkpoint(path, verify=False)["state_dict"]["w"].shape == (1000,)


def test_an_edited_value_is_refused_and_an_unsealed_file_warns(tmp_path, caplog):
    path = save_checkpoint({"state_dict": {"w": torch.zeros(4)}, "epoch": 1}, tmp_path / "a.ckpt")
    state = torch.load(path, weights_only=True)
    state["epoch"] = 2  # edited, the old digest kept
    torch.save(state, path)
    with pytest.raises(CorruptCheckpointError):
        load_checkpoint(path)
    del state[DIGEST_KEY]
    torch.save(state, path)
    with caplog.at_level(logging.WARNING):
        assert load_checkpoint(path)["epoch"] == 2
    assert sum("no content hash" in r.message for r in caplog.records) == 1


def test_the_digest_sees_dtype_shape_and_keys_but_not_dict_order():
    base = content_digest({"a": torch.zeros(2, 3), "b": 1})
    assert content_digest({"b": 1, "a": torch.zeros(2, 3)}) == base
    assert content_digest({"a": torch.zeros(3, 2), "b": 1}) != base  # same bytes, other shape
    assert content_digest({"a": torch.zeros(2, 3, dtype=torch.int32), "b": 1}) != base
    assert content_digest({"c": torch.zeros(2, 3), "b": 1}) != base
    assert content_digest({"a": torch.zeros(2, 3), "b": 1.0}) != base  # int vs float
    assert content_digest({"a": torch.zeros(2, 3), "b": 1, DIGEST_KEY: "x"}) == base
    assert content_digest({"a": torch.zeros(2, 3, dtype=torch.bfloat16)}) != content_digest(
        {"a": torch.zeros(2, 3, dtype=torch.float16)}
    )
