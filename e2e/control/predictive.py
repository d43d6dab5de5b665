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
from . import LoopFrame
from .eof import EOFPredictor, FitError
from .law import integrator_command, predictive_command
from .pol import RingBuffer
from .regressors import lag_frames
from .rlmmse import RLMMSEPredictor

log = logging.getLogger(__name__)


def training_capacity(cfg: ControllerConfig) -> int:
    """Frames the training buffer holds: the training set plus the history and the lag."""
    return cfg.training_frames + cfg.order + lag_frames(cfg.lag)


class EOFStrategy:
    """EOF (Eq. 4) as trained on the RTC: the training stream stored, the filter fitted once
    ``training_frames`` frames (with the history and the lag) are stored, and again every
    ``retrain_every_s`` on the latest frames."""

    def __init__(self, cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                 max_frames: int | None = None):
        self.cfg = cfg
        self.model = EOFPredictor(cfg.order, cfg.alpha, cfg.lag, cfg.spatial_order, actuator_ij, relative_alpha=True)
        capacity = training_capacity(cfg) if max_frames is None else min(training_capacity(cfg), max_frames)
        self.buffer = RingBuffer(max(capacity, 1), len(actuator_ij))
        self.retrain_frames = int(round(cfg.retrain_every_s * frame_rate_hz))
        self.trained = False
        self.frames_seen = 0
        self._since_fit = 0
        self.fit_seconds: list[float] = []

    def learn(self, sample: np.ndarray) -> None:
        """Store one frame of the training stream; fit when enough are stored or a retrain is due."""
        self.frames_seen += 1
        self.buffer.append(sample)
        self._since_fit += 1
        if (not self.trained and self.frames_seen >= training_capacity(self.cfg)) or \
                (self.trained and self.retrain_frames > 0 and self._since_fit >= self.retrain_frames):
            self.fit()

    def fit(self) -> None:
        """Fit EOF (Eq. 4) on the latest ``training_frames`` stored frames."""
        t0 = time.perf_counter()
        try:
            self.model.fit(self.buffer.latest())
        except FitError as exc:  # follows from the config (alpha, training): the user's to fix
            raise UserError(f"the EOF predictor cannot be fitted on its {len(self.buffer)} training frames "
                            f"with alpha = {self.cfg.alpha:g}: {exc}") from None
        self.fit_seconds.append(time.perf_counter() - t0)
        self.trained = True
        self._since_fit = 0
        log.info("EOF fitted on %d frames in %.2f s", len(self.buffer), self.fit_seconds[-1])

    def predict(self) -> np.ndarray:
        """The predicted stream ``lag`` frames ahead, from the latest ``order`` frames."""
        return self.model.predict(self.buffer.latest(self.cfg.order))


class RLMMSEStrategy:
    """RLMMSE (Eqs. 5-7): updated from the first frame, on after ``training_frames`` updates, and
    updated every frame after; ``delta`` its initial ridge."""

    def __init__(self, cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                 max_frames: int | None = None):
        self.cfg = cfg
        self.model = RLMMSEPredictor(cfg.order, max(cfg.spatial_order, 1), cfg.lag, actuator_ij, cfg.forgetting,
                                     delta=max(cfg.delta, 1e-6))
        self.trained = False
        self.fit_seconds: list[float] = []  # none: it never fits in one go

    def learn(self, sample: np.ndarray) -> None:
        """One recursive update (Eq. 7)."""
        self.model.update(sample)
        if not self.trained and self.model.n_updates >= self.cfg.training_frames:
            self.trained = True
            log.info("RLMMSE enabled after %d updates", self.model.n_updates)

    def predict(self) -> np.ndarray:
        """The predicted stream ``lag`` frames ahead."""
        return self.model.predict()


#: the predictor of each ``kind``: one interface (``learn``, ``trained``, ``predict``, ``fit_seconds``)
STRATEGIES = {"eof": EOFStrategy, "rlmmse": RLMMSEStrategy}


class PredictiveController:
    """A predictor (:data:`STRATEGIES`) with a control law; the integrator until it is trained."""

    def __init__(self, cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                 max_frames: int | None = None, skip_frames: int = 0):
        if cfg.kind not in STRATEGIES:
            raise ValueError(f"not a predictor: {cfg.kind!r}")
        self.cfg = cfg
        self.name = cfg.kind
        self.strategy = STRATEGIES[cfg.kind](cfg, actuator_ij, frame_rate_hz, max_frames)
        self.skip_frames = int(skip_frames)  # the loop's closing transient is not training data

    @property
    def predictor_on(self) -> bool:
        return self.strategy.trained

    @property
    def fit_seconds(self) -> list[float]:
        return self.strategy.fit_seconds

    def observe(self, frame: LoopFrame) -> None:
        """Learn from one frame of the training stream (its POL, or its closed-loop residual),
        whichever controller drives the DM (the loop hands each frame once)."""
        if self.skip_frames > 0:
            self.skip_frames -= 1
            return
        self.strategy.learn(frame.residual_v if self.cfg.train_on == "closed_loop" else frame.pol_v)

    def step(self, frame: LoopFrame) -> np.ndarray:
        """The DM command (V): the integrator (Eq. 1) until trained, then the law of the predicted
        command (Eqs. 8, 11 or open; with ``train_on = "closed_loop"``, ``V_pred = V(t-1) - r_pred``)."""
        c = self.cfg
        if not self.predictor_on:
            return integrator_command(frame.previous_v, frame.residual_v, c.gain, c.leak)
        predicted = self.strategy.predict()
        v_pred = frame.previous_v - predicted if c.train_on == "closed_loop" else predicted
        return predictive_command(c.law, v_pred, frame.previous_v, frame.residual_v, c.gain, c.leak, c.mixing)


def make_controller(cfg: ControllerConfig, actuator_ij: np.ndarray, frame_rate_hz: float,
                    max_frames: int | None = None, skip_frames: int = 0):
    """The controller of a ``[controller]`` / ``[predictor]`` section (``max_frames``: the run's
    length, so a short run does not allocate a training buffer it cannot fill; ``skip_frames``:
    the first frames, the loop closing, are not used for training)."""
    from . import LeakyIntegrator

    if cfg.kind == "integrator":
        return LeakyIntegrator(cfg.gain, cfg.leak)
    return PredictiveController(cfg, actuator_ij, frame_rate_hz, max_frames, skip_frames)
