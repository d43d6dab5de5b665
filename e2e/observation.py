"""`pwfc observe`: one ADI dataset as on sky, the protocol. The integrator (``[controller]``) for
``frames_per_controller`` NIRC2 frames, the swap to the predictor (``[predictor]``), the
``drop_frames`` contaminated frames, the predictor for as many frames. How each frame is made
from the AO loop is :mod:`e2e.frames`; its files are :mod:`e2e.dataset_files` (docs/FORMATS.md;
the NIRC2 raw files of ``--raw`` :mod:`e2e.nirc2_raw`), its summary :mod:`e2e.dataset_summary`.

The predictor is trained on the POL telemetry of the integrator half, as on sky; when the
simulated integrator segments hold fewer than its ``training_frames`` frames, the integrator keeps
running (AO only, no science frame, no sky time) until it is trained, standing for the minute of
telemetry the RTC collects during the integrator frames.

``observation.protocol = "paired"``: the integrator runs (AO only) until the predictor is
trained, then the whole state that evolves with the sky (:class:`e2e.frames.SkyState`:
turbulence, loop, predictor, quasi-statics, WFS and detector random streams, sky clock) is
forked; the integrator runs the ``drop_frames`` and its science frames on one copy, the
predictor (swapped in at the fork) the same frames on the other, so both see the same stretch of
sky, new to the predictor.
"""
from __future__ import annotations

import copy
import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import dataset_files
from .config import Config, ConfigError, require_observable
from .control.predictive import make_controller, training_capacity
from .dataset_summary import dataset_summary
from .frames import FrameMaker, SkyState
from .frozen_share import NOT_MEASURED, PolRecorder, measured_frozen_share
from .io import atomic_write_json
from .rng import rng_for
from .science import FrameSchedule, ScienceCamera
from .simulation import make_loop, settle_frames
from .stability import predictor_loop_radius
from .system import AOSystem, build_system
from .threads import single_threaded_blas

log = logging.getLogger(__name__)


def reference_opd(cfg: Config, system: AOSystem, camera: ScienceCamera, rcond: float = 1e-3) -> np.ndarray:
    """WFS-path OPD that S_ref encodes (m, full pupil grid): minus the NCPA's projection on the
    modes the integrator controls (the first ``num_modes``, those of nonzero modal gain), a
    weighted least-squares fit of the NCPA by their DM shapes over the pupil (singular values
    below ``rcond`` x the largest dropped). A projection: its RMS never exceeds the NCPA's.

    (The modal coefficients cannot be taken through pinv(M2C): 350 modes on 349 actuators make
    M2C singular, condition number 1e17, and its truncated pseudo-inverse amplified a 50 nm NCPA
    into a 100 um reference.)"""
    if not cfg.science.ncpa_calibrated or not np.any(camera.ncpa_opd):
        return np.zeros(system.n * system.n)
    if camera.grid.shape[0] != system.n:
        raise ConfigError("science.ncpa_calibrated needs science.pupil_pixels equal to telescope.pupil_pixels.")
    n_modes = cfg.controller.num_modes
    controlled = np.flatnonzero(system.calibration.modal_gains(cfg.controller)[:n_modes] > 0)
    shapes = system.dm.opd_m(system.calibration.m2c[:, controlled]).astype(float)  # (n_pix, modes), m per nm
    sup, w = system.support, np.sqrt(system.weights)
    ncpa = np.asarray(camera.ncpa_opd, dtype=float).ravel()
    coeffs = np.linalg.lstsq(shapes[sup] * w[:, None], ncpa[sup] * w, rcond=rcond)[0]
    return -(shapes @ coeffs)


class Observation:
    """One observed dataset while it runs: the protocol (train, swap, the halves, the fork)."""

    def __init__(self, cfg: Config, out_dir: Path, progress: Callable[[int], None] | None = None):
        require_observable(cfg)
        self.cfg, self.out = cfg, Path(out_dir)
        self.t_start = time.perf_counter()
        flat = build_system(cfg)
        camera = ScienceCamera.from_config(cfg.science, cfg.target, flat.grid, flat.aperture, rng_for(cfg.seed, "science"))
        self.system = flat.with_reference(reference_opd(cfg, flat, camera))  # S_ref encodes the NCPA
        self.settle_frames = settle_frames(cfg)
        predictor = make_controller(cfg.predictor, self.system.dm.actuator_ij, cfg.wfs.frame_rate_hz,
                                    skip_frames=self.settle_frames)
        self.predictor_cm = self.system.calibration.command_matrix(cfg.predictor)
        loop = make_loop(cfg, self.system, pol_controller=cfg.predictor)
        self.state = SkyState(loop, predictor, camera, rng_for(cfg.seed, "detector"))
        self.frames = FrameMaker(cfg, FrameSchedule.of(cfg), progress)
        self.training_frames_run = 0
        self.predictor_radius = None
        self.frozen_flow = dict(NOT_MEASURED)  # until trained
        self.ao_jumps = {}  # per half, the AO clock's jumps from its branch's start to its last frame

    def run(self) -> dict:
        halves = {}
        try:
            if self.cfg.observation.protocol == "paired":
                self._run_paired(halves)
            else:
                self._run_sequential(halves)
        except BaseException:
            for half in halves.values():
                if half.cube.tmp.exists():
                    half.cube.abort()
            raise
        return self._write_products(halves)

    def _run_sequential(self, halves: dict) -> None:
        """As on sky: the integrator's frames (after the loop has settled), training, the swap,
        the predictor's frames."""
        self.frames.run_ao(self.state, self.settle_frames)
        self._half(halves, "integrator", drop=False)
        self.train()
        self._swap()
        self._half(halves, "predictor")

    def _run_paired(self, halves: dict) -> None:
        """Train, fork the state, both controllers on the same stretch of sky."""
        self.train()
        fork = self.fork()
        self._half(halves, "integrator")  # its dropped frames: the same stretch as the predictor's swap
        self.state = fork
        self._swap()
        self._half(halves, "predictor")

    def _half(self, halves: dict, name: str, drop: bool = True) -> None:
        """One controller's science frames, written, after the dropped frames if ``drop``."""
        jumps = self.state.jumps
        if drop:
            self._dropped_frames()
        half = halves[name] = self.frames.start_half(self.state, dataset_files.new_half(
            self.out, name, self.cfg, self.system, self.state.camera, self.frames.schedule.ao_frames))
        for _ in range(half.n_frames):
            self.frames.science_frame(self.state, half)
        self.frames.write_held_frames(self.state, half)
        dataset_files.finish_half(self.out, half)
        self.ao_jumps[name] = self.state.jumps - jumps

    def _dropped_frames(self) -> None:
        """The frames contaminated by the swap: their AO is run, nothing of them is kept."""
        for _ in range(self.cfg.observation.drop_frames):
            self.frames.science_frame(self.state, None)

    def train(self) -> None:
        """The integrator runs (AO only, no sky time) until the predictor, listening to its POL
        telemetry from now on, is trained: one contiguous stretch of turbulence (the science
        segments are not, their jumps would corrupt the regressors), standing for the telemetry
        the RTC collects during the integrator frames."""
        loop, predictor = self.state.loop, self.state.predictor
        loop.listen(predictor)
        recorder = PolRecorder(self.system.dm.num_actuators)  # the frozen share, measured back
        loop.listen(recorder)
        n_ao = self.frames.schedule.ao_frames
        while not predictor.predictor_on:
            self.frames.run_ao(self.state, n_ao)
            self.training_frames_run += n_ao
        loop.stop_listening(recorder)
        self.frozen_flow = measured_frozen_share(recorder, recorder.buffer.count - self.settle_frames,  # settled
                                                 self.system, self.cfg)

    def _swap(self) -> None:
        loop, predictor = self.state.loop, self.state.predictor
        if not loop.swap_when_trained(predictor, self.predictor_cm):
            raise RuntimeError("the predictor is swapped in before it is trained")  # train() runs until it is
        self.predictor_radius = predictor_loop_radius(predictor, loop, self.predictor_cm)
        if self.predictor_radius is not None and self.predictor_radius >= 1.0:
            log.warning("the loop with the fitted predictor is unstable (spectral radius %.4f)",
                        self.predictor_radius)

    def fork(self) -> SkyState:
        """A copy of the state that evolves with the sky, to go back to; the system is shared,
        read only."""
        shared = (self.system, self.system.grid, self.system.aperture, self.system.calibration)
        return copy.deepcopy(self.state, {id(o): o for o in shared})

    def _write_products(self, halves: dict) -> dict:
        camera = self.state.camera
        psf, perfect = dataset_files.write_psfs(self.out, camera, self.frames.psf_samples["integrator"])
        if "predictor" in halves:
            dataset_files.write_half_psf(self.out, "predictor", camera, self.frames.psf_samples["predictor"])
        summary = dataset_summary(self.cfg, self.system, camera, halves, psf, perfect, self.frames, self.state,
                                  settle_frames=self.settle_frames, training_frames_run=self.training_frames_run,
                                  predictor_radius=self.predictor_radius, frozen_flow=self.frozen_flow,
                                  ao_jumps=self.ao_jumps,
                                  wall_seconds=time.perf_counter() - self.t_start)
        atomic_write_json(self.out / "summary.json", summary)
        return summary


def observe(cfg: Config, out_dir: str | Path, progress: Callable[[int], None] | None = None) -> dict:
    """Run one dataset into ``out_dir`` (see the module docstring); returns the summary. BLAS runs
    on one thread throughout, so the numbers do not depend on the machine's thread settings
    (:mod:`e2e.threads`)."""
    with single_threaded_blas():
        return Observation(cfg, Path(out_dir), progress).run()


def total_ao_frames(cfg: Config) -> int:
    """The AO frames a dataset runs, every one (the progress bars' total): the loop's settling
    (sequential), the training until the predictor is on (in whole science frames of AO), each
    half's probe, the dropped and science frames with their burn-ins (the drop frames once in the
    sequential protocol, once per half in the paired one)."""
    require_observable(cfg)
    sched, obs, pred = FrameSchedule.of(cfg), cfg.observation, cfg.predictor
    settle = settle_frames(cfg)
    need = settle + (training_capacity(pred) if pred.kind == "eof" else pred.training_frames)
    training = -(-need // sched.ao_frames) * sched.ao_frames
    n, drop, probe = obs.frames_per_controller, obs.drop_frames, sched.probe_ao_frames()
    if obs.protocol == "paired":  # both branches run the same frames from the fork
        run_drop, k, t, origin = sched.frames_run(training, 0.0, None, drop)
        run_half = sched.frames_run(k + probe, t, origin, n)[0]
        return training + 2 * (run_drop + probe + run_half)
    run_int, k, t, origin = sched.frames_run(settle + probe, 0.0, None, n)
    k += training
    run_drop, k, t, origin = sched.frames_run(k, t, origin, drop)
    run_pred = sched.frames_run(k + probe, t, origin, n)[0]
    return settle + probe + run_int + training + run_drop + probe + run_pred
