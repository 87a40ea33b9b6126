"""Logging that cannot flood: the first occurrence of a kind of trouble at WARNING, repeats at DEBUG.

A bad frame, a failing handler or a loop step that raises may repeat a thousand times a second; the
operator needs to hear of it once (the counters in /v1/status and /metrics say how often).
"""

from __future__ import annotations

import logging
from typing import Any


class LogOnce:
    """Log the first occurrence of each kind at WARNING and repeats at DEBUG."""

    def __init__(self, logger: logging.Logger) -> None:
        self._log = logger
        self._seen: set[str] = set()

    def __call__(self, kind: str, msg: str, *args: Any, exc_info: Any = None) -> None:
        level = logging.DEBUG if kind in self._seen else logging.WARNING
        self._seen.add(kind)
        self._log.log(level, msg, *args, exc_info=exc_info)
