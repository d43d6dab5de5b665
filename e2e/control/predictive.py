"""Predictive controllers as on the Keck RTC: a predictor (EOF, Eq. 4, or RLMMSE, Eqs. 5-7) of the
POL commands and a control law (Eq. 8 mixing, Eq. 11 integral action, or pure prediction).

Training: while the predictor is not yet enabled the controller runs the leaky integrator
(Eq. 1) with its own gain and leak and stores the training stream (POL commands, or the
closed-loop residuals when ``train_on = "closed_loop"``). EOF is fitted once ``training_frames``
frames are stored (and again every ``retrain_every_s`` on the latest frames); RLMMSE updates
from the first frame and is enabled after ``training_frames`` updates, then keeps updating
every frame.

Laws (``V_pred`` is the predicted DM command for ``lag`` frames ahead; sign convention of
:mod:`e2e.control`):
- ``mix``  (Eq. 8):  ``V(t) = m V_pred + (1 - m)(k V(t-1) - g r(t))``, with ``V(t-1)`` the command
  register (the previous DM command);
- ``integral`` (Eq. 11, the paper's future work): the integrator driven by the predicted residual,
  ``V(t) = k V(t-1) - g (V(t-1) - V_pred) = (k - g) V(t-1) + g V_pred``;
- ``open``: ``V(t) = V_pred`` (m = 1).

With ``train_on = "closed_loop"`` the predictor forecasts the closed-loop residual ``r(t + lag)``
(the paper's proposed cure for the ~60 Hz peak that a POL-trained EOF leaves); the command that
cancels it is ``V_pred = V(t-1) - r_pred``, used in the same laws.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..config.system import ControllerConfig
from ..errors import UserError
from .eof import EOFPredictor, FitError
from .law import integrator_command, predictive_command
from .pol import RingBuffer
from .regressors import lag_frames
from .rlmmse import RLMMSEPredictor

log = logging.getLogger(__name__)


def training_capacity(cfg: ControllerConfig) -> int:
    """Frames the training buffer holds: the training set plus the history and the lag."""
    return cfg.training_frames + cfg.order + lag_frames(cfg.lag)


class PredictiveController:
    """EOF or RLMMSE prediction with a control law; the integrator until it is trained."""

    def __init__(self, cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                 max_frames: int | None = None, skip_frames: int = 0):
        if cfg.kind not in ("eof", "rlmmse"):
            raise ValueError(f"not a predictor: {cfg.kind!r}")
        self.cfg = cfg
        self.name = cfg.kind
        self.frame_rate_hz = frame_rate_hz
        m = len(actuator_ij)
        self.frames_seen = 0
        self.skip_frames = int(skip_frames)  # the loop's closing transient is not training data
        self.enabled = False
        self._since_fit = 0
        self.fit_seconds: list[float] = []
        if cfg.kind == "eof":
            self.predictor = EOFPredictor(cfg.order, cfg.alpha, cfg.lag, cfg.spatial_order, actuator_ij,
                                          relative_alpha=True)
            capacity = training_capacity(cfg) if max_frames is None else min(training_capacity(cfg), max_frames)
            self.buffer = RingBuffer(max(capacity, 1), m)
        else:
            # RLMMSE keeps its own recent frames; alpha plays the part of its initial ridge delta
            self.predictor = RLMMSEPredictor(cfg.order, max(cfg.spatial_order, 1), cfg.lag, actuator_ij,
                                             cfg.forgetting, delta=max(cfg.alpha, 1e-6))
            self.buffer = None

    @property
    def predictor_on(self) -> bool:
        return self.enabled

    # -- training -----------------------------------------------------------------------------
    def observe(self, residual_v: np.ndarray, pol_v: np.ndarray) -> None:
        """Ingest one frame of the training stream (POL, or the closed-loop residual), whichever
        controller drives the DM; EOF is fitted when enough frames are stored or a retrain is due."""
        if self.skip_frames > 0:
            self.skip_frames -= 1
            return
        sample = residual_v if self.cfg.train_on == "closed_loop" else pol_v
        self.frames_seen += 1
        if self.cfg.kind == "rlmmse":
            self.predictor.update(sample)
            if not self.enabled and self.predictor.n_updates >= self.cfg.training_frames:
                self.enabled = True
                log.info("RLMMSE enabled after %d updates", self.predictor.n_updates)
            return
        self.buffer.append(sample)
        self._since_fit += 1
        retrain = int(round(self.cfg.retrain_every_s * self.frame_rate_hz))
        if (not self.enabled and self.frames_seen >= training_capacity(self.cfg)) or \
                (self.enabled and retrain > 0 and self._since_fit >= retrain):
            self.fit()

    def fit(self) -> None:
        """Fit EOF (Eq. 4) on the latest ``training_frames`` stored frames and enable it."""
        t0 = time.perf_counter()
        try:
            self.predictor.fit(self.buffer.latest())
        except FitError as exc:  # follows from the config (alpha, training): the user's to fix
            raise UserError(f"the EOF predictor cannot be fitted on its {len(self.buffer)} training frames "
                            f"with alpha = {self.cfg.alpha:g}: {exc}") from None
        self.fit_seconds.append(time.perf_counter() - t0)
        self.enabled = True
        self._since_fit = 0
        log.info("EOF fitted on %d frames in %.2f s", len(self.buffer), self.fit_seconds[-1])

    def _prediction(self) -> np.ndarray:
        if self.cfg.kind == "rlmmse":
            return self.predictor.predict()
        return self.predictor.predict(self.buffer.latest(self.cfg.order))

    # -- control ------------------------------------------------------------------------------
    def step(self, residual_v: np.ndarray, pol_v: np.ndarray, previous_v: np.ndarray) -> np.ndarray:
        c = self.cfg
        closed = c.train_on == "closed_loop"
        self.observe(residual_v, pol_v)
        if not self.enabled:
            return integrator_command(previous_v, residual_v, c.gain, c.leak)
        predicted = self._prediction()
        v_pred = previous_v - predicted if closed else predicted
        return predictive_command(c.law, v_pred, previous_v, residual_v, c.gain, c.leak, c.mixing)


def make_controller(cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                    max_frames: int | None = None, skip_frames: int = 0):
    """The controller of a ``[controller]`` / ``[predictor]`` section (``max_frames``: the run's
    length, so a short run does not allocate a training buffer it cannot fill; ``skip_frames``:
    the first frames, the loop closing, are not used for training)."""
    from . import LeakyIntegrator

    if cfg.kind == "integrator":
        return LeakyIntegrator(cfg.gain, cfg.leak)
    return PredictiveController(cfg, actuator_ij, frame_rate_hz, max_frames, skip_frames)
