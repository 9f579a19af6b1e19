"""Counting and logging for the live session: rate-limited fault logs and latency percentiles. Pure (the clock is
injected)."""

from __future__ import annotations

import logging
import re
import time

import numpy as np

#: Percentiles are computed over this many most recent frames.
LATENCY_WINDOW = 4096


#: Keys a :class:`KindLog` limits apart at most; beyond that a new key is limited with its kind's other faults
#: (distinct keys can come from the network: memory stays bounded, and a flood of them is still limited).
MAX_KEYS = 1024
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def fault_key(kind: str, text: str) -> str:
    """A key for :class:`KindLog` that tells faults of one kind apart by their text with every number masked: a
    typo and another typo are two faults to say, a slider past the end sending 4.05, 4.1, 4.2... is one."""
    return f"{kind} {_NUMBER.sub('#', text)}"


class KindLog:
    """Logs a fault of each kind at most once per ``interval`` seconds, then how many more came meanwhile."""

    def __init__(self, logger, interval: float, clock=time.monotonic):
        self.logger, self.interval, self.clock = logger, interval, clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, kind: str, text: str, level: int = logging.WARNING, exc_info=None,
                 key: str | None = None) -> None:
        """``key``: what is limited together (default: the kind), e.g. one kind's distinct faults apart."""
        now = self.clock()
        key = kind if key is None else key
        if key not in self._last and len(self._last) >= MAX_KEYS:
            self._forget_idle(now)
            if len(self._last) >= MAX_KEYS:
                key = kind
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        more = self._suppressed.pop(key, 0)
        suffix = f" (and {more} more in the last {now - last:.0f} s)" if more else ""
        self.logger.log(level, "%s: %s%s", kind, text, suffix, exc_info=exc_info)
        self._last[key] = now

    def _forget_idle(self, now: float) -> None:
        """Forget the keys that limit nothing now (last logged an interval ago, nothing held back)."""
        for key in [k for k, t in self._last.items() if now - t >= self.interval and k not in self._suppressed]:
            del self._last[key]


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
