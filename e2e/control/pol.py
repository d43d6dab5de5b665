"""Pseudo-open-loop (POL) reconstruction from the RTC streams, and the ring buffers that hold them.

``w(t) = V(t - lag) - CM [S(t) - S_ref]`` (see the sign convention in ``e2e.control``): the current
residual in DM-command space and the DM commands ``lag`` frames behind. Integer lags (1, 2) as at
Keck, and non-integer lags (the paper's future work: the real delay is 1.7 frames) by linear
interpolation of the command history.
"""
from __future__ import annotations

import numpy as np

from .law import at_lag


class RingBuffer:
    """The latest ``capacity`` vectors of one stream (float32), oldest first when read."""

    def __init__(self, capacity: int, width: int, dtype=np.float32):
        self.capacity = int(capacity)
        self._data = np.zeros((self.capacity, width), dtype=dtype)
        self.count = 0  # vectors ever appended

    def append(self, vector: np.ndarray) -> None:
        self._data[self.count % self.capacity] = vector
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    def ago(self, frames: int) -> np.ndarray:
        """The vector appended ``frames`` appends ago (1 = the latest)."""
        if not 1 <= frames <= len(self):
            raise IndexError(f"{frames} frames ago is not in the buffer ({len(self)} held)")
        return self._data[(self.count - frames) % self.capacity]

    def latest(self, n: int | None = None) -> np.ndarray:
        """The latest ``n`` vectors (default all held), shape (n, width), in time order."""
        n = len(self) if n is None else min(n, len(self))
        idx = (np.arange(self.count - n, self.count)) % self.capacity
        return self._data[idx]


class CommandHistory(RingBuffer):
    """The DM commands V(t-1), V(t-2), ... with fractional-lag interpolation. It starts full of
    zeros: before the loop starts, the DM is flat."""

    def __init__(self, capacity: int, width: int):
        super().__init__(capacity, width)
        self.count = self.capacity

    def at_lag(self, lag_frames: float) -> np.ndarray:
        """V(t - lag), linear interpolation between V(t-n) and V(t-n-1), n = floor(lag) >= 1
        (:func:`e2e.control.law.at_lag`)."""
        return at_lag(self.ago, lag_frames)


def pol_commands(residual_v: np.ndarray, history: CommandHistory, lag_frames: float) -> np.ndarray:
    """POL commands (V): ``V(t - lag) - r(t)``, the DM command cancelling the turbulence at t."""
    return history.at_lag(lag_frames) - residual_v
