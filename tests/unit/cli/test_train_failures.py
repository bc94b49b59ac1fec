"""The one paragraph ``pedpnp.train`` ends a failed run with: disk full, file-size limit, memory."""

from __future__ import annotations

import errno

import pytest
import torch

from pedpnp.cli.train import _exit_failed, out_of_memory


def said(err: Exception, capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        _exit_failed(err)
    assert exc.value.code == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_a_file_size_limit_reads_like_a_full_disk_with_its_own_fix(capsys) -> None:
    line = said(OSError(errno.EFBIG, "File too large", "/runs/x/last.ckpt"), capsys)
    assert line.startswith("run failed: file too large:") and "/runs/x/last.ckpt" in line
    assert "ulimit -f" in line and "resume=true" in line


def test_a_full_disk_says_free_space(capsys) -> None:
    line = said(OSError(errno.ENOSPC, "No space left on device", "/runs/x"), capsys)
    assert line.startswith("run failed: disk full:") and "free space there" in line


@pytest.mark.parametrize(
    "err",
    [
        MemoryError(),
        RuntimeError("could not create a primitive"),
        RuntimeError(
            "[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: can't allocate memory"
        ),
        torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"),
    ],
)
def test_memory_exhaustion_says_so_and_what_to_lower(err: Exception, capsys) -> None:
    assert out_of_memory(err)
    line = said(err, capsys)
    assert line.startswith("run failed: out of memory:") and "data.batch_size" in line


def test_other_runtime_errors_are_not_memory() -> None:
    assert not out_of_memory(RuntimeError("shape mismatch"))
    assert not out_of_memory(ValueError("out of memory"))  # only the allocators' error types
