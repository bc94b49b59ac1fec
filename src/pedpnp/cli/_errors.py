"""Exit statuses shared by the CLIs: a bad data file exits with :data:`DATA_ERROR_EXIT` and one line.

``train``, ``simulate`` and ``evaluate`` turn a :class:`~pedpnp.data.cache.DataFileError` (a
truncated cache file, a malformed source row, any nuScenes reader error), raised directly or by a
constructor under Hydra's ``instantiate``, into ``data error: <message>`` on stderr (one line, no
traceback; the message names the file and the record) and exit status 4.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NoReturn

from pedpnp.data.cache import DataFileError

log = logging.getLogger(__name__)

#: Exit status of a bad data file (README, "Failure and recovery").
DATA_ERROR_EXIT = 4


def data_error(err: BaseException) -> DataFileError | None:
    """The :class:`DataFileError` that ``err`` is or was caused by (e.g. under Hydra's
    ``InstantiationException``), else None."""
    seen: set[int] = set()
    cur: BaseException | None = err
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, DataFileError):
            return cur
        seen.add(id(cur))
        cur = cur.__cause__
    return None


def exit_data_error(err: DataFileError) -> NoReturn:
    """Log ``err``, write it as one line on stderr and exit with :data:`DATA_ERROR_EXIT`."""
    line = "data error: " + " ".join(str(err).splitlines())
    log.error("%s", line)  # the run's log file (and Hydra's console)
    print(line, file=sys.stderr, flush=True)
    sys.exit(DATA_ERROR_EXIT)


@contextmanager
def data_errors_exit() -> Iterator[None]:
    """Run the block; a :class:`DataFileError` (or an exception caused by one) exits with
    :func:`exit_data_error`, anything else propagates."""
    try:
        yield
    except Exception as err:
        found = data_error(err)
        if found is None:
            raise
        exit_data_error(found)
