"""Exception hierarchy: every error evsim raises on purpose derives from `EvsimError`."""

from __future__ import annotations

import contextlib
import re
import signal
import threading


class EvsimError(Exception):
    """Base class of all evsim errors."""


class ConfigError(EvsimError, ValueError):
    """A configuration value is invalid; the message names the key, the value and what is allowed."""


class RunDirTaken(ConfigError):
    """The run directory holds a run, or another process has claimed it; nothing of it was touched."""


def invalid(key: str, value, allowed: str) -> ConfigError:
    """The one-line error of a bad configuration value: ``key=value is invalid: allowed``."""
    return ConfigError(f"{key}={value!r} is invalid: {allowed}")


def schema_reason(message: str) -> str:
    """What OmegaConf's validation message (its first line) says is allowed, in evsim's words:
    an Enum field's ``expected one of [a, b]`` as ``allowed: a, b``, a type's as ``must be ...``."""
    first = message.splitlines()[0] if message else ""
    m = re.search(r"expected one of \[([^\]]*)\]", first)
    if m:
        return f"allowed: {m.group(1)}"
    if "could not be converted to" in first:
        kind = first.rsplit("converted to ", 1)[1]
        words = {"integer": "an integer", "float": "a number", "bool": "true or false"}
        return "must be " + words.get(kind.lower(), kind)
    return first


class DataError(EvsimError, ValueError):
    """An input data file is malformed; the message names the file, the row and the column."""


class ProblemError(EvsimError, ValueError):
    """A `SlotProblem` or `SlotDecision` is inconsistent (shapes, bounds)."""


class SolverError(EvsimError, RuntimeError):
    """A solver did not return a solution; carries the status, the slot and the problem size."""

    def __init__(self, message: str, *, status: str = "", slot: int | None = None, n_ev: int | None = None):
        ctx = []
        if slot is not None:
            ctx.append(f"slot {slot}")
        if n_ev is not None:
            ctx.append(f"{n_ev} EVs")
        if status:
            ctx.append(f"status {status}")
        super().__init__(message + (f" ({', '.join(ctx)})" if ctx else ""))
        self.status = status
        self.slot = slot
        self.n_ev = n_ev


class OutputError(EvsimError, OSError):
    """The run directory or a result file could not be written (the message names the OS error)."""


class RunInterrupted(EvsimError):
    """The run was interrupted (Ctrl-C or SIGTERM); what was computed is kept, marked incomplete."""

    def __init__(self, message: str, *, signal: str = "SIGINT"):
        super().__init__(message)
        self.signal = signal


class Terminated(BaseException):
    """SIGTERM, raised where the process is, as Ctrl-C raises KeyboardInterrupt (a BaseException
    too: no ``except Exception`` takes it for an error)."""


EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}  # the shell's code for a process a signal stopped


def signal_name(exc_or_signum) -> str:
    """The signal an interruption came from: SIGTERM (`Terminated`, or its number) or SIGINT."""
    term = isinstance(exc_or_signum, Terminated) or exc_or_signum == signal.SIGTERM
    return "SIGTERM" if term else "SIGINT"


@contextlib.contextmanager
def sigterm_raises():
    """SIGTERM (``timeout``, ``kill``, a batch scheduler) raises `Terminated` wherever the process
    is, as Ctrl-C raises KeyboardInterrupt, so that what was computed can be kept; only in the main
    thread, where signals arrive. The previous handler comes back at the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
