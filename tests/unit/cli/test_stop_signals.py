"""SIGTERM, SIGHUP and Ctrl-C inside ``stop_signals``: one line naming the signal, 128 + signum."""

from __future__ import annotations

import os
import signal

import pytest

from pedpnp.cli._errors import stop_signals


@pytest.mark.parametrize(
    ("sig", "name", "status"), [(signal.SIGTERM, "SIGTERM", 143), (signal.SIGHUP, "SIGHUP", 129)]
)
def test_a_stop_signal_is_one_line_and_its_exit_status(sig, name, status, capsys) -> None:
    before = signal.getsignal(sig)
    with pytest.raises(SystemExit) as stop, stop_signals("the job", "rerun it"):
        os.kill(os.getpid(), sig)
        signal.pause()  # not reached: the handler raises in this thread
    assert stop.value.code == status
    assert capsys.readouterr().err.splitlines() == [f"{name}: stopped the job; rerun it"]
    assert signal.getsignal(sig) is before  # the handler is put back


def test_ctrl_c_exits_130(capsys) -> None:
    with pytest.raises(SystemExit) as stop, stop_signals("simulate", "rerun it"):
        raise KeyboardInterrupt
    assert stop.value.code == 130
    assert capsys.readouterr().err.strip() == "Ctrl-C: stopped simulate; rerun it"


def test_other_errors_pass_through() -> None:
    with pytest.raises(ValueError, match="bad"), stop_signals("x", "y"):
        raise ValueError("bad")
