"""Controllers of the Keck PyWFS loop: the leaky integrator (Eq. 1), POL reconstruction and the
predictive control laws (Eqs. 8 and 11), all behind one small interface.

Sign convention. The residual in DM-command space ``r(t) = CM [S(t) - S_ref]`` (volts) is the
command whose OPD reproduces the residual wavefront (turbulence plus DM). The leaky integrator
of Eq. 1, ``V(t) = k V(t-1) - g r(t)``, is then a negative feedback, and the pseudo-open-loop
commands are ``w(t) = V(t - lag) - r(t)``: the DM command that would cancel the turbulence seen
at frame t, so a predictor's output ``V_pred`` is directly a DM command (as in Eq. 8). The
paper's text writes the POL as "residual plus previous commands" in the opposite sign convention
for the residual; the physics is the same.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .law import integrator_command


@dataclass(frozen=True)
class LoopFrame:
    """What the loop measured at one frame, handed once to every listener and to the controller
    (valid while the frame is processed: the arrays are the loop's own)."""

    time_s: float  # the frame's mid-integration time (s)
    residual_v: np.ndarray  # r(t) = CM [S(t) - S_ref] through the controller's CM (V)
    pol_v: np.ndarray  # w(t) = V(t - lag) - r_pol(t), the POL a predictor trains on (V)
    pol_full_v: np.ndarray  # the POL through CM_full, every calibrated mode at unit gain (V)
    previous_v: np.ndarray  # V(t-1), the previous DM command (V)


class Controller(Protocol):
    """What the loop needs from a controller: the next DM command from this frame's streams.

    A controller keeps no history of its own commands: V(t-1) is the frame's ``previous_v``, the
    command the DM applied (clipped to its stroke). So a controller swapped in mid-run starts from
    the command in place (no bump), and clipping cannot wind an integrator up."""

    name: str

    @property
    def predictor_on(self) -> bool: ...

    def step(self, frame: LoopFrame) -> np.ndarray:
        """DM command V(t) (volts) from the frame's r(t), POL w(t) and previous command V(t-1)."""
        ...


class Listener(Protocol):
    """What learns from the loop's frames (a predictor in training, a recorder): the loop hands it
    each frame once, whichever controller drives the DM; a controller that has ``observe`` is
    handed it too, before its ``step``."""

    def observe(self, frame: LoopFrame) -> None: ...


class LeakyIntegrator:
    """Eq. 1: ``V(t) = k V(t-1) - g CM [S(t) - S_ref]``; ``k`` the leak, ``g`` the gain (the LO/HO
    modal gains are inside CM)."""

    name = "integrator"
    predictor_on = False

    def __init__(self, gain: float, leak: float):
        self.gain = float(gain)
        self.leak = float(leak)

    def step(self, frame: LoopFrame) -> np.ndarray:
        return integrator_command(frame.previous_v, frame.residual_v, self.gain, self.leak)


def integrator_rejection(freq_hz: np.ndarray, frame_rate_hz: float, gain: float, leak: float,
                         delay_frames: float) -> np.ndarray:
    """Analytic rejection transfer function |r/T|^2 of the leaky integrator with a fractional delay.

    With ``d = n + f`` frames, the WFS of frame k sees the commands interpolated at k - d,
    ``D_k = (1 - f) V_{k-n} + f V_{k-n-1}``, so the plant is ``H(z) = z^-n ((1 - f) + f z^-1)`` and
    the controller ``C(z) = -g / (1 - k z^-1)``: ``RTF = 1 / (1 + g H(z) / (1 - k z^-1))``.
    """
    z = np.exp(2j * np.pi * np.asarray(freq_hz) / frame_rate_hz)
    n = int(np.floor(delay_frames))
    f = delay_frames - n
    plant = z ** (-n) * ((1 - f) + f / z)
    return np.abs(1.0 / (1.0 + gain * plant / (1.0 - leak / z))) ** 2
