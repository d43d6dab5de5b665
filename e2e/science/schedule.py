"""Frame synthesis in time: how the AO of one NIRC2 frame is simulated and when its snapshots
stand on the sky.

A frame of ``itime_s x coadds`` is synthesised from ``segments`` short AO segments with a
snapshot every ``snapshot_every`` AO frames; the snapshots are given sky times spread over the
whole integration so that the companions smear with the field rotation as they would in the real
exposure (``docs/SCIENCE.md``).
"""
from __future__ import annotations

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
