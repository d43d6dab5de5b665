"""Frozen flow found in AO telemetry, as Poyneer, van Dam & Veran (2009, JOSA A 26, 833) find it.

A layer of velocity v that translates puts, in the temporal power spectrum of every spatial
Fourier mode k of the phase, a peak at the temporal frequency ``f = -k.v`` (numpy's sign
convention: ``phi(x - v t)`` has Fourier coefficients ``exp(-2 pi i k.v t) Phi(k)``). Peaks that
line up across many modes identify the layer; the frozen share is the power in those peaks over
the total power of the modes (the controllable band: the Fourier modes of the actuator grid).

Here, on POL commands (frames x actuators, any unit of OPD):

1. each frame becomes a map on the actuator grid (zero outside the actuators), and its 2-D FFT the
   modes k (cycles per m; the grid pitch gives the scale); the mean over time is removed;
2. each mode's two-sided temporal PSD (Welch, Hann, ``segment_frames`` per segment);
3. each PSD bin's excess over its local background, the mean of the bins ``PEAK_HALF_WIDTH`` to
   ``BACKGROUND_HALF_WIDTH`` away on either side (an unbiased estimate of a smooth spectrum, so
   noise sums to zero on average);
4. a search over a grid of velocities: a candidate's score is the excess, as a fraction of the
   mode's power (each mode weighs alike), summed over the bins within ``PEAK_HALF_WIDTH`` of
   ``-k.v`` in every mode whose ``|k.v|`` is resolved from 0 Hz
   (at least ``MIN_OFFSET_BINS``: a slow layer's peak cannot be told from the 0-Hz power of
   evolution in place, which Poyneer et al. cannot count either); the best candidate is a layer if its score stands
   ``DETECTION_SIGMA`` robust standard deviations above the scores of all candidates, and its
   bins are then cleared before the next search (at most ``max_layers``).

The share so measured is below the true frozen share by the power of the unresolved modes
(the low spatial frequencies, where k.v is small): it is the quantity Poyneer et al. report, and
the tests calibrate it on pure frozen flow measured the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from .errors import PipelineInputError

PEAK_HALF_WIDTH = 3
"""Bins either side of -k.v counted in a peak: the Hann window's main lobe (2 bins) and the
spread of a mode over its neighbours on the finite actuator grid."""

BACKGROUND_HALF_WIDTH = 12
"""Bins either side of a bin over which its background is averaged (outside the peak)."""

MIN_OFFSET_BINS = 2 * PEAK_HALF_WIDTH
"""A mode counts for a candidate only where its -k.v lies this many bins from 0 Hz: nearer, the
peak sits on the shoulder of the 0-Hz power of slow evolution and cannot be told from it."""

DETECTION_SIGMA = 5.0
"""A layer's score must exceed the candidates' median by this many robust standard deviations."""


@dataclass
class FrozenFlow:
    """What the telemetry shows: the layers found (velocity, m/s, as (vx, vy) along the actuator
    grid's columns and rows, and the share of the total power in their peaks) and their sum."""

    share: float
    layers: list[dict] = field(default_factory=list)
    resolution_hz: float = 0.0
    segment_frames: int = 0


def mode_spectra(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                 frame_rate_hz: float, segment_frames: int):
    """(f (bins,) Hz, kx, ky (modes,) cycles per m, PSD (bins, modes)) of the POL's spatial
    Fourier modes, the k = 0 mode left out."""
    pol = np.asarray(pol, dtype=float)
    if pol.ndim != 2 or pol.shape[1] != len(actuator_ij):
        raise PipelineInputError(f"POL telemetry must be frames x {len(actuator_ij)} actuators, not {pol.shape}.")
    if not np.all(np.isfinite(pol)):
        raise PipelineInputError("the POL telemetry holds non-finite values.")
    if pol.shape[0] < 4 * segment_frames:
        raise PipelineInputError(f"the POL telemetry has {pol.shape[0]} frames: at least {4 * segment_frames} "
                                 f"(4 segments of {segment_frames}) are needed to find frozen flow.")
    n = actuators_across
    maps = np.zeros((pol.shape[0], n, n))
    maps[:, actuator_ij[:, 0], actuator_ij[:, 1]] = (pol - pol.mean(axis=0)) * apodizer(actuator_ij)
    modes = np.fft.fft2(maps, axes=(1, 2)).reshape(pol.shape[0], -1)
    k = np.fft.fftfreq(n, pitch_m)
    ky, kx = (a.ravel() for a in np.meshgrid(k, k, indexing="ij"))
    keep = (kx != 0) | (ky != 0)
    f, psd = signal.welch(modes[:, keep], fs=frame_rate_hz, window="hann", nperseg=segment_frames,
                          return_onesided=False, detrend=False, axis=0)
    return f, kx[keep], ky[keep], psd


def apodizer(actuator_ij: np.ndarray) -> np.ndarray:
    """A radial Hann taper over the actuators, 1 at their centroid and 0 just beyond the farthest:
    without it the edge of the pupil spreads the low spatial frequencies' power (a hundred times
    the DM cutoff's) over every mode, near 0 Hz, and buries the wind peaks."""
    ij = np.asarray(actuator_ij, dtype=float)
    r = np.hypot(*(ij - ij.mean(axis=0)).T)
    return 0.5 * (1 + np.cos(np.pi * r / (r.max() + 1.0)))


def _circular_sum(x: np.ndarray, half_width: int) -> np.ndarray:
    """Sum of ``x`` (bins, modes) over the bins within ``half_width`` of each bin, periodic in
    frequency (the two-sided spectrum wraps at the Nyquist frequency)."""
    padded = np.concatenate([x[-half_width:], x, x[:half_width]]) if half_width else x
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(padded, axis=0)])
    return c[2 * half_width + 1:] - c[:-2 * half_width - 1]


def excess_power(psd: np.ndarray) -> np.ndarray:
    """Each bin's power above the mean of its background bins (same shape as ``psd``)."""
    inner, outer = _circular_sum(psd, PEAK_HALF_WIDTH), _circular_sum(psd, BACKGROUND_HALF_WIDTH)
    background = (outer - inner) / (2 * (BACKGROUND_HALF_WIDTH - PEAK_HALF_WIDTH))
    return psd - background


def _scores(windowed: np.ndarray, f_step: float, kx: np.ndarray, ky: np.ndarray, vx: np.ndarray, vy: np.ndarray):
    """Score of each candidate velocity (vx[i], vy[i]): the windowed excess at -k.v summed over the
    resolved modes."""
    n_bins = windowed.shape[0]
    out = np.empty(len(vx))
    modes = np.arange(len(kx))
    for start in range(0, len(vx), 512):
        sl = slice(start, start + 512)
        bins = -(np.outer(vx[sl], kx) + np.outer(vy[sl], ky)) / f_step  # fractional bin of -k.v
        nearest = np.rint(bins).astype(int)
        resolved = np.abs(nearest) >= MIN_OFFSET_BINS
        out[sl] = np.sum(np.where(resolved, windowed[nearest % n_bins, modes], 0.0), axis=1)
    return out


def find_frozen_flow(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                     frame_rate_hz: float, segment_frames: int = 512, max_speed_mps: float = 80.0,
                     speed_step_mps: float = 1.0, max_layers: int = 5) -> FrozenFlow:
    """Frozen-flow layers and the frozen share of ``pol`` (frames x actuators; module docstring)."""
    f, kx, ky, psd = mode_spectra(pol, np.asarray(actuator_ij), actuators_across, pitch_m, frame_rate_hz,
                                  segment_frames)
    f_step = frame_rate_hz / segment_frames
    mode_power = psd.sum(axis=0)
    total = float(mode_power.sum())
    excess = excess_power(psd)
    grid = np.arange(-max_speed_mps, max_speed_mps + 0.5 * speed_step_mps, speed_step_mps)
    vx, vy = (a.ravel() for a in np.meshgrid(grid, grid))
    n_bins, modes = psd.shape[0], np.arange(len(kx))
    layers = []
    for _ in range(max_layers):
        windowed = _circular_sum(excess, PEAK_HALF_WIDTH) / mode_power  # each mode weighs alike
        scores = _scores(windowed, f_step, kx, ky, vx, vy)
        best = int(np.argmax(scores))
        median = np.median(scores)
        spread = 1.4826 * np.median(np.abs(scores - median))
        if not total > 0 or scores[best] <= median + DETECTION_SIGMA * max(spread, 1e-300):
            break
        fine = np.arange(-speed_step_mps, speed_step_mps * 1.01, speed_step_mps / 4)  # refine about it
        fx, fy = (a.ravel() + b for a, b in zip(np.meshgrid(fine, fine), (vx[best], vy[best])))
        fine_scores = _scores(windowed, f_step, kx, ky, fx, fy)
        v = np.array([fx[np.argmax(fine_scores)], fy[np.argmax(fine_scores)]])
        centre = np.rint(-(kx * v[0] + ky * v[1]) / f_step).astype(int)
        resolved = np.abs(centre) >= MIN_OFFSET_BINS
        power = np.zeros(len(kx))
        for offset in range(-PEAK_HALF_WIDTH, PEAK_HALF_WIDTH + 1):
            rows = (centre + offset) % n_bins
            power += np.where(resolved, excess[rows, modes], 0.0)
            excess[rows[resolved], modes[resolved]] = 0.0  # counted once
        layers.append({"vx_mps": float(v[0]), "vy_mps": float(v[1]), "speed_mps": float(np.hypot(*v)),
                       "direction_deg": float(np.degrees(np.arctan2(v[1], v[0])) % 360),
                       "power_fraction": float(np.mean(power / mode_power)),
                       "total_power_fraction": float(power.sum() / total)})
    share = float(sum(layer["power_fraction"] for layer in layers))
    return FrozenFlow(share, layers, f_step, segment_frames)
