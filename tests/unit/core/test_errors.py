"""``in_chain``: finding an exception type along ``__cause__`` or ``__context__``."""

from __future__ import annotations

import pytest

from pedpnp.core.errors import in_chain


def _raised(make):
    try:
        make()
    except BaseException as err:
        return err
    raise AssertionError("nothing raised")


def test_in_chain_follows_the_link_it_is_given():
    def wrapped():
        try:
            raise KeyError("inner")
        except KeyError as inner:
            raise ValueError("outer") from inner

    def during():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise SystemExit(1)  # noqa: B904 - as Lightning's graceful shutdown does

    err = _raised(wrapped)
    assert isinstance(in_chain(err, KeyError), KeyError)
    assert in_chain(err, ValueError) is err  # itself first
    assert in_chain(err, OSError) is None
    stop = _raised(during)
    assert in_chain(stop, KeyboardInterrupt, "__context__") is not None
    assert in_chain(stop, KeyboardInterrupt) is None  # not a cause: no `from`
    assert in_chain(None, KeyError) is None


def test_in_chain_stops_at_a_cycle():
    a, b = ValueError("a"), KeyError("b")
    a.__cause__, b.__cause__ = b, a
    assert in_chain(a, OSError) is None
    assert in_chain(a, KeyError) is b


@pytest.mark.parametrize("link", ["__cause__", "__context__"])
def test_in_chain_of_a_lone_exception_is_itself_or_none(link):
    err = RuntimeError("x")
    assert in_chain(err, RuntimeError, link) is err and in_chain(err, KeyError, link) is None
