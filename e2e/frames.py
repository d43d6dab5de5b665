"""The NIRC2 frames of a dataset, made from the AO loop: each frame's segments of AO with their
snapshots through the coronagraph, the jumps of the AO clock and the burn-ins between segments,
the speckle probe of a half, and the sky's clock (parallactic angle, elevation, azimuth, UT).

Each NIRC2 frame (itime x coadds, 27 s by default) averages coronagraphic snapshots taken every
``snapshot_every`` AO frames over ``ao_seconds_per_frame`` of simulated AO, cut into
``segments_per_frame`` equal segments spread evenly over the frame's exposure
(:class:`e2e.science.FrameSchedule`): before each, the AO clock jumps to the segment's sky time
(new turbulence, the loop's state kept) and runs ``burn_in_frames`` outside the snapshots and
the telemetry, so a frame averages that many independent speckle realisations (docs/SCIENCE.md;
one segment covering the whole integration is the exact mode). The sky clock is NIRC2's: a
frame's coadds span ``coadds x (itime + read)`` and frames follow each other every
``frame_period_s``; the angles are taken at mid-span and the snapshots spread over the whole
span for the companions. With ``frame_statistics = "exposure"`` a half's frames are held and
composed at its end with the speckle fluctuation of their whole exposure
(:mod:`e2e.science.exposure`).

Everything that evolves with the sky is one :class:`SkyState`, passed to each step and copied
whole at the paired protocol's fork; :class:`FrameMaker` holds what does not (the config, the
schedule) and what a half leaves behind (its PSF's residuals, its speckle statistics).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pipelines.adi import continuous_deg

from . import sky
from .config import Config
from .dataset_files import FrameRecord, Half
from .loop import ClosedLoop
from .science import FrameSchedule, ScienceCamera
from .science.exposure import (ExposureFrames, SpeckleCorrelation, annulus_autocorrelation, exposure_variance,
                               exposure_windows, probe_pixels)
from .telemetry import Telemetry

#: residual OPDs kept per half for its off-axis PSF when the frames are not held
PSF_SAMPLES = 8


@dataclass
class SkyState:
    """What evolves with the sky while a dataset runs: the loop (turbulence, DM, controller and
    its random streams), the predictor in training, the science camera (quasi-statics, its random
    streams), the detector's random stream and the sky's clock. The paired protocol forks it whole
    (:meth:`e2e.observation.Observation.fork`); the system, read only, is shared."""

    loop: ClosedLoop
    predictor: object  # e2e.control.predictive.PredictiveController
    camera: ScienceCamera
    detector_rng: np.random.Generator
    sky_time_s: float = 0.0  # sky time of the next frame's start (s)
    last_parang_deg: float | None = None  # the last frame's angle, to keep the angles continuous
    ao_origin_k: int | None = None  # the AO frame of sky time 0, fixed at the first science frame
    jumps: int = 0  # jumps of the AO clock so far


@dataclass
class FrameMaker:
    """Makes a dataset's NIRC2 frames from a :class:`SkyState` (the module docstring)."""

    cfg: Config
    schedule: FrameSchedule
    progress: Callable[[int], None] | None = None
    psf_samples: dict = field(default_factory=lambda: {"integrator": [], "predictor": []})  # residual OPDs per half
    speckle: dict = field(default_factory=dict)  # per half, its exposure statistics (held frames only)

    def __post_init__(self):
        sc = self.cfg.science
        # frames with the fluctuation of their whole exposure (e2e.science.exposure), not in the exact mode
        self.exposure = sc.frame_statistics == "exposure" and not sc.exact
        self.windows = exposure_windows(sc.itime_s, sc.coadds, self.schedule.span_s / sc.coadds,
                                        self.cfg.wfs.frame_rate_hz)

    # -- AO only ------------------------------------------------------------------------------
    def run_ao(self, state: SkyState, n: int, telemetry: Telemetry | None = None, on_frame=None) -> None:
        """``n`` AO frames (into ``telemetry`` if given), no science frame, no sky time."""
        state.loop.run(n, telemetry, on_frame=on_frame, progress=self.progress)

    def catch_up(self, state: SkyState, target_k: int) -> None:
        """Bring the AO clock to frame ``target_k``: nothing if it is there or ahead, the missing
        frames if fewer than a burn-in, else a jump to a burn-in before it and the burn-in
        (outside the snapshots and the telemetry)."""
        gap = target_k - state.loop.k
        if gap <= 0:
            return
        burn_in = self.schedule.burn_in_frames
        if gap > burn_in:
            state.loop.jump(gap - burn_in)
            state.jumps += 1
        self.run_ao(state, target_k - state.loop.k)

    # -- a half -------------------------------------------------------------------------------
    def start_half(self, state: SkyState, half: Half) -> Half:
        """With ``frame_statistics = "exposure"``, the half's probe (:meth:`probe`) and the store of
        its held frames; nothing otherwise."""
        if self.exposure:
            half.correlation = self.probe(state)
            half.exposure = ExposureFrames(half.n_frames, self.schedule.snapshots, self.cfg.science.pool_snapshots)
        return half

    def probe(self, state: SkyState) -> SpeckleCorrelation:
        """The speckles' autocorrelation under the current controller: a burn-in (the swap's
        transient), then ``speckle_probe_frames`` contiguous AO frames, each imaged through the
        coronagraph (the star only, no jitter), outside the telemetry and the sky clock (both
        halves of the paired protocol run it at the same AO frames)."""
        self.run_ao(state, self.schedule.burn_in_frames)
        camera = state.camera
        radius = camera.radius_lod()
        keep = probe_pixels(radius)
        n = self.cfg.science.speckle_probe_frames
        series = np.empty((n, int(keep.sum())), np.float32)
        offset, static, count = camera.pointing.offset_rad, camera.static_opd, [0]

        def on_frame(loop):
            series[count[0]] = camera.star_image(loop.residual_opd_m, static, offset)[keep]
            count[0] += 1

        self.run_ao(state, n, None, on_frame)
        return annulus_autocorrelation(series, radius[keep], self.cfg.wfs.frame_rate_hz)

    def held_frames(self, state: SkyState, half: Half):
        """The half's held frames, composed (:mod:`e2e.science.exposure`) and noisy (DN), in order;
        nothing without held frames. Records the half's speckle statistics in :attr:`speckle`."""
        if half.exposure is None:
            return
        camera = state.camera
        corr, radius = half.correlation, camera.radius_lod()
        v_exp = exposure_variance(corr.rho, self.windows)
        own = []
        for image, n_own in half.exposure.compose(camera.star_image, corr, v_exp, radius):
            own.append(corr.at_lod(n_own, 3.0))
            yield camera.detector.frame(image + camera.background_e_per_s, state.detector_rng)
        self.speckle[half.name] = {
            "lifetime_3lod_s": corr.at_lod(corr.lifetime_s(), 3.0),
            "realisations_exposure_3lod": corr.at_lod(1.0 / v_exp, 3.0),
            "realisations_frame_3lod": float(np.median(own)),
            "lifetime_s": dict(zip(corr.centres_lod.tolist(), corr.lifetime_s().tolist())),
        }
        # the half's off-axis PSF through the pool's residuals (up to pool_snapshots, spread over the half)
        self.psf_samples[half.name] = [res.astype(float) for _, res, _ in half.exposure.pool_residuals()]
        half.exposure = None

    def write_held_frames(self, state: SkyState, half: Half) -> None:
        """Write the held frames (``frame_statistics = "exposure"``) into the half's cube."""
        for frame in self.held_frames(state, half):
            self.write_frame(state, half, frame)

    def write_frame(self, state: SkyState, half: Half, frame: np.ndarray) -> None:
        half.cube.write(frame)
        if not self.cfg.science.coronagraph:
            half.noncoro.append(_cutout(frame, state.camera.psf_size_px()))

    # -- a frame ------------------------------------------------------------------------------
    def science_frame(self, state: SkyState, half: Half | None) -> None:
        """One NIRC2 frame (``half`` None: a dropped frame, its AO run and nothing kept): its AO
        segments with their snapshots, the noisy frame (held until the half's end with
        ``frame_statistics = "exposure"``), the sky moves on."""
        sched, camera = self.schedule, state.camera
        angles = [self.geometry(t)[0] for t in sched.snapshot_times_s(state.sky_time_s)]
        acc = None if self.exposure else camera.new_accumulator()
        if state.ao_origin_k is None:
            state.ao_origin_k = sched.origin_k(state.loop.k, state.sky_time_s)
        per = sched.snapshots_per_segment
        for i in range(sched.n_segments):
            self.catch_up(state, sched.segment_k(state.ao_origin_k, state.sky_time_s, i))
            self.segment(state, acc, angles[i * per:(i + 1) * per], half, first=i == 0)
        if acc is not None:
            frame = acc.frame(state.detector_rng)
        elif half is not None:
            half.exposure.close_frame(camera.static_opd)
        pa, el, az = self.geometry(state.sky_time_s + sched.span_s / 2)
        pa = float(continuous_deg(pa, state.last_parang_deg)[0])  # through the +-180 deg of a transit near the zenith
        state.last_parang_deg = pa
        if half is not None:
            if acc is not None:
                self.write_frame(state, half, frame)
            half.records.append(FrameRecord(pa, self.utc(state.sky_time_s), el, az, state.sky_time_s))
        state.sky_time_s += sched.period_s
        camera.advance(sched.period_s)

    def segment(self, state: SkyState, acc, angles: list, half: Half | None, first: bool) -> None:
        """One AO segment: ``frames_per_segment`` frames with a snapshot every ``snapshot_every``
        (into ``acc``, or into the half's held frames; none for a dropped frame of the exposure
        mode)."""
        every, camera = self.schedule.snapshot_every, state.camera
        count = {"k": 0, "snap": 0}
        if acc is None and half is None:
            angles = []

        def snapshot(loop):
            if acc is not None:
                acc.add(camera.forward(loop.residual_opd_m, angles[count["snap"]]))
            else:
                star, companions, tilt = camera.forward_parts(loop.residual_opd_m, angles[count["snap"]])
                half.exposure.add(star, companions, tilt, loop.residual_opd_m, loop.k)
            count["snap"] += 1

        def on_frame(loop):
            count["k"] += 1
            if count["k"] % every == 0 and count["snap"] < len(angles):
                snapshot(loop)
                if acc is not None and half is not None and first and count["snap"] == 1 \
                        and len(self.psf_samples[half.name]) < PSF_SAMPLES:  # frames held: the PSF is the pool's
                    self.psf_samples[half.name].append(loop.residual_opd_m.copy())

        self.run_ao(state, self.schedule.frames_per_segment, half.telemetry if half is not None else None, on_frame)
        while count["snap"] < len(angles):  # a segment shorter than snapshot_every frames
            snapshot(state.loop)

    # -- the sky ------------------------------------------------------------------------------
    def geometry(self, t_s: float) -> tuple[float, float, float]:
        """Parallactic angle, elevation and azimuth (deg) at sky time ``t_s`` (an internal source,
        ``field_rotation = false``, stays at its start)."""
        t = self.cfg.target
        pa, el, az, _ = sky.pointing(t.dec_deg, t.hour_angle_start_h, self.cfg.observation.pointing_time_s(t_s))
        return pa, el, az

    def utc(self, t_s: float) -> str:
        """UT at sky time ``t_s`` (ISO 8601, ms)."""
        obs = self.cfg.observation
        return sky.utc_at(obs.date_obs, obs.start_utc_h, t_s).isoformat(timespec="milliseconds")


def _cutout(frame: np.ndarray, size: int) -> np.ndarray:
    """The ``size`` x ``size`` centre of a non-coronagraphic frame, its median removed (DN)."""
    c = frame.shape[0] // 2
    h = size // 2
    return frame[c - h:c + h + 1, c - h:c + h + 1] - np.median(frame)
