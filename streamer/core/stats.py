"""Statistics of the NMF weights: the mean m_i and standard deviation s_i of each weight row (Eq. 5 and 6).

Offline they are computed once over the calibration. Live they can follow the performer: an exponentially
weighted mean and variance, seeded from the calibration, with a time constant in seconds. The update uses the
frames' own time stamps (the core reads no clock), so a stream with dropped frames decays by elapsed time, not
by frame count.
"""

from __future__ import annotations

import math

import numpy as np


class WeightStats:
    """Mean and standard deviation of each weight, frozen or running.

    Args:
        mean, std: (r,) seed values (the calibration's).
        time_constant: seconds; None keeps the seed values for ever (``frozen``).
    """

    def __init__(self, mean: np.ndarray, std: np.ndarray, time_constant: float | None = None):
        self.mean = np.array(mean, dtype=np.float64)
        self.var = np.array(std, dtype=np.float64) ** 2
        self.time_constant = time_constant
        self._last_time: float | None = None

    @property
    def frozen(self) -> bool:
        return self.time_constant is None

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var)

    def advance(self, time: float) -> float:
        """Move the clock to ``time`` (seconds) and return the weight the frame there gets, alpha = 1 - exp(-dt /
        time constant) (0: no update: frozen, the first frame, or time not moving on). A caller that folds the
        weights in itself (the compiled selective step) applies :meth:`update`'s arithmetic with it."""
        if self.time_constant is None:
            return 0.0
        if self._last_time is None:
            dt = 0.0
        else:
            dt = max(0.0, time - self._last_time)
        self._last_time = time
        if dt <= 0.0:
            return 0.0
        return 1.0 - math.exp(-dt / self.time_constant)

    def update(self, weights: np.ndarray, time: float) -> None:
        """Fold one frame's weights (r,) in; ``time`` in seconds. No-op when frozen."""
        alpha = self.advance(time)
        if alpha <= 0.0:
            return
        delta = weights - self.mean
        self.mean += alpha * delta
        # West's incremental form of an exponentially weighted variance.
        self.var = (1.0 - alpha) * (self.var + alpha * delta * delta)
