"""Frame synthesis in time: how the AO of one NIRC2 frame is simulated and when its snapshots
stand on the sky.

A frame of ``itime_s x coadds`` is synthesised from ``segments`` short AO segments with a
snapshot every ``snapshot_every`` AO frames; the snapshots are given sky times spread over the
whole integration so that the companions smear with the field rotation as they would in the real
exposure (``docs/SCIENCE.md``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def segment_schedule(ao_seconds_per_frame: float, snapshot_every: int, frame_rate_hz: float,
                     segments: int = 1) -> tuple[int, int, int]:
    """How the AO of one NIRC2 frame is simulated.

    Parameters
    ----------
    ao_seconds_per_frame : float
        AO time simulated per NIRC2 frame (s).
    snapshot_every : int
        AO frames between snapshots.
    frame_rate_hz : float
        AO frame rate (Hz).
    segments : int
        Segments the AO time is cut into.

    Returns
    -------
    n_segments, frames_per_segment, snapshots_per_segment : int
        ``round(ao_seconds_per_frame x frame_rate_hz)`` AO frames cut into ``segments`` equal
        segments (the remainder dropped), a snapshot every ``snapshot_every`` frames of each (at
        least one).
    """
    n_ao = max(1, int(round(ao_seconds_per_frame * frame_rate_hz)))
    per_segment = max(1, n_ao // segments)
    return segments, per_segment, max(1, per_segment // snapshot_every)


def snapshot_times_s(frame_start_s: float, integration_s: float, n_snapshots: int) -> np.ndarray:
    """Sky times (s) to give the snapshots of a frame: spread evenly over the *whole* integration
    (the mid-points of ``n_snapshots`` equal slices), so the companions smear as in 27 s even when
    the simulated AO segment is shorter.

    Parameters
    ----------
    frame_start_s : float
        Sky time of the frame's start (s).
    integration_s : float
        The frame's integration ``itime_s x coadds`` (s).
    n_snapshots : int
        Snapshots of the frame.

    Returns
    -------
    ndarray, (n_snapshots,)
        Sky times (s).
    """
    return frame_start_s + (np.arange(n_snapshots) + 0.5) * integration_s / n_snapshots


@dataclass(frozen=True)
class FrameSchedule:
    """The schedule of one dataset's NIRC2 frames and of the AO that makes each: ``n_segments``
    segments of ``frames_per_segment`` AO frames, a snapshot every ``snapshot_every`` frames
    (``snapshots_per_segment`` each), a jump of the AO clock and ``burn_in_frames`` before a
    segment that does not follow the last; on the sky, a frame spans ``span_s`` (coadds x
    (itime + read)) and frames follow each other every ``period_s`` (NIRC2's clock)."""

    n_segments: int
    frames_per_segment: int
    snapshots_per_segment: int
    snapshot_every: int
    burn_in_frames: int
    span_s: float
    period_s: float
    frame_rate_hz: float
    probe_frames: int  # the speckle probe of each half (frames with their exposure's statistics), 0 if none

    @classmethod
    def of(cls, cfg) -> "FrameSchedule":
        """The schedule of a config (an :class:`e2e.config.Config`)."""
        from ..config import burn_in_frames

        sc, rate = cfg.science, cfg.wfs.frame_rate_hz
        n_seg, per_segment, snaps = segment_schedule(sc.ao_seconds_per_frame, sc.snapshot_every, rate,
                                                     sc.segments(rate))
        exposure = sc.frame_statistics == "exposure" and not sc.exact
        return cls(n_seg, per_segment, snaps, sc.snapshot_every, burn_in_frames(cfg), sc.exposure_span_s,
                   sc.frame_period_s, rate, sc.speckle_probe_frames if exposure else 0)

    @property
    def ao_frames(self) -> int:
        """AO frames of one science frame's snapshots (its segments together)."""
        return self.n_segments * self.frames_per_segment

    @property
    def snapshots(self) -> int:
        """Snapshots of one science frame."""
        return self.n_segments * self.snapshots_per_segment

    def snapshot_times_s(self, frame_start_s: float) -> np.ndarray:
        """Sky times (s) of the snapshots of the frame that starts at ``frame_start_s``."""
        return snapshot_times_s(frame_start_s, self.span_s, self.snapshots)

    def segment_start_s(self, frame_start_s: float, segment: int) -> float:
        """Sky time (s) of the first AO frame of segment ``segment`` of the frame that starts at
        ``frame_start_s``: the segments' centres spread evenly over the exposure."""
        return frame_start_s + (segment + 0.5) * self.span_s / self.n_segments \
            - self.frames_per_segment / (2 * self.frame_rate_hz)

    def origin_k(self, k: int, sky_time_s: float) -> int:
        """The AO frame of sky time 0, when AO frame ``k`` stands at ``sky_time_s``."""
        return k - int(round(sky_time_s * self.frame_rate_hz))

    def segment_k(self, origin_k: int, frame_start_s: float, segment: int) -> int:
        """The AO frame that starts segment ``segment`` of the frame that starts at ``frame_start_s``."""
        return origin_k + int(round(self.segment_start_s(frame_start_s, segment) * self.frame_rate_hz))

    def frames_run(self, k: int, sky_time_s: float, origin_k: int | None, frames: int) -> tuple[int, int, float, int]:
        """The AO clock through ``frames`` science frames from AO frame ``k`` and sky time
        ``sky_time_s`` (``origin_k`` the AO frame of sky time 0, None before the first frame):
        before each segment the missing frames, a burn-in at most (a jump covers the rest), then
        the segment. Returns the AO frames run, the new ``k``, sky time and origin (as
        :class:`e2e.frames.FrameMaker` moves them)."""
        run = 0
        if origin_k is None:
            origin_k = self.origin_k(k, sky_time_s)
        for _ in range(frames):
            for i in range(self.n_segments):
                target = self.segment_k(origin_k, sky_time_s, i)
                if target > k:
                    run += min(target - k, self.burn_in_frames)
                    k = target
                run += self.frames_per_segment
                k += self.frames_per_segment
            sky_time_s += self.period_s
        return run, k, sky_time_s, origin_k

    def probe_ao_frames(self) -> int:
        """AO frames of one half's speckle probe with its burn-in (0 without a probe)."""
        return self.probe_frames + self.burn_in_frames if self.probe_frames else 0
