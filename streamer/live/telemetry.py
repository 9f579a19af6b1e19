"""Counting and logging for the live session: rate-limited fault logs and latency percentiles. Pure (the clock is
injected)."""

from __future__ import annotations

import logging
import time

import numpy as np

#: Percentiles are computed over this many most recent frames.
LATENCY_WINDOW = 4096


#: Keys a :class:`KindLog` remembers before it forgets them all (each is a few dozen bytes).
MAX_KEYS = 4096


class KindLog:
    """Logs a fault of each kind at most once per ``interval`` seconds, then how many more came meanwhile."""

    def __init__(self, logger, interval: float, clock=time.monotonic):
        self.logger, self.interval, self.clock = logger, interval, clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, kind: str, text: str, level: int = logging.WARNING, exc_info=None,
                 key: str | None = None) -> None:
        """``key``: what is limited together (default: the kind), e.g. one kind's distinct refusals apart."""
        key = kind if key is None else key
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        more = self._suppressed.pop(key, 0)
        suffix = f" (and {more} more in the last {now - last:.0f} s)" if more else ""
        self.logger.log(level, "%s: %s%s", kind, text, suffix, exc_info=exc_info)
        if len(self._last) > MAX_KEYS:   # distinct keys from the network: bounded memory
            self._last.clear()
            self._suppressed.clear()
        self._last[key] = now


class ChangeLog:
    """Logs changes of a setting (a key each: a performer's Θ, a region's, a parameter, an output) at most once per
    ``interval`` seconds per key, and never loses the last one: a slider dragged on the page sends dozens of
    changes a second; the first is logged at once, the ones after it are held back, and :meth:`flush` (called
    about once a second, and at stop) logs the latest held back with how many it stands for. So the log always
    ends with the value in effect."""

    def __init__(self, logger, interval: float = 1.0, clock=time.monotonic):
        self.logger, self.interval, self.clock = logger, interval, clock
        self._last: dict[str, float] = {}
        self._held: dict[str, tuple[str, int]] = {}

    def __call__(self, key: str, text: str) -> None:
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            _, count = self._held.get(key, ("", 0))
            self._held[key] = (text, count + 1)
            return
        self._held.pop(key, None)  # superseded by this one, which is logged
        self.logger.info("%s", text)
        self._last[key] = now

    def flush(self, force: bool = False) -> None:
        """Log what has been held back for at least ``interval`` (everything with ``force``)."""
        now = self.clock()
        for key, (text, count) in list(self._held.items()):
            if force or now - self._last[key] >= self.interval:
                del self._held[key]
                extra = f" (the last of {count} changes in {now - self._last[key]:.1f} s)" if count > 1 else ""
                self.logger.info("%s%s", text, extra)
                self._last[key] = now


class LatencyWindow:
    """The last :data:`LATENCY_WINDOW` durations (ns) and their percentiles in ms."""

    def __init__(self, size: int = LATENCY_WINDOW):
        # A Python list as the ring: adding (twice a frame) is a list store, not a numpy item assignment; the
        # percentiles (once a second at most) convert it.
        self._values = [0] * size
        self._size = size
        self._count = 0

    def add(self, ns: int) -> None:
        count = self._count
        self._values[count % self._size] = ns
        self._count = count + 1

    def summary(self) -> dict:
        n = min(self._count, len(self._values))
        if n == 0:
            return {"count": 0, "p50": None, "p99": None, "max": None}
        values = np.array(self._values[:n], dtype=np.int64) / 1e6
        p50, p99 = np.percentile(values, [50, 99])
        return {"count": int(self._count), "p50": round(float(p50), 4), "p99": round(float(p99), 4),
                "max": round(float(values.max()), 4)}
