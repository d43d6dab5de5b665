"""The AO time loop: turbulence, DM, PyWFS, reconstruction and control, frame by frame, writing the
RTC's telemetry streams.

Timing (sub-frame, so fractional delays are real): frame k integrates over [k, k+1) frame
periods; the turbulence is taken at the centre of the integration, and the WFS sees the DM
commands of the history interpolated at k - ``delay_frames`` (a command arrives on the DM
``delay_frames - 1`` frames after the end of its integration and is held: the frame's mean DM
shape is then that interpolation). The WFS responds to the frame's mean wavefront, which is
exact for the linear part of its response.
"""
from __future__ import annotations

import logging
from typing import Callable

import numpy as np

from .atmosphere import Atmosphere, seeing_arcsec
from .control import Controller, Listener, LoopFrame
from .control.pol import CommandHistory, pol_commands
from .dm import SparseInfluence
from .errors import LoopDivergedError
from .reconstruction import StackedReconstruction, row_space_basis
from .system import AOSystem
from .telemetry import Telemetry
from .vibration import Vibrations

log = logging.getLogger(__name__)


def _ptt_basis(system: AOSystem) -> np.ndarray:
    """Piston, tip and tilt on the support pixels, (n_sup, 3), orthonormal for the aperture
    weights: ``B.T @ (w * opd)`` are the coefficients, ``B @ c`` the shape."""
    x = np.asarray(system.grid.x)[system.support]
    y = np.asarray(system.grid.y)[system.support]
    w = np.sqrt(system.weights)
    q, _ = np.linalg.qr(np.stack([np.ones_like(x), x, y], axis=1) * w[:, None])
    return q / w[:, None]


class ClosedLoop:
    """One run of the loop. ``step()`` advances one frame; ``run(n)`` many, with telemetry.

    Attributes after a step: ``residual_opd_m`` (the frame's true residual OPD on the full pupil
    grid, m), ``residual_v`` (CM x [S - S_ref]), ``pol_v``, ``command_v``.

    Streams of ``last`` (RMS over actuators, nm of OPD): ``cl_filt_nm`` through the controller's
    CM (it changes at a swap), ``cl_full_nm`` through CM_full, and ``cl_ref_nm`` through one
    reference CM that stays the same for the whole run (``reference_cm``, default the POL
    reconstructor: the controlled modes at unit modal gains), so that two controllers with
    different modal gains are compared like with like; ``dm_rms_v`` the RMS DM command (V).
    """

    def __init__(self, system: AOSystem, atmosphere: Atmosphere, vibrations: Vibrations, controller: Controller,
                 noise_rng: np.random.Generator | None, pol_lag_frames: float | None = None,
                 pol_cm: np.ndarray | None = None, reference_cm: np.ndarray | None = None):
        cfg = system.config
        self.system = system
        self.atmosphere = atmosphere
        self.vibrations = vibrations
        self.controller = controller
        self.noise_rng = noise_rng
        self.frame_rate_hz = cfg.wfs.frame_rate_hz
        self.delay_frames = cfg.loop.delay_frames
        self.pol_lag_frames = cfg.controller.lag if pol_lag_frames is None else pol_lag_frames
        self.k = 0
        m = system.dm.num_actuators
        depth = int(np.ceil(max(self.delay_frames, self.pol_lag_frames))) + 2
        self.history = CommandHistory(depth, m)
        sup = system.support
        self._influence = SparseInfluence(system.dm.influence[sup])  # on the support pixels
        self._fit = np.ascontiguousarray(system.dm.fitting_matrix[:, sup]) if cfg.atmosphere.mode == "dm" else None
        self._ptt = _ptt_basis(system)
        self._w = system.weights.astype(np.float64)
        self._remove_ptt = cfg.atmosphere.remove_ptt
        self._k_h = 2 * np.pi / cfg.wfs.wavelength_m
        self._v2um = cfg.dm.volts_to_opd_um
        self.pol_cm = system.cm if pol_cm is None else pol_cm  # the POL reconstructor (m, n_slopes)
        # CL_ref: one reference CM for every controller of the run; when it is the POL
        # reconstructor (unit modal gains), its stream is the POL residual, computed anyway
        ref = self.pol_cm if reference_cm is None else reference_cm
        self._ref_is_pol = ref is self.pol_cm or np.array_equal(ref, self.pol_cm)
        self._ref_cm = None if self._ref_is_pol else ref
        self._slope_basis = row_space_basis(system.calibration.reconstructor)
        self.set_command_matrix(system.cm)
        self.listeners: list = []  # predictors in training, recorders: each frame is handed to them (listen)
        self._wfs_opd = np.zeros((system.n, system.n), dtype=np.float32)
        self._s_ref = system.s_ref.astype(np.float32)
        self.residual_opd_m = np.zeros(system.n * system.n)
        self._diverging = 0
        self.residual_v = np.zeros(m, np.float32)
        self.pol_v = np.zeros(m, np.float32)
        self.pol_full_v = np.zeros(m, np.float32)
        self.command_v = np.zeros(m, np.float32)
        self.turbulence_v = np.zeros(m, np.float32)
        self.slopes = np.zeros(len(self._s_ref), np.float32)  # the last frame's raw WFS slopes
        self.last = {}

    def set_command_matrix(self, cm: np.ndarray) -> None:
        """The controller's CM (e.g. the predictor's modal gains after a swap); CM_full and the
        POL reconstructor stay. One stacked reconstruction per frame gives all three."""
        matrices = [cm, self.system.cm_full, self.pol_cm] + ([] if self._ref_is_pol else [self._ref_cm])
        self.reconstruction = StackedReconstruction(self._slope_basis, matrices)

    def set_controller(self, controller: Controller, cm: np.ndarray | None = None) -> None:
        """Swap the controller in the middle of a run, as done on sky (and its CM if given); a
        listener that becomes the controller goes on learning, from each frame once."""
        self.controller = controller
        if cm is not None:
            self.set_command_matrix(cm)

    def swap_when_trained(self, predictor, cm: np.ndarray) -> bool:
        """Train, then swap (the paper's protocol on sky): once ``predictor``, a listener, is
        trained it drives the DM with its own CM ``cm``. True when it does (now or already)."""
        if self.controller is predictor:
            return True
        if not predictor.predictor_on:
            return False
        self.set_controller(predictor, cm)
        return True

    def listen(self, listener: Listener) -> None:
        """``listener`` is handed every frame from now on (once, even if it is the controller)."""
        if not any(other is listener for other in self.listeners):
            self.listeners.append(listener)

    def stop_listening(self, listener: Listener) -> None:
        """``listener`` is handed no frame from now on."""
        self.listeners = [other for other in self.listeners if other is not listener]

    def _learners(self) -> list:
        """The listeners, then the controller if it learns and is not one of them."""
        learners = list(self.listeners)
        if hasattr(self.controller, "observe") and not any(other is self.controller for other in learners):
            learners.append(self.controller)
        return learners

    # -- physics of one frame -----------------------------------------------------------------
    def turbulence_opd(self, t_s: float) -> np.ndarray:
        """Turbulence (+ vibrations, segment pistons) OPD on the support pixels (m)."""
        sup = self.system.support
        opd = self.atmosphere.opd_m(t_s).ravel()[sup].astype(np.float64)
        if self.vibrations:
            opd = opd + np.asarray(self.vibrations.opd_m(t_s)).ravel()[sup]
        if self._remove_ptt:
            opd = opd - self._project_ptt(opd)
        return opd + self.system.static_opd_m

    def _project_ptt(self, opd: np.ndarray) -> np.ndarray:
        coeffs = (self._ptt * self._w[:, None]).T @ opd
        return self._ptt @ coeffs

    def _dm_opd_m(self, volts: np.ndarray) -> np.ndarray:
        """The DM's OPD (m) on the support pixels for commands ``volts``."""
        return self._influence.opd(volts, self.system.dm.volts_to_opd_m)

    def jump(self, frames: int) -> None:
        """Move the loop's clock ``frames`` frames on without simulating them: the turbulence,
        vibrations and seeing are those of the new time, the loop's state (DM, commands,
        controller) what it was, so the next frames are a transient (run a burn-in)."""
        if frames < 0:
            raise ValueError("the loop's clock only moves forward")
        self.k += int(frames)

    def step(self) -> None:
        """Advance the loop by one frame."""
        t = (self.k + 0.5) / self.frame_rate_hz
        dm_mean_v = self.history.at_lag(self.delay_frames)
        turb = self.turbulence_opd(t)
        if self._fit is not None:  # turbulence played on the DM: fitted, no spatial frequency beyond it
            turb_v = self._fit @ turb.astype(np.float32)
            total_v, _ = self.system.dm.clip(turb_v + dm_mean_v)
            residual = self._dm_opd_m(total_v)
            self.turbulence_v = -turb_v
        else:
            residual = turb + self._dm_opd_m(dm_mean_v)
        sup = self.system.support
        self._wfs_opd.ravel()[sup] = residual
        slopes = self.system.wfs.measure(self._wfs_opd, self.noise_rng)
        self.slopes = slopes
        r, r_full, r_pol, *extra = self.reconstruction(slopes - self._s_ref)
        r_ref = r_pol if self._ref_is_pol else extra[0]
        pol = pol_commands(r_pol, self.history, self.pol_lag_frames)
        # the POL at unit gain on every calibrated mode (CM_full): the turbulence as the WFS sees
        # it, whatever the controller's modal gains (the frozen share is measured on it)
        self.pol_full_v = pol_commands(r_full, self.history, self.pol_lag_frames)
        frame = LoopFrame(t, r, pol, self.pol_full_v, self.history.ago(1))
        for learner in self._learners():
            learner.observe(frame)
        command = self.controller.step(frame)
        command, saturated = self.system.dm.clip(np.asarray(command, dtype=np.float32))
        self.history.append(command)
        self.residual_opd_m[:] = 0.0
        self.residual_opd_m[sup] = residual
        self.residual_v, self.pol_v, self.command_v = r, pol, command
        res_rms = self._rms(residual)
        turb_rms = self._rms(turb)
        self.last = dict(
            time_s=t,
            cl_filt_nm=float(np.sqrt(r @ r / r.size)) * self._v2um * 1e3,
            cl_full_nm=float(np.sqrt(r_full @ r_full / r_full.size)) * self._v2um * 1e3,
            cl_ref_nm=float(np.sqrt(r_ref @ r_ref / r_ref.size)) * self._v2um * 1e3,
            dm_rms_v=float(np.sqrt(command @ command / command.size)),
            residual_nm=res_rms * 1e9,
            strehl_h=float(np.exp(-(self._k_h * res_rms) ** 2)),
            r0_m=self.atmosphere.seeing(t),
            saturated=saturated,
            predictor_on=bool(self.controller.predictor_on),
        )
        self._check_divergence(res_rms, turb_rms)
        self.k += 1

    def _rms(self, opd: np.ndarray) -> float:
        mean = float(self._w @ opd)
        return float(np.sqrt(max(float(self._w @ (opd * opd)) - mean * mean, 0.0)))

    def _check_divergence(self, residual_rms: float, turbulence_rms: float) -> None:
        if not np.isfinite(residual_rms):
            raise LoopDivergedError(self._divergence_message())
        self._diverging = self._diverging + 1 if residual_rms > 3.0 * turbulence_rms else 0
        if self._diverging >= self.system.config.loop.divergence_frames:
            raise LoopDivergedError(self._divergence_message())

    def _divergence_message(self) -> str:
        c = self.system.config
        gain = getattr(self.controller, "gain", None) or getattr(getattr(self.controller, "cfg", None), "gain", "?")
        return (f"the loop diverged at frame {self.k} (t = {self.k / self.frame_rate_hz:.3f} s): the residual "
                f"exceeded three times the uncorrected turbulence for {c.loop.divergence_frames} frames; controller "
                f"'{self.controller.name}' (gain {gain}) is unstable for a delay of {self.delay_frames} frames. "
                "Lower its gain (or mixing); nothing was written.")

    # -- many frames --------------------------------------------------------------------------
    def run(self, n_frames: int, telemetry: Telemetry | None = None,
            on_frame: Callable[["ClosedLoop"], None] | None = None,
            progress: Callable[[int], None] | None = None) -> Telemetry | None:
        """Run ``n_frames`` frames, appending them to ``telemetry``."""
        for _ in range(n_frames):
            self.step()
            if telemetry is not None:
                telemetry.record(telemetry.filled, self.residual_v, self.pol_v, self.command_v, self.slopes,
                                 self.pol_full_v, seeing_arcsec=seeing_arcsec(self.last["r0_m"]), **self.last)
            if on_frame is not None:
                on_frame(self)
            if progress is not None:
                progress(1)
        return telemetry

