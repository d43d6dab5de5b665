"""Frozen flow found in AO telemetry, as Poyneer, van Dam & Veran (2009, JOSA A 26, 833) find it.

A layer of velocity v that translates puts, in the temporal power spectrum of every spatial
Fourier mode k of the phase, a peak at the temporal frequency ``f = -k.v`` (numpy's sign
convention: ``phi(x - v t)`` has Fourier coefficients ``exp(-2 pi i k.v t) Phi(k)``). Peaks that
line up across many modes identify the layer; the frozen share is the power in those peaks, as a
fraction of each mode's power, averaged over the modes of the controllable band (the Fourier
modes of the actuator grid).

Here, on POL commands (frames x actuators, any unit of OPD):

1. each frame becomes a map on the actuator grid (radially tapered, zero outside the actuators),
   its 2-D FFT the modes k (cycles per m; the grid pitch gives the scale); the mean over time is
   removed;
2. each mode's two-sided temporal periodogram on Welch's segments (Hann, ``segment_frames`` each,
   half overlapping);
3. each bin's *excess* over the bin at the opposite frequency, ``P(f) - P(-f)``. A translation is
   one-sided in f, while evolution in place (at any rate, slow or fast) and measurement noise are
   even in f, so the mirror bin is an unbiased background wherever it holds no other layer's
   peak; unlike a local background it holds no share of the 0-Hz power of slow evolution,
   nor of the overlapping peaks of the other layers;
4. a search over a grid of velocities: a candidate's score is the excess, as a fraction of the
   mode's power (each mode weighs alike), summed over the bins within a half-width of ``-k.v``
   in every mode whose peak does not reach its mirror (``|k.v|`` resolved from 0 Hz); the
   half-width grows with the speed (``SCORE_SPREAD``), as the peak of a fast layer spreads over
   more bins (a mode mixes the spatial frequencies within the taper's main lobe, and the layer
   moves each by its own k.v);
5. the best candidate, its score in units of the noise's at its half-width, is a layer if it
   stands above the highest that any of ``NULL_DRAWS`` sign-flipped copies of the excess reaches
   (each segment's excess multiplied by +1 or -1, half of each: under no frozen flow the
   segments' excesses are even in sign, so the copies sample the best score noise alone
   reaches, every velocity searched included; a layer's peak cancels in them; the copies' scores
   also give the noise's scale at each half-width, and the threshold is scaled up for the
   segments' overlap). Its power, counted over a peak widened with the layer's speed
   (``APERTURE_SPREAD``), is then cleared before the next search (at most ``max_layers``).

The share so measured is below the true frozen share by the power of the unresolved modes
(the low spatial frequencies, where k.v is small) and of the layers too weak to be found in the
telemetry's length: it is the quantity Poyneer et al. report, and the tests calibrate it on known
skies measured the same way.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from .errors import PipelineInputError

SEGMENT_FRAMES = 2048
"""Welch segment (frames): 0.49 Hz at 1 kHz, 0.9 m/s at the DM's cutoff; 15 half-overlapping
segments in 16.4 s (``e2e.frozen_share``'s record), 33 in 35 s."""

PEAK_HALF_WIDTH = 3
"""Bins either side of -k.v in a candidate's score: the Hann window's main lobe (2 bins) and the
spread of a mode over its neighbours on the finite actuator grid."""

SCORE_SPREAD = 1.0
"""A candidate of speed |v| is scored over ``|v| x SCORE_SPREAD / (grid width)`` Hz either side of
-k.v (at least ``PEAK_HALF_WIDTH`` bins): the half-width of the taper's main lobe (1 / width) times
the speed. Measured: in the loop's POL of the quickstart's sky, scored over ``PEAK_HALF_WIDTH``
alone, none of its 58 m/s layers is found; at 1.0 the two strongest (11 % and 10 % of its Cn2)
are (on that sky sampled at the actuators one of them is missed: tests/test_layer_model.py)."""

APERTURE_SPREAD = 2.5
"""A found layer's peak is counted, and cleared, over ``|v| x APERTURE_SPREAD / (grid width)`` Hz
either side of -k.v (at least ``PEAK_HALF_WIDTH`` bins): a mode of the tapered grid mixes the
spatial frequencies within the taper's main lobe (2 / width to its first zero, in each
direction), weighted by the k^(-11/3) spectrum, and the layer moves each by its own k.v. Measured
(tests/test_frozen_flow.py): at 1.0 the lobe's tails come back as false layers along the same
wind, at 2.5 they do not."""

NULL_DRAWS = 19
"""Sign-flipped copies of the excess whose best scores a layer must beat: a false layer in at most
one search in 20 (p < 0.05)."""

OVERLAP_CORRELATION = 0.167
"""Correlation of the periodograms of two Hann segments overlapping by half (Harris 1978, Proc.
IEEE 66, 51, Table 1). Random signs cancel it, so the copies' scores scatter less than the
excess's own by ``sqrt(1 + 2 rho (K - 1) / K)`` over K segments: the threshold is scaled up by
it (1.15 at K = 15)."""


@dataclass
class FrozenFlow:
    """What the telemetry shows: the layers found (velocity, m/s, as (vx, vy) along the actuator
    grid's columns and rows, and the share of the power in their peaks) and their sum."""

    share: float
    layers: list[dict] = field(default_factory=list)
    resolution_hz: float = 0.0
    segment_frames: int = 0
    null_score: float = 0.0
    """The detection threshold, in units of the noise's score at each candidate's half-width."""


def mode_segments(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                  segment_frames: int):
    """(kx, ky (modes,) cycles per m, periodograms (segments, bins, modes)) of the POL's spatial
    Fourier modes on Welch's segments (Hann, half overlapping), the k = 0 mode left out; the
    periodograms' mean over segments is Welch's two-sided PSD up to a constant factor."""
    pol = np.asarray(pol, dtype=float)
    if pol.ndim != 2 or pol.shape[1] != len(actuator_ij):
        raise PipelineInputError(f"POL telemetry must be frames x {len(actuator_ij)} actuators, not {pol.shape}.")
    if not np.all(np.isfinite(pol)):
        raise PipelineInputError("the POL telemetry holds non-finite values.")
    if pol.shape[0] < 4 * segment_frames:
        raise PipelineInputError(f"the POL telemetry has {pol.shape[0]} frames: at least {4 * segment_frames} "
                                 f"(4 segments of {segment_frames}) are needed to find frozen flow.")
    kx, ky, modes = mode_series(pol, actuator_ij, actuators_across, pitch_m)
    hop = segment_frames // 2
    starts = range(0, pol.shape[0] - segment_frames + 1, hop)
    window = signal.get_window("hann", segment_frames).astype(np.float32)[:, None]
    periodograms = np.stack([np.abs(np.fft.fft(modes[s:s + segment_frames] * window, axis=0)) ** 2
                             for s in starts]).astype(np.float32)
    return kx, ky, periodograms


def mode_series(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float):
    """(kx, ky (modes,) cycles per m, coefficients (frames, modes) complex) of the POL's spatial
    Fourier modes: each frame, less the mean frame, tapered (:func:`apodizer`) on the DM grid and
    Fourier transformed; the k = 0 mode left out."""
    n = actuators_across
    maps = np.zeros((pol.shape[0], n, n), dtype=np.float32)
    maps[:, actuator_ij[:, 0], actuator_ij[:, 1]] = (pol - pol.mean(axis=0)) * apodizer(actuator_ij)
    k = np.fft.fftfreq(n, pitch_m)
    ky, kx = (a.ravel() for a in np.meshgrid(k, k, indexing="ij"))
    keep = (kx != 0) | (ky != 0)
    return kx[keep], ky[keep], np.fft.fft2(maps, axes=(1, 2)).reshape(pol.shape[0], -1)[:, keep]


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


def mirror_excess(psd: np.ndarray) -> np.ndarray:
    """Each bin's power above the bin at the opposite frequency, ``P(f) - P(-f)`` (``psd``:
    (..., bins, modes), two-sided in numpy's FFT order)."""
    n_bins = psd.shape[-2]
    return psd - np.take(psd, (-np.arange(n_bins)) % n_bins, axis=-2)


def score_half_widths(vx: np.ndarray, vy: np.ndarray, f_step: float, width_m: float) -> np.ndarray:
    """Bins either side of -k.v over which each candidate (vx[i], vy[i]) is scored (``SCORE_SPREAD``)."""
    return np.maximum(PEAK_HALF_WIDTH, np.rint(SCORE_SPREAD * np.hypot(vx, vy) / width_m / f_step)).astype(int)


class ScorePlan:
    """The score of each candidate velocity (vx[i], vy[i]) on any ``fraction`` (bins, modes): the
    excess as a fraction of each mode's power, summed over the candidate's half-width about
    -k.v in the modes whose window does not reach its mirror image. Where each candidate's bins
    lie is worked out once, for the null copies and every search of a telemetry set alike."""

    def __init__(self, n_bins: int, f_step: float, kx: np.ndarray, ky: np.ndarray, vx: np.ndarray,
                 vy: np.ndarray, half_widths: np.ndarray):
        self.n_candidates = len(vx)
        n_modes = len(kx)
        zero = n_bins * n_modes  # an appended zero: the window of a mode not resolved from 0 Hz
        self.groups = []  # (half-width, its candidates, flat index of each (candidate, mode)'s window)
        for half in np.unique(half_widths):
            candidates = np.nonzero(half_widths == half)[0]
            nearest = np.rint(-(np.outer(vx[candidates], kx) + np.outer(vy[candidates], ky)) / f_step).astype(int)
            flat = (nearest % n_bins) * n_modes + np.arange(n_modes)
            flat[np.abs(nearest) <= half] = zero
            self.groups.append((int(half), candidates, flat.astype(np.intp)))

    def __call__(self, fraction: np.ndarray) -> np.ndarray:
        out = np.empty(self.n_candidates)
        for half, candidates, flat in self.groups:
            windowed = np.append(_circular_sum(fraction, half).ravel(), 0.0)
            out[candidates] = windowed[flat].sum(axis=1)
        return out


def flip_signs(n_segments: int, rng: np.random.Generator) -> np.ndarray:
    """A sign per segment, +1 for half of them and -1 for the other half (an odd count: one
    segment left out, 0, the rest balanced)."""
    signs = np.where(rng.permutation(n_segments) < n_segments // 2, 1.0, -1.0)
    if n_segments % 2:
        signs[rng.integers(n_segments)] = 0.0
    return signs


def noise_threshold(draws: np.ndarray, half_widths: np.ndarray, n_segments: int) -> tuple[float, np.ndarray]:
    """(threshold, noise scale of each candidate's score) from null copies' scores ``draws``
    (copies, candidates): the scale is the copies' sd at each half-width, the threshold the
    highest score in those units that a copy reaches, scaled for the segments' overlap
    (``OVERLAP_CORRELATION``)."""
    scale = np.empty(len(half_widths))
    for half in np.unique(half_widths):
        scale[half_widths == half] = np.std(draws[:, half_widths == half])
    best = float(np.max(draws / scale))
    return best * np.sqrt(1 + 2 * OVERLAP_CORRELATION * (n_segments - 1) / n_segments), scale


def _null_scores(segments_excess: np.ndarray, mode_power: np.ndarray, plan: ScorePlan, half_widths: np.ndarray,
                 rng: np.random.Generator) -> tuple[float, np.ndarray]:
    """(threshold, noise scale of each candidate's score) of :func:`noise_threshold` over
    ``NULL_DRAWS`` copies of the excess, each segment's sign flipped at random (half of them),
    scored at every candidate of ``plan``."""
    n_seg = segments_excess.shape[0]
    draws = []
    for _ in range(NULL_DRAWS):
        flipped = np.tensordot(flip_signs(n_seg, rng), segments_excess, axes=1) / n_seg
        draws.append(plan(flipped / mode_power))
    return noise_threshold(np.array(draws), half_widths, n_seg)


def candidate_velocities(max_speed_mps: float, speed_step_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """(vx, vy) m/s of the searched winds: a square grid of ``speed_step_mps``, kept within a disc
    of ``max_speed_mps`` (not the square's corners)."""
    grid = np.arange(-max_speed_mps, max_speed_mps + 0.5 * speed_step_mps, speed_step_mps)
    vx, vy = (a.ravel() for a in np.meshgrid(grid, grid))
    within = np.hypot(vx, vy) <= max_speed_mps + 1e-9
    return vx[within], vy[within]


def find_frozen_flow(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float,
                     frame_rate_hz: float, segment_frames: int = SEGMENT_FRAMES, max_speed_mps: float = 80.0,
                     speed_step_mps: float = 1.0, max_layers: int = 7, seed: int = 0) -> FrozenFlow:
    """Frozen-flow layers and the frozen share of ``pol`` (frames x actuators; module docstring).
    ``seed`` draws the sign flips of the detection threshold."""
    kx, ky, segments = mode_segments(pol, np.asarray(actuator_ij), actuators_across, pitch_m, segment_frames)
    f_step = frame_rate_hz / segment_frames
    psd = segments.mean(axis=0)
    mode_power = psd.sum(axis=0)
    if not np.all(mode_power > 0):
        raise PipelineInputError("the POL telemetry does not vary in time: no frozen flow can be found in it.")
    segments_excess = mirror_excess(segments)
    excess = segments_excess.mean(axis=0)
    vx, vy = candidate_velocities(max_speed_mps, speed_step_mps)
    n_bins, width_m = psd.shape[0], actuators_across * pitch_m
    half_widths = score_half_widths(vx, vy, f_step, width_m)
    plan = ScorePlan(n_bins, f_step, kx, ky, vx, vy, half_widths)
    threshold, scale = _null_scores(segments_excess, mode_power, plan, half_widths, np.random.default_rng(seed))
    mirror = (-np.arange(n_bins)) % n_bins
    layers = []
    for _ in range(max_layers):
        fraction = excess / mode_power  # each mode weighs alike
        scores = plan(fraction) / scale
        best = int(np.argmax(scores))
        if not scores[best] > threshold:
            break
        fine = np.arange(-speed_step_mps, speed_step_mps * 1.01, speed_step_mps / 4)  # refine about it
        fx, fy = (a.ravel() + b for a, b in zip(np.meshgrid(fine, fine), (vx[best], vy[best])))
        fine_scores = ScorePlan(n_bins, f_step, kx, ky, fx, fy, np.full(len(fx), half_widths[best]))(fraction)
        v = np.array([fx[np.argmax(fine_scores)], fy[np.argmax(fine_scores)]])
        power = clear_peaks(excess, mirror, *peak_window(v, kx, ky, f_step, width_m))
        layers.append({"vx_mps": float(v[0]), "vy_mps": float(v[1]), "speed_mps": float(np.hypot(*v)),
                       "direction_deg": float(np.degrees(np.arctan2(v[1], v[0])) % 360),
                       "power_fraction": float(np.mean(power / mode_power)),
                       "score": float(scores[best])})
    share = float(sum(layer["power_fraction"] for layer in layers))
    return FrozenFlow(share, layers, f_step, segment_frames, threshold)


def peak_window(v_mps, kx: np.ndarray, ky: np.ndarray, f_step_hz: float, width_m: float):
    """(centre bins per mode, half-width in bins) over which a layer of velocity ``v_mps``'s peaks
    are counted and cleared: ``-k.v``, and ``APERTURE_SPREAD`` times its speed over the grid's
    width (at least ``PEAK_HALF_WIDTH`` bins)."""
    centre = -(kx * v_mps[0] + ky * v_mps[1]) / f_step_hz
    return centre, max(PEAK_HALF_WIDTH, APERTURE_SPREAD * np.hypot(*v_mps) / width_m / f_step_hz)


def clear_peaks(excess: np.ndarray, mirror: np.ndarray, centre_bins: np.ndarray, half_width_bins: float):
    """The excess (per mode) within ``half_width_bins`` of each mode's ``centre_bins``, on the
    peak's side of 0 Hz, in the modes that a score counts (``|centre| > PEAK_HALF_WIDTH``); those
    bins and their mirrors are then zeroed, so that the power is counted once."""
    n_bins = excess.shape[0]
    power = np.zeros(excess.shape[1])
    for m in np.nonzero(np.abs(np.rint(centre_bins)) > PEAK_HALF_WIDTH)[0]:
        c = centre_bins[m]
        lo, hi = int(np.ceil(c - half_width_bins)), int(np.floor(c + half_width_bins))
        lo, hi = (max(lo, 1), min(hi, n_bins // 2 - 1)) if c > 0 else (max(lo, -(n_bins // 2) + 1), min(hi, -1))
        rows = np.arange(lo, hi + 1) % n_bins
        power[m] = excess[rows, m].sum()
        excess[rows, m] = 0.0
        excess[mirror[rows], m] = 0.0
    return power
