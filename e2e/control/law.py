"""The control laws as pure functions of one frame's streams (volts), and the lag interpolation
of past commands: the loop's controllers (``e2e.control``) and the loop's linear model
(``e2e.stability``) both call these, so the two cannot disagree.

- the leaky integrator, Eq. 1: ``V(t) = k V(t-1) - g r(t)``;
- ``mix``, Eq. 8: ``V(t) = m V_pred + (1 - m)(k V(t-1) - g r(t))``;
- ``integral``, Eq. 11 (the paper's future work): the integrator driven by the predicted
  residual, ``V(t) = k V(t-1) - g (V(t-1) - V_pred) = (k - g) V(t-1) + g V_pred``;
- ``open``: ``V(t) = V_pred``.
"""
from __future__ import annotations

from typing import Callable

import numpy as np


def integrator_command(previous_v: np.ndarray, residual_v: np.ndarray, gain, leak) -> np.ndarray:
    """Eq. 1: ``k V(t-1) - g r(t)`` (``gain`` a number or one per actuator)."""
    return leak * previous_v - gain * residual_v


def predictive_command(law: str, v_pred: np.ndarray, previous_v: np.ndarray, residual_v: np.ndarray,
                       gain: float, leak: float, mixing: float) -> np.ndarray:
    """V(t) of ``law`` (module docstring: ``mix`` Eq. 8, ``integral`` Eq. 11, ``open``) from the
    prediction ``V_pred``, the previous command ``V(t-1)`` and the residual ``r(t)``."""
    if law == "mix":
        return mixing * v_pred + (1.0 - mixing) * integrator_command(previous_v, residual_v, gain, leak)
    if law == "integral":
        return (leak - gain) * previous_v + gain * v_pred
    if law == "open":
        return v_pred
    raise ValueError(f"unknown control law {law!r}")


def at_lag(ago: Callable[[int], np.ndarray], lag_frames: float) -> np.ndarray:
    """V(t - lag) from ``ago(n) = V(t - n)``: linear between V(t - n) and V(t - n - 1),
    n = floor(lag) >= 1 (a fractional loop delay or POL lag)."""
    n = int(np.floor(lag_frames))
    f = lag_frames - n
    if n < 1:
        raise ValueError(f"a lag of {lag_frames} frames needs the command of the current frame")
    if f == 0:
        return ago(n).copy()
    return (1 - f) * ago(n) + f * ago(n + 1)
