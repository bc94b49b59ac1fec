"""Opening an MLflow tracking store safely when several processes open it for the first time.

MLflow creates a SQLite store's tables and runs its schema migrations when a client first opens
it. Two processes doing that at once on a new file (two first runs, a sweep launched in
parallel) break each other's migration (``Online migration expected to match one row``,
``duplicate column name``) and one of them would go offline. :func:`store_lock` serialises that:
an exclusive ``flock`` on ``<db>.lock`` beside the database while the client is built and the
experiment is found or created. Other stores (an HTTP server, a database server) do their own
locking, and a folder that cannot hold the lock file leaves the call unlocked (the store itself
then reports the error it would have reported anyway).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: How long :func:`store_lock` waits for another process's migration before going on without
#: the lock (a migration of an empty store takes a few seconds).
LOCK_TIMEOUT_S = 300.0


def sqlite_path(uri: str | None) -> Path | None:
    """The database file of a ``sqlite:///<path>`` URI (``sqlite:////abs`` or ``sqlite:///rel``,
    query string dropped), ``None`` for any other store or an in-memory database."""
    if not uri or not uri.startswith("sqlite:///"):
        return None
    path = uri[len("sqlite:///") :].split("?", 1)[0]
    return Path(path) if path and path != ":memory:" else None


@contextlib.contextmanager
def store_lock(uri: str | None, timeout_s: float = LOCK_TIMEOUT_S) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``<db>.lock`` for a SQLite ``uri`` (nothing for other
    stores). Waits at most ``timeout_s``, then goes on unlocked with a warning."""
    path = sqlite_path(uri)
    if path is None:
        yield
        return
    lock = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
    except OSError:  # no such folder, read-only: the store's own error follows
        yield
        return
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    log.warning(
                        "%s: held by another process for over %.0f s; opening the store without it",
                        lock,
                        timeout_s,
                    )
                    break
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # releases the flock


def open_client(uri: str | None) -> Any:
    """``mlflow.MlflowClient(tracking_uri=uri)`` built under :func:`store_lock` (building it
    creates and migrates a new SQLite store)."""
    import mlflow

    with store_lock(uri):
        return mlflow.MlflowClient(tracking_uri=uri)
