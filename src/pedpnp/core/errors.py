"""Looking through an exception's chain (``__cause__`` or ``__context__``)."""

from __future__ import annotations

from typing import TypeVar

E = TypeVar("E", bound=BaseException)


def in_chain(err: BaseException | None, kind: type[E], link: str = "__cause__") -> E | None:
    """The first exception of type ``kind`` in ``err``'s chain along ``link`` (``__cause__``:
    ``raise ... from``; ``__context__``: raised while handling), ``err`` itself first; ``None``
    when there is none. A cycle ends the walk."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, kind):
            return err
        seen.add(id(err))
        err = getattr(err, link)
    return None
