"""Where library log lines go. Library code logs through ``logging.getLogger(__name__)`` (all
under the ``uavid3d`` logger) and never prints to stderr; the program that runs it decides
where the lines go. :func:`to_stderr` is that decision for the command line and for the worker
processes it starts: bare messages (as the tools print them) on the current ``sys.stderr``."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable


class _Stderr(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (tests and tqdm swap it)."""

    stream = property(lambda self: sys.stderr, lambda self, value: None)


def to_stderr(level: int = logging.INFO) -> Callable[[], None]:
    """Show ``uavid3d`` records of ``level`` and above on stderr; returns a function that puts
    the logger back as it was. Records still propagate, so a host program's own handlers (and
    pytest's caplog) see them too."""
    log = logging.getLogger("uavid3d")
    old_level, handler = log.level, _Stderr()
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.setLevel(level)
    log.addHandler(handler)

    def undo() -> None:
        log.removeHandler(handler)
        log.setLevel(old_level)

    return undo
