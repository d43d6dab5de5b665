"""The frozen share of a run's own POL telemetry, measured as Poyneer, van Dam & Veran (2009)
measure it on Keck's (``pipelines.frozen_flow``): summary.json's ``frozen_share_measured`` and
``frozen_flow_layers``.

The share configured (``atmosphere.frozen_fraction``) is the power that translates; the share
measured is what a telemetry analysis would find of it in the run's POL: less, by the modes whose
wind peak is not resolved from 0 Hz and the layers too weak to be found in the telemetry's length
(docs/SCIENCE.md, "What the sky allows"). Poyneer et al. report the measured quantity (20-40 %,
docs/SOURCES.md), so that is the one to compare with theirs.
"""
from __future__ import annotations

import numpy as np

from pipelines.frozen_flow import SEGMENT_FRAMES, find_frozen_flow

from .control.pol import RingBuffer

TELEMETRY_FRAMES = 16384
"""POL frames analysed: the latest of the training stretch (16.4 s at 1 kHz; Poyneer et al.'s
wind vectors hold to 0.5 m/s over 10 s, docs/SOURCES.md)."""



class PolRecorder:
    """A listener of a loop that keeps its latest ``capacity`` unbiased POL vectors (V, the
    frame's ``pol_full_v``: the turbulence as the WFS sees it, not the filtered POL that a
    predictor may train on, which lacks the modes at HO gain 0)."""

    def __init__(self, actuators: int, capacity: int = TELEMETRY_FRAMES):
        self.buffer = RingBuffer(capacity, actuators)

    def observe(self, frame) -> None:
        self.buffer.append(frame.pol_full_v)


NOT_MEASURED = {"frozen_share_measured": None, "frozen_flow_layers": []}
"""What summary.json says when the POL is too short to measure the share (fewer than 4 segments)."""

ILLUMINATED_FRACTION = 0.5
"""An actuator's POL is a measurement where at least this share of its influence function lies
in the illuminated pupil; elsewhere (beyond the segments' edge, behind the secondary) it is the
modal reconstruction's extrapolation, which carries no wind peak (measured: the share found on
pure frozen flow rises from 0.18 to 0.22 when those actuators are left out)."""


def illuminated_actuators(influence: np.ndarray, aperture: np.ndarray) -> np.ndarray:
    """Mask of the actuators (``influence``: pixels x actuators) with at least
    ``ILLUMINATED_FRACTION`` of their influence inside ``aperture`` (pixels, 0-1)."""
    ifs = np.asarray(influence, dtype=float)
    return (np.asarray(aperture, dtype=float) @ ifs) / ifs.sum(axis=0) >= ILLUMINATED_FRACTION


def frozen_share_summary(pol_v: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                         frame_rate_hz: float) -> dict:
    """``frozen_share_measured`` (the layers' summed share of the power, or None when the POL holds
    fewer than 4 segments) and ``frozen_flow_layers`` (speed m/s, direction deg, share) of
    ``pol_v`` (frames x the actuators ``actuator_ij``)."""
    if len(pol_v) < 4 * SEGMENT_FRAMES:
        return dict(NOT_MEASURED)
    found = find_frozen_flow(pol_v, actuator_ij, actuators_across, pitch_m, frame_rate_hz, SEGMENT_FRAMES)
    layers = [{"speed_mps": round(layer["speed_mps"], 2), "direction_deg": round(layer["direction_deg"], 1),
               "power_fraction": round(layer["power_fraction"], 4)} for layer in found.layers]
    return {"frozen_share_measured": round(found.share, 4), "frozen_flow_layers": layers,
            "frozen_flow_telemetry_frames": int(len(pol_v))}


def measured_frozen_share(recorder: PolRecorder, frames: int, system, cfg) -> dict:
    """:func:`frozen_share_summary` of the latest ``frames`` of ``recorder`` on the actuators the
    pupil illuminates (``system``: an AOSystem; ``cfg``: its Config)."""
    lit = illuminated_actuators(system.dm.influence, system.aperture)
    pol = recorder.buffer.latest(max(frames, 0))[:, lit]
    return frozen_share_summary(pol, system.dm.actuator_ij[lit], cfg.dm.actuators_across, cfg.dm.pitch_m,
                                cfg.wfs.frame_rate_hz)
