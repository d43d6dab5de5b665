"""`pwfc observe`: one ADI dataset as on sky. The integrator (``[controller]``) for
``frames_per_controller`` NIRC2 frames, the swap to the predictor (``[predictor]``), the
``drop_frames`` contaminated frames, the predictor for as many frames.

Each NIRC2 frame (itime x coadds, 27 s by default) averages coronagraphic snapshots taken every
``snapshot_every`` AO frames over ``ao_seconds_per_frame`` of simulated AO, cut into
``segments_per_frame`` equal segments spread evenly over the frame's exposure: before each, the
AO clock jumps to the segment's sky time (new turbulence, the loop's state kept) and runs
``burn_in_frames`` outside the snapshots and the telemetry, so a frame averages that many
independent speckle realisations (docs/SCIENCE.md; one segment covering the whole integration is
the exact mode). The sky clock is NIRC2's: a frame's coadds span ``coadds x (itime + read)`` and
frames follow each other every ``frame_period_s`` (reads and file overheads); the angles are
taken at mid-span and the snapshots spread over the whole span for the companions.

The predictor is trained on the POL telemetry of the integrator half, as on sky; when the
simulated integrator segments hold fewer than its ``training_frames`` frames, the integrator keeps
running (AO only, no science frame, no sky time) until it is trained, standing for the minute of
telemetry the RTC collects during the integrator frames.

``observation.protocol = "paired"``: the integrator runs (AO only) until the predictor is
trained, then the whole state (turbulence, loop, predictor, quasi-statics, WFS and detector
random streams, sky clock) is forked; the integrator runs the ``drop_frames`` and its science
frames on one copy, the predictor (swapped in at the fork) the same frames on the other, so both
see the same stretch of sky, new to the predictor.

Output layout and formats: docs/FORMATS.md (written by ``e2e/dataset_files.py``; the NIRC2 raw
files of ``--raw`` by ``e2e/nirc2_raw.py``).
"""
from __future__ import annotations

import copy
import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from pipelines.contrast import starphot

from . import __version__, dataset_files, sky
from .config import Config, ConfigError, burn_in_frames, require_observable
from .control.predictive import make_controller
from .dataset_files import Half
from .frozen_share import NOT_MEASURED, PolRecorder, measured_frozen_share
from .io import atomic_write_json
from .loop import ClosedLoop
from .predictability import bound_summary
from .rng import rng_for
from .science import ScienceCamera, segment_schedule, snapshot_times_s
from .science.exposure import (ExposureFrames, SpeckleCorrelation, annulus_autocorrelation, exposure_variance,
                               exposure_windows, probe_pixels)
from .simulation import make_loop, part_ratios, settle_frames, settled, stream_statistics
from .stability import integrator_stability, predictor_loop_radius
from .system import AOSystem, build_system
from .telemetry import Telemetry
from .telescope import KECK_DIAMETER_M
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
    """The state of one observed dataset while it runs."""

    def __init__(self, cfg: Config, out_dir: Path, progress: Callable[[int], None] | None = None):
        require_observable(cfg)
        self.cfg, self.out, self.progress = cfg, Path(out_dir), progress
        self.t_start = time.perf_counter()
        sc = cfg.science
        self.n_seg, self.seg_frames, self.seg_snaps = segment_schedule(
            sc.ao_seconds_per_frame, sc.snapshot_every, cfg.wfs.frame_rate_hz, sc.segments(cfg.wfs.frame_rate_hz))
        self.n_ao, self.n_snap = self.n_seg * self.seg_frames, self.n_seg * self.seg_snaps
        self.span_s, self.period_s = sc.exposure_span_s, sc.frame_period_s
        obs = cfg.observation
        self.n_total_frames = 2 * obs.frames_per_controller + obs.drop_frames
        flat = build_system(cfg)
        self.camera = ScienceCamera.from_config(sc, cfg.target, flat.grid, flat.aperture, rng_for(cfg.seed, "science"))
        self.system = flat.with_reference(reference_opd(cfg, flat, self.camera))  # S_ref encodes the NCPA
        self.settle_frames = settle_frames(cfg)
        self.predictor = make_controller(cfg.predictor, self.system.dm.actuator_ij, cfg.wfs.frame_rate_hz,
                                         skip_frames=self.settle_frames)
        self.predictor_cm = self.system.calibration.command_matrix(cfg.predictor)
        self.loop: ClosedLoop = make_loop(cfg, self.system, pol_controller=cfg.predictor)
        self.detector_rng = rng_for(cfg.seed, "detector")
        self.sky_time_s = 0.0
        self._last_pa = None
        self._ao_origin_k = None  # the AO frame of sky time 0, fixed at the first science frame
        self.jumps = 0
        self.psf_samples: dict[str, list[np.ndarray]] = {"integrator": [], "predictor": []}  # residuals, per half
        self.training_frames_run = 0
        self.predictor_radius = None
        self.frozen_flow = dict(NOT_MEASURED)  # until trained
        # frames with the fluctuation of their whole exposure (e2e.science.exposure), not in the exact mode
        self.exposure = sc.frame_statistics == "exposure" and not sc.exact
        self.windows = exposure_windows(sc.itime_s, sc.coadds, self.span_s / sc.coadds, cfg.wfs.frame_rate_hz)
        self.speckle: dict = {}

    # -- helpers ------------------------------------------------------------------------------
    def _geometry(self, t_s) -> tuple[float, float, float]:
        """Parallactic angle, elevation and azimuth (deg) at sky time ``t_s`` (an internal source,
        ``field_rotation = false``, stays at its start)."""
        t = self.cfg.target
        pa, el, az, _ = sky.pointing(t.dec_deg, t.hour_angle_start_h, self.cfg.observation.pointing_time_s(t_s))
        return pa, el, az

    def _utc(self, t_s: float) -> str:
        obs = self.cfg.observation
        return sky.utc_at(obs.date_obs, obs.start_utc_h, t_s).isoformat(timespec="milliseconds")

    def _open_half(self, name: str) -> Half:
        """The half's files, and with ``frame_statistics = "exposure"`` its probe (:meth:`probe`)
        and its held frames."""
        return self.start_half(dataset_files.new_half(self.out, name, self.cfg, self.system, self.camera, self.n_ao))

    def start_half(self, half: Half) -> Half:
        """With ``frame_statistics = "exposure"``, the half's probe (:meth:`probe`) and the store of
        its held frames; nothing otherwise."""
        if self.exposure:
            half.correlation = self.probe()
            half.exposure = ExposureFrames(half.n_frames, self.n_snap, self.cfg.science.pool_snapshots)
        return half

    def probe(self) -> SpeckleCorrelation:
        """The speckles' autocorrelation under the current controller: a burn-in (the swap's
        transient), then ``speckle_probe_frames`` contiguous AO frames, each imaged through the
        coronagraph (the star only, no jitter), outside the telemetry and the sky clock (both
        halves of the paired protocol run it at the same AO frames)."""
        self.run_ao(burn_in_frames(self.cfg), None)
        radius = self.camera.radius_lod()
        keep = probe_pixels(radius)
        n = self.cfg.science.speckle_probe_frames
        series = np.empty((n, int(keep.sum())), np.float32)
        offset, static, count = self.camera.pointing.offset_rad, self.camera.static_opd, [0]

        def on_frame(loop):
            series[count[0]] = self.camera.star_image(loop.residual_opd_m, static, offset)[keep]
            count[0] += 1

        self.run_ao(n, None, on_frame)
        return annulus_autocorrelation(series, radius[keep], self.cfg.wfs.frame_rate_hz)

    def run_ao(self, n: int, telemetry: Telemetry | None, on_frame=None) -> None:
        """``n`` AO frames (into ``telemetry`` if given), no science frame, no sky time."""
        self.loop.run(n, telemetry, on_frame=on_frame, progress=self.progress)

    # -- frames -------------------------------------------------------------------------------
    def science_frame(self, half: Half | None) -> None:
        """One NIRC2 frame: its AO segments with their snapshots, the noisy frame (held until the
        half's end with ``frame_statistics = "exposure"``), the sky moves on."""
        times = snapshot_times_s(self.sky_time_s, self.span_s, self.n_snap)
        angles = [self._geometry(t)[0] for t in times]
        acc = None if self.exposure else self.camera.new_accumulator()
        fs = self.cfg.wfs.frame_rate_hz
        if self._ao_origin_k is None:
            self._ao_origin_k = self.loop.k - int(round(self.sky_time_s * fs))
        for i in range(self.n_seg):
            start_s = self.sky_time_s + (i + 0.5) * self.span_s / self.n_seg - self.seg_frames / (2 * fs)
            self._catch_up(self._ao_origin_k + int(round(start_s * fs)))
            self._segment(acc, angles[i * self.seg_snaps:(i + 1) * self.seg_snaps], half, first=i == 0)
        if acc is not None:
            frame = acc.frame(self.detector_rng)
        elif half is not None:
            half.exposure.close_frame(self.camera.static_opd)
        pa, el, az = self._geometry(self.sky_time_s + self.span_s / 2)
        if self._last_pa is not None:  # continuous angles through the +-180 deg of a transit near the zenith
            pa = self._last_pa + (pa - self._last_pa + 180.0) % 360.0 - 180.0
        self._last_pa = pa
        if half is not None:
            if acc is not None:
                self._write_frame(half, frame)
            half.angles.append(pa)
            half.rows.append((pa, self._utc(self.sky_time_s), el, az, self.sky_time_s))
        self.sky_time_s += self.period_s
        self.camera.advance(self.period_s)

    def _write_frame(self, half: Half, frame: np.ndarray) -> None:
        half.cube.write(frame)
        if not self.cfg.science.coronagraph:
            half.noncoro.append(self._cutout(frame))

    def _finish_half(self, half: Half) -> None:
        """Write the held frames (``frame_statistics = "exposure"``) and close the half's files."""
        for frame in self.held_frames(half):
            self._write_frame(half, frame)
        dataset_files.finish_half(self.out, half)

    def held_frames(self, half: Half):
        """The half's held frames, composed (:mod:`e2e.science.exposure`) and noisy (DN), in order;
        nothing without held frames. Records the half's speckle statistics in :attr:`speckle`."""
        if half.exposure is None:
            return
        corr, radius = half.correlation, self.camera.radius_lod()
        v_exp = exposure_variance(corr.rho, self.windows)
        own = []
        for image, n_own in half.exposure.compose(self.camera.star_image, corr, v_exp, radius):
            own.append(corr.at_lod(n_own, 3.0))
            yield self.camera.detector.frame(image + self.camera.background_e_per_s, self.detector_rng)
        self.speckle[half.name] = {
            "lifetime_3lod_s": corr.at_lod(corr.lifetime_s(), 3.0),
            "realisations_exposure_3lod": corr.at_lod(1.0 / v_exp, 3.0),
            "realisations_frame_3lod": float(np.median(own)),
            "lifetime_s": dict(zip(corr.centres_lod.tolist(), corr.lifetime_s().tolist())),
        }
        # the half's off-axis PSF through the pool's residuals (up to pool_snapshots, spread over the half)
        self.psf_samples[half.name] = [res.astype(float) for _, res, _ in half.exposure.pool_residuals()]
        half.exposure = None

    def _catch_up(self, target_k: int) -> None:
        """Bring the AO clock to frame ``target_k``: nothing if it is there or ahead, the missing
        frames if fewer than a burn-in, else a jump to a burn-in (:func:`burn_in_frames`) before it and the
        burn-in (outside the snapshots and the telemetry)."""
        gap = target_k - self.loop.k
        if gap <= 0:
            return
        burn_in = burn_in_frames(self.cfg)
        if gap > burn_in:
            self.loop.jump(gap - burn_in)
            self.jumps += 1
        self.run_ao(target_k - self.loop.k, None)

    def _segment(self, acc, angles: list, half: Half | None, first: bool) -> None:
        """One AO segment: ``seg_frames`` frames with a snapshot every ``snapshot_every`` (into
        ``acc``, or into the half's held frames; none for a dropped frame of the exposure mode)."""
        every = self.cfg.science.snapshot_every
        count = {"k": 0, "snap": 0}
        if acc is None and half is None:
            angles = []

        def snapshot(loop):
            if acc is not None:
                acc.add(self.camera.forward(loop.residual_opd_m, angles[count["snap"]]))
            else:
                star, companions, tilt = self.camera.forward_parts(loop.residual_opd_m, angles[count["snap"]])
                half.exposure.add(star, companions, tilt, loop.residual_opd_m, loop.k)
            count["snap"] += 1

        def on_frame(loop):
            count["k"] += 1
            if count["k"] % every == 0 and count["snap"] < len(angles):
                snapshot(loop)
                if acc is not None and half is not None and first and count["snap"] == 1 \
                        and len(self.psf_samples[half.name]) < 8:  # frames held: the PSF is the pool's
                    self.psf_samples[half.name].append(loop.residual_opd_m.copy())

        self.run_ao(self.seg_frames, half.telemetry if half is not None else None, on_frame)
        while count["snap"] < len(angles):  # a segment shorter than snapshot_every frames
            snapshot(self.loop)

    def _cutout(self, frame: np.ndarray) -> np.ndarray:
        size = self.camera.psf_size_px()
        c = frame.shape[0] // 2
        h = size // 2
        return frame[c - h:c + h + 1, c - h:c + h + 1] - np.median(frame)

    # -- the sequence -------------------------------------------------------------------------
    def run(self) -> dict:
        halves = {}
        try:
            with single_threaded_blas():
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
        self.run_ao(self.settle_frames, None)
        integ = halves["integrator"] = self._open_half("integrator")
        for _ in range(integ.n_frames):
            self.science_frame(integ)
        self._finish_half(integ)
        self.train()
        self._swap()
        self._predictor_frames(halves)

    def _run_paired(self, halves: dict) -> None:
        """Train, fork the state, both controllers on the same stretch of sky."""
        self.train()
        fork = self.fork()
        for _ in range(self.cfg.observation.drop_frames):  # the same stretch as the predictor's swap
            self.science_frame(None)
        integ = halves["integrator"] = self._open_half("integrator")
        for _ in range(integ.n_frames):
            self.science_frame(integ)
        self._finish_half(integ)
        self.restore(fork)
        self._swap()
        self._predictor_frames(halves)

    def train(self) -> None:
        """The integrator runs (AO only, no sky time) until the predictor, listening to its POL
        telemetry from now on, is trained: one contiguous stretch of turbulence (the science
        segments are not, their jumps would corrupt the regressors), standing for the telemetry
        the RTC collects during the integrator frames."""
        if self.predictor not in self.loop.listeners:
            self.loop.listeners.append(self.predictor)
        recorder = PolRecorder(self.loop)  # the frozen share, measured back
        self.loop.listeners.append(recorder)
        while not self.predictor.predictor_on:
            self.run_ao(self.n_ao, None)
            self.training_frames_run += self.n_ao
        self.loop.listeners.remove(recorder)
        self.frozen_flow = measured_frozen_share(recorder, recorder.buffer.count - self.settle_frames,  # settled
                                                 self.system, self.cfg)

    def _swap(self) -> None:
        self.loop.set_controller(self.predictor, self.predictor_cm)
        self.predictor_radius = predictor_loop_radius(self.predictor, self.loop, self.predictor_cm)
        if self.predictor_radius is not None and self.predictor_radius >= 1.0:
            log.warning("the loop with the fitted predictor is unstable (spectral radius %.4f)",
                        self.predictor_radius)

    def _predictor_frames(self, halves: dict) -> None:
        for _ in range(self.cfg.observation.drop_frames):
            self.science_frame(None)
        pred = halves["predictor"] = self._open_half("predictor")
        for _ in range(pred.n_frames):
            self.science_frame(pred)
        self._finish_half(pred)

    # the state that evolves with the sky, copied at a fork (the system, read only, is shared)
    _FORKED = ("loop", "predictor", "camera", "detector_rng", "sky_time_s", "_last_pa", "_ao_origin_k", "jumps")

    def fork(self) -> dict:
        """A copy of the state that evolves with the sky (turbulence, loop, predictor, camera,
        random streams, sky clock), for :meth:`restore`; the system is shared, read only."""
        shared = (self.system, self.system.grid, self.system.aperture, self.system.calibration)
        return copy.deepcopy({name: getattr(self, name) for name in self._FORKED}, {id(o): o for o in shared})

    def restore(self, fork: dict) -> None:
        """Go back to the state of a :meth:`fork`."""
        for name, value in fork.items():
            setattr(self, name, value)

    def _write_products(self, halves: dict) -> dict:
        cam = self.camera
        psf, perfect = dataset_files.write_psfs(self.out, cam, self.psf_samples["integrator"])
        if "predictor" in halves:
            dataset_files.write_half_psf(self.out, "predictor", cam, self.psf_samples["predictor"])
        stats = {}
        for name, half in halves.items():
            n = half.telemetry.filled
            stats[name] = stream_statistics(half.telemetry.scalars, settled(np.ones(n, bool), self.settle_frames))
        summary = {
            "band": self.cfg.science.band,
            "wavelength_m": cam.band.wavelength_m,
            "diameter_m": KECK_DIAMETER_M,
            "pxscale_arcsec": cam.pxscale_arcsec,
            "fwhm_px": cam.fwhm_px,
            "lambda_over_d_px": cam.lambda_over_d_px,
            "starphot": starphot(psf, cam.fwhm_px),
            "coronagraph": bool(cam.coronagraph),
            "n_frames": {k: h.n_frames for k, h in halves.items()},
            "rotation_deg": {k: float(np.ptp(h.angles)) if h.angles else 0.0 for k, h in halves.items()},
            "integrator": stats.get("integrator"),
            "predictor": stats.get("predictor"),
            "ratios": part_ratios(stats["integrator"], stats["predictor"]),
            "ao_frames_per_science_frame": self.n_ao,
            "snapshots_per_science_frame": self.n_snap,
            "segments_per_science_frame": self.n_seg,
            "burn_in_frames": burn_in_frames(self.cfg),
            "ao_jumps": self.jumps,
            "frame_statistics": "exposure" if self.exposure else ("exact" if self.cfg.science.exact else "segments"),
            # e2e.science.exposure, measured on each half's probe (empty unless frame_statistics = exposure)
            "speckle_lifetime_3lod_s": {k: v["lifetime_3lod_s"] for k, v in self.speckle.items()},
            "speckle": self.speckle,
            "frame_period_s": self.period_s,
            "exposure_span_s": self.span_s,
            "training_ao_frames_outside_science": self.training_frames_run,
            "predictor_fit_seconds": getattr(self.predictor, "fit_seconds", []),
            "predictor_loop_spectral_radius": self.predictor_radius,
            # the integrator half, as in pwfc simulate's summary (e2e.stability.integrator_stability)
            **integrator_stability(self.system.calibration, self.cfg.controller, self.cfg.loop.delay_frames),
            "strehl_offaxis_psf": cam.strehl(psf, perfect),
            "turbulence_repeats_after_s": self.loop.atmosphere.repeats_after_s,
            "frozen_fraction": self.cfg.atmosphere.frozen_fraction,
            "protocol": self.cfg.observation.protocol,
            "seed": self.cfg.seed,
            "evolution": self.cfg.atmosphere.evolution,
            "perfect_predictor_bound": bound_summary(self.cfg, KECK_DIAMETER_M),
            **self.frozen_flow,  # e2e.frozen_share, on the training stretch's POL
            "wall_seconds": time.perf_counter() - self.t_start,
            "pwfc_version": __version__,
        }
        atomic_write_json(self.out / "summary.json", summary)
        return summary


def observe(cfg: Config, out_dir: str | Path, progress: Callable[[int], None] | None = None) -> dict:
    """Run one dataset into ``out_dir`` (see the module docstring); returns the summary."""
    return Observation(cfg, Path(out_dir), progress).run()


def total_ao_frames(cfg: Config) -> int:
    """AO frames of a dataset's science frames with their burn-ins, for a progress bar (the
    training frames not included)."""
    sc = cfg.science
    n_seg, seg_frames, _ = segment_schedule(sc.ao_seconds_per_frame, sc.snapshot_every, cfg.wfs.frame_rate_hz,
                                            sc.segments(cfg.wfs.frame_rate_hz))
    per_frame = n_seg * (seg_frames + burn_in_frames(cfg))
    probes = 0
    if sc.frame_statistics == "exposure" and not sc.exact:
        probes = 2 * (sc.speckle_probe_frames + burn_in_frames(cfg))
    return (2 * cfg.observation.frames_per_controller + 2 * cfg.observation.drop_frames) * per_frame + probes
