"""Layers the wind-peak search missed, found against calibration runs that hold only the found
ones (``pwfc sky-loop --telemetry``).

:func:`pipelines.frozen_flow.find_frozen_flow` clears each layer's peaks, over a window widened
with its speed, before it searches again: a weaker layer whose peaks fall in a stronger one's
window is cleared with them (on the quickstart's sky, the 58 m/s layers to 190 and 105 deg, 7 %
of its Cn2, next to the 13 and 28 m/s layers' peaks). Here nothing is cleared:

1. **Residual.** From the excess ``P(f) - P(-f)`` of each mode, as a fraction of the mode's
   power (as the search scores it), the found layers' modelled peaks are subtracted: each
   layer's :meth:`pipelines.layer_model.LayerModel.spectrum` at its wind, at the amplitude that
   fits the excess best (non-negative least squares over every bin and mode: the peaks as this
   telemetry shows them). The shares fitted on the modes' correlations
   (:func:`pipelines.layer_model.layer_shares`) would not do: a missed layer's correlation moves
   them, and the peaks subtracted at those shares leave lobes along the found winds that fast
   candidates read as layers (measured on the tiny system: two false layers at 73-78 m/s along
   a found layer's wind). What a candidate's score then holds is a missed layer, and the
   model's mismatch: the loop's POL is not the phase at the actuators (the pyramid's optical
   gain, its aliasing, the loop's temporal response). Through the quickstart's loop that
   mismatch reaches 20 times the noise's score next to the strong layers, in a sky that holds
   only them, more than a missed layer of 5 % reaches.
2. **The mismatch, measured.** The same residual of calibration runs that hold exactly the
   found layers, through the same system (``pwfc sky-loop``'s two runs), is the mismatch alone,
   and the score searched is the telemetry's residual less the runs' mean (the runs fit each
   searched wind's share too: one they do not hold gets none). The bias is removed per
   candidate wind, as sky-loop removes the shares' (the bootstrap's bias correction, Efron &
   Tibshirani 1993, ch. 10); it holds where the mismatch changes little between the found sky
   and the true one.
3. **The null.** What is left is noise: the telemetry's and the runs' periodograms' scatter.
   ``NULL_DRAWS`` copies of the difference sample it: each segment's excess sign-flipped, the
   telemetry's and the runs' at random apart (the runs' by one sign vector, as their segments
   correlate where they share a seed, the calibration runs do). The threshold is the highest
   score a copy reaches, in units of the copies' sd at each half-width, scaled for the segments'
   overlap (:func:`pipelines.frozen_flow.noise_threshold`): a false layer in at most one search in
   20 over every velocity searched (p < 0.05).
4. **The search.** The best candidate above the threshold is a layer; its wind is refined on
   the telemetry's correlations (the found ones held), it joins the found ones, every residual is
   taken again, and the search goes on (at most ``max_layers``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import PipelineInputError
from .frozen_flow import (NULL_DRAWS, SEGMENT_FRAMES, ScorePlan, candidate_velocities, flip_signs, mirror_excess, mode_segments,
                          noise_threshold, score_half_widths)
from .layer_model import (FRACTION_LAGS_S, REFINE_LAGS_S, LayerModel, lags_in_frames, layer_shares, mode_coefficients,
                          mode_correlations, refine_winds)

class Residual:
    """What the search needs of one telemetry set (POL frames x actuators, on its grid): the
    modes' correlations at the lags that refine a wind and fit the shares, and each segment's
    excess as a fraction of each mode's power (segments, bins, modes)."""

    def __init__(self, series: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                 frame_rate_hz: float, outer_scale_m: float, segment_frames: int = SEGMENT_FRAMES):
        self.model = LayerModel(actuator_ij, actuators_across, pitch_m, outer_scale_m)
        self.width_m, self.f_step_hz = actuators_across * pitch_m, frame_rate_hz / segment_frames
        coefficients = mode_coefficients(series, actuator_ij, actuators_across, pitch_m)
        self.lags_s, self.correlations = {}, {}
        for name, lags in (("refine", REFINE_LAGS_S), ("shares", FRACTION_LAGS_S)):
            frames = lags_in_frames(lags, frame_rate_hz)
            self.lags_s[name], self.correlations[name] = frames / frame_rate_hz, mode_correlations(coefficients, frames)
        del coefficients
        kx, ky, segments = mode_segments(series, actuator_ij, actuators_across, pitch_m, segment_frames)
        self.kx, self.ky = kx, ky
        mode_power = segments.mean(axis=0).sum(axis=0)
        if not np.all(mode_power > 0):
            raise PipelineInputError("the POL telemetry does not vary in time: no layer can be found in it.")
        self.segments = (mirror_excess(segments) / mode_power).astype(np.float32)

    @property
    def n_bins(self) -> int:
        return self.segments.shape[1]

    def shares(self, winds_mps) -> np.ndarray:
        """Each wind's share of the modes' power, fitted on this telemetry's correlations, as
        ``pwfc sky`` fits them (:func:`pipelines.layer_model.layer_shares`)."""
        if not len(winds_mps):
            return np.zeros(0)
        return layer_shares(self.model, self.correlations["shares"], self.lags_s["shares"], winds_mps)

    def residual(self, winds_mps) -> np.ndarray:
        """(bins, modes): the excess fraction less the modelled peaks of ``winds_mps`` (m/s, (vx,
        vy) each), each at the amplitude that fits the excess best (module docstring, 1)."""
        from scipy.optimize import nnls

        out = self.segments.mean(axis=0, dtype=np.float64)
        if not len(winds_mps):
            return out
        peaks = np.array([mirror_excess(self.model.spectrum(v, self.f_step_hz, self.n_bins)).ravel()
                          for v in winds_mps]).T
        q, r = np.linalg.qr(peaks)
        amplitudes = nnls(r, q.T @ out.ravel())[0]
        return out - (peaks @ amplitudes).reshape(out.shape)


def residual_of(pol, outer_scale_m: float) -> Residual:
    """The :class:`Residual` of a :class:`pipelines.pol_input.PolTelemetry` (every loop frame), on
    the POL that ``pwfc sky`` measures (:func:`pipelines.sky_estimate.sky_series`)."""
    from .sky_estimate import sky_series

    series, ij = sky_series(pol)
    return Residual(series, ij, pol.actuators_across, pol.pitch_m, pol.frame_rate_hz, outer_scale_m)


@dataclass
class MissedLayers:
    """The layers found against the runs (``vx_mps``, ``vy_mps``, ``speed_mps``,
    ``direction_deg``, ``score`` and ``threshold``: in noise units; where the search found it,
    ``searched_speed_mps`` and ``searched_direction_deg``), the threshold, and the highest score
    the search met where it stopped."""

    layers: list[dict] = field(default_factory=list)
    threshold: float = 0.0
    best_remaining: float = 0.0


def find_missed_layers(original: Residual, runs: list[Residual], winds_mps, max_speed_mps: float = 80.0,
                       speed_step_mps: float = 1.0, max_layers: int = 4, seed: int = 0) -> MissedLayers:
    """Layers of ``original`` that the found ``winds_mps`` leave out, against ``runs`` that hold
    exactly those (module docstring). ``seed`` draws the null's sign flips."""
    if not runs:
        raise ValueError("the search needs at least one calibration run.")
    if len({run.segments.shape for run in runs} | {original.segments.shape}) != 1:
        raise PipelineInputError("the calibration runs must have the telemetry's length and actuators.")
    vx, vy = candidate_velocities(max_speed_mps, speed_step_mps)
    half_widths = score_half_widths(vx, vy, original.f_step_hz, original.width_m)
    plan = ScorePlan(original.n_bins, original.f_step_hz, original.kx, original.ky, vx, vy, half_widths)
    threshold, scale = _difference_null(original, runs, plan, half_widths, np.random.default_rng(seed))
    winds = [np.asarray(v, dtype=float) for v in winds_mps]
    out = MissedLayers(threshold=threshold)
    for _ in range(max_layers):
        mismatch = np.mean([plan(run.residual(winds)) for run in runs], axis=0)
        scores = (plan(original.residual(winds)) - mismatch) / scale
        best = int(np.argmax(scores))
        out.best_remaining = float(scores[best])
        if not scores[best] > threshold:
            break
        start = winds + [np.array([vx[best], vy[best]])]
        v = refine_winds(original.model, original.correlations["refine"], original.lags_s["refine"], start,
                         movable_from=len(winds))[-1]
        winds.append(np.asarray(v, dtype=float))
        out.layers.append({"vx_mps": float(v[0]), "vy_mps": float(v[1]), "speed_mps": float(np.hypot(*v)),
                           "direction_deg": float(np.degrees(np.arctan2(v[1], v[0])) % 360),
                           "score": float(scores[best]), "threshold": threshold,
                           "searched_speed_mps": float(np.hypot(vx[best], vy[best])),
                           "searched_direction_deg": float(np.degrees(np.arctan2(vy[best], vx[best])) % 360)})
    return out


def _difference_null(original: Residual, runs: list[Residual], plan: ScorePlan, half_widths: np.ndarray,
                     rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """(threshold, noise scale of each candidate) of the telemetry's residual less the runs' mean
    (module docstring, 3)."""
    n_seg = original.segments.shape[0]
    draws = []
    for _ in range(NULL_DRAWS):
        mine = np.tensordot(flip_signs(n_seg, rng), original.segments, axes=1) / n_seg
        signs = flip_signs(n_seg, rng)
        theirs = np.mean([np.tensordot(signs, run.segments, axes=1) for run in runs], axis=0) / n_seg
        draws.append(plan(mine - theirs))
    return noise_threshold(np.array(draws), half_widths, n_seg)
