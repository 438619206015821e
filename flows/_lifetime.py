"""What the command line does so that a run leaves nothing behind and speaks in one line.

The temporary Prefect server of a run without ``PREFECT_API_URL`` is started here, from
the main thread, with a parent-death signal: killed in any way, the ``trajcal`` process
takes the server with it (Prefect's own start-up leaves it running, re-parented to PID 1,
when its parent is SIGKILLed). Prefect's console tracebacks are cut to their message line
unless ``--debug`` asks for them; the Prefect logs keep them whole.
"""

from __future__ import annotations

import contextlib
import logging
import subprocess
import types
from collections.abc import Iterator
from typing import Any

from calibration._errors import TrajcalError
from calibration.simulation import ending_with_parent


def start_temporary_server():
    """Start Prefect's temporary server (when no PREFECT_API_URL is set) so that it dies with this process.

    Returns the server, or None when runs go to a configured server.
    """
    from prefect.server.api import server as server_module
    from prefect.settings import get_current_settings

    if get_current_settings().api.url:
        return None

    class _ServerEndingWithParent(server_module.SubprocessASGIServer):
        def _run_uvicorn_command(self) -> subprocess.Popen:
            with _popen_ending_with_parent(server_module):
                return super()._run_uvicorn_command()

    # Prefect keeps one temporary server per port (None: any); the first made is the one
    # every later SubprocessASGIServer() call returns.
    server = _ServerEndingWithParent()
    try:
        server.start()
    except RuntimeError as exc:  # Prefect's own line says only that it timed out
        if "ephemeral Prefect API server" not in str(exc):
            raise
        raise TrajcalError(server_timeout_message(get_current_settings().server.ephemeral.startup_timeout_seconds)
                           ) from exc
    _started.append(server)
    return server


def server_timeout_message(timeout_s: float) -> str:
    """Return what to do when Prefect's temporary server did not answer within ``timeout_s``."""
    return (f"Prefect's temporary server did not answer within {timeout_s:g} s (a busy machine?). Run the "
            "same command again when the load is lower, allow it longer with "
            "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=600, or point PREFECT_API_URL at a running "
            "Prefect server (prefect server start).")


_started: list = []


def stop_temporary_server() -> None:
    """Send what Prefect still holds (logs, events) and stop the temporary server, if this process started one.

    On an error, so that the server's goodbye comes before the error line, not after it.
    """
    if not _started:
        return
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=10)
        EventsWorker.drain_all(timeout=10)
    except Exception:  # noqa: BLE001 - best effort: the server stops anyway
        pass
    _started.pop().stop()


@contextlib.contextmanager
def _popen_ending_with_parent(module: Any) -> Iterator[None]:
    """Within the block, ``module``'s subprocess.Popen starts children that end with this process."""
    real = module.subprocess
    shim: Any = types.ModuleType("subprocess")  # Any: its Popen is replaced below
    shim.__dict__.update(vars(real))

    def popen(args, *rest, **options):
        return real.Popen(ending_with_parent(args), *rest, **options)

    shim.Popen = popen
    module.subprocess = shim
    try:
        yield
    finally:
        module.subprocess = real


class _MessageOnly(logging.Formatter):
    """Format a record with its message only: no traceback, no stack."""

    def __init__(self, inner: logging.Formatter | None) -> None:
        super().__init__()
        self.inner = inner or logging.Formatter()

    def format(self, record: logging.LogRecord) -> str:
        bare = logging.makeLogRecord(record.__dict__)
        bare.exc_info, bare.exc_text, bare.stack_info = None, None, None
        return self.inner.format(bare)


def quiet_prefect_tracebacks() -> None:
    """Cut tracebacks out of what Prefect logs to the terminal (the API log keeps them)."""
    loggers = [logging.getLogger(), *(logging.getLogger(name) for name in ("uvicorn", "fastapi",
                                                                          "prefect._internal"))]
    for logger in loggers:
        for handler in logger.handlers:
            if isinstance(handler, logging.StreamHandler) and not isinstance(handler.formatter, _MessageOnly):
                handler.setFormatter(_MessageOnly(handler.formatter))
