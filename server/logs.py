"""Logging that cannot flood: the first occurrence of a kind of trouble at WARNING, repeats at DEBUG.

A bad frame, a failing handler or a loop step that raises may repeat a thousand times a second; the
operator needs to hear of it once (the counters in /v1/status and /metrics say how often). Some
kinds name what radio input names (``reject:<EUI>`` for a refused join): the kinds remembered are
bounded, the oldest forgotten first, so that a stream of made-up EUIs cannot grow the table.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Any

MAX_KINDS = 1024
"""Kinds remembered per logger: a few dozen are fixed (ports, loops, MAC steps), the rest one per tag
in trouble; past this a forgotten kind may warn once more, which is all it costs."""


class LogOnce:
    """Log the first occurrence of each kind at WARNING and repeats at DEBUG (at most ``max_kinds``
    kinds remembered, least recently seen forgotten first)."""

    def __init__(self, logger: logging.Logger, max_kinds: int = MAX_KINDS) -> None:
        self._log = logger
        self._seen: OrderedDict[str, None] = OrderedDict()
        self.max_kinds = max_kinds

    def __call__(self, kind: str, msg: str, *args: Any, exc_info: Any = None) -> None:
        seen = kind in self._seen
        if seen:
            self._seen.move_to_end(kind)
        else:
            self._seen[kind] = None
            if len(self._seen) > self.max_kinds:
                self._seen.popitem(last=False)
        self._log.log(logging.DEBUG if seen else logging.WARNING, msg, *args, exc_info=exc_info)

    def __len__(self) -> int:
        return len(self._seen)
