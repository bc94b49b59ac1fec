"""Exit statuses shared by the CLIs: a bad data file exits with :data:`DATA_ERROR_EXIT` and one line,
a bad config value with :data:`CONFIG_ERROR_EXIT` and one line.

``train``, ``simulate`` and ``evaluate`` turn a :class:`~pedpnp.data.cache.DataFileError` (a
truncated cache file, a malformed source row, any nuScenes reader error), raised directly or by a
constructor under Hydra's ``instantiate``, into ``data error: <message>`` on stderr (one line, no
traceback; the message names the file and the record) and exit status 4.
"""

from __future__ import annotations

import logging
import re
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

from omegaconf import DictConfig, OmegaConf

from pedpnp.core.checkpoint_file import CorruptCheckpointError
from pedpnp.core.errors import in_chain
from pedpnp.data.cache import DataFileError

log = logging.getLogger(__name__)

#: Exit status of a bad data file (README, "Failure and recovery").
DATA_ERROR_EXIT = 4
#: Exit status of a bad config value (docs/reliability.md).
CONFIG_ERROR_EXIT = 2
#: The signals :func:`stop_signals` turns into one line and exit status ``128 + signum``.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Stopped(BaseException):
    """A stop signal arrived (SIGTERM, SIGHUP; :func:`stop_signals`). A ``BaseException``, so
    that no ``except Exception`` on the way up mistakes it for a failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def _raise_stopped(signum: int, frame: Any) -> None:
    raise Stopped(signum)


@contextmanager
def stop_signals(what: str, after: str) -> Iterator[None]:
    """Run the block with SIGTERM and SIGHUP raising :class:`Stopped`; that, or Ctrl-C, ends the
    process with one line on stderr and in the log, ``<SIGNAL>: stopped <what>; <after>``, and
    exit status ``128 + signum`` (Ctrl-C: 130). ``after`` says what is on disk and what to run.
    The previous handlers come back after the block."""
    previous = {sig: signal.signal(sig, _raise_stopped) for sig in STOP_SIGNALS}
    try:
        yield
    except (Stopped, KeyboardInterrupt) as err:
        signum = err.signum if isinstance(err, Stopped) else int(signal.SIGINT)
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        line = f"{name}: stopped {what}; {after}"
        _to_log_file(line, logging.WARNING)
        print(line, file=sys.stderr, flush=True)
        sys.exit(128 + signum)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def data_error(err: BaseException) -> DataFileError | CorruptCheckpointError | None:
    """The :class:`DataFileError` (or damaged checkpoint,
    :class:`~pedpnp.core.checkpoint_file.CorruptCheckpointError`) that ``err`` is or was caused by
    (e.g. under Hydra's ``InstantiationException``), else None."""
    return in_chain(err, DataFileError) or in_chain(err, CorruptCheckpointError)


def report_log_errors_once() -> None:
    """Where writing the run's log file fails (a full disk, a removed folder), logging prints a
    traceback for every record; instead the root logger's file handlers say it once, on stderr,
    naming the file (the console keeps every line)."""
    for handler in logging.getLogger().handlers:
        if not isinstance(handler, logging.FileHandler) or getattr(handler, "quiet_errors", False):
            continue

        def once(record: logging.LogRecord, handler: logging.FileHandler = handler) -> None:
            if not handler.quiet_errors_said:
                handler.quiet_errors_said = True
                err = sys.exc_info()[1]
                print(
                    f"logging to {handler.baseFilename} failed ({type(err).__name__}: {err}); "
                    "the rest of this run's log is on the console only",
                    file=sys.stderr,
                    flush=True,
                )

        handler.quiet_errors, handler.quiet_errors_said = True, False
        handler.handleError = once  # type: ignore[method-assign]


def exit_data_error(err: DataFileError | CorruptCheckpointError) -> NoReturn:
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


def _to_log_file(line: str, level: int = logging.ERROR) -> None:
    """``line`` into the run's log file(s) only (Hydra's console handler writes to stdout)."""
    record = log.makeRecord(log.name, level, __file__, 0, line, (), None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


def exit_config_error(message: str) -> NoReturn:
    """``config error: <message>`` as one line on stderr (and into the run's log file), exit
    status :data:`CONFIG_ERROR_EXIT`."""
    line = "config error: " + " ".join(str(message).split())
    _to_log_file(line)
    print(line, file=sys.stderr, flush=True)
    sys.exit(CONFIG_ERROR_EXIT)


_DOTTED = re.compile(r"^[A-Za-z_]\w*(\.\w+)+\b")
_CLASS_FIELD = re.compile(r"^(\w+): (\w+)\b")


def _find_target_key(node: Any, cls: str, field: str, prefix: str = "") -> str | None:
    """The dotted key of ``field`` in the first node of ``node`` whose ``_target_`` is class
    ``cls`` (depth first), else None."""
    if not isinstance(node, DictConfig):
        return None
    target = node.get("_target_") if "_target_" in node else None
    if isinstance(target, str) and target.rsplit(".", 1)[-1] == cls and field in node:
        return f"{prefix}{field}"
    for key in node:
        if str(key) == "hydra":
            continue
        child = OmegaConf.select(node, str(key), throw_on_resolution_failure=False)
        found = _find_target_key(child, cls, field, f"{prefix}{key}.")
        if found:
            return found
    return None


def constructor_error_message(err: BaseException, cfg: DictConfig, overrides: list[str]) -> str:
    """One line for a value a constructor refused (``ValueError``), naming the config key and its
    value: the message itself when it starts with a dotted key (``data.history_steps=-3: ...``);
    else the key of a ``<Class>: <field> ...`` message (the node whose ``_target_`` is that
    class), else the command-line override whose last part the message names as a word."""
    text = " ".join(str(err).split())
    if _DOTTED.match(text):
        return text
    key = None
    found = _CLASS_FIELD.match(text)
    if found:
        key = _find_target_key(cfg, found.group(1), found.group(2))
    if key is None:
        for arg in overrides:
            name = arg.split("=", 1)[0].lstrip("+~")
            usable = "=" in arg and "." in name and not name.startswith("hydra.")
            if usable and re.search(rf"\b{re.escape(name.rsplit('.', 1)[-1])}\b", text):
                key = name
                break
    if key is None:
        return text
    value = OmegaConf.select(cfg, key, throw_on_resolution_failure=False)
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value, resolve=True)
    return f"{key} = {value!r}: {text}"


@contextmanager
def constructor_errors_exit(cfg: DictConfig) -> Iterator[None]:
    """Around building objects from ``cfg``: a ``ValueError`` a constructor raises (directly or
    inside Hydra's ``InstantiationException``) exits with status 2 and one ``config error:`` line
    naming the config key, its value and what is allowed (:func:`constructor_error_message`); one
    about a data file it read exits with status 4 (:func:`data_error`)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.errors import InstantiationException

    try:
        yield
    except (ValueError, InstantiationException) as err:
        if (bad := data_error(err)) is not None:
            exit_data_error(bad)
        cause = err.__cause__ if isinstance(err, InstantiationException) and err.__cause__ else err
        try:
            overrides = list(HydraConfig.get().overrides.task)
        except ValueError:  # not under Hydra
            overrides = []
        message = constructor_error_message(cause, cfg, overrides)
        where = getattr(err, "full_key", None)
        if where and message == " ".join(str(cause).split()):  # no key found: Hydra's node
            message = f"{where}: {message}"
        exit_config_error(message)
