"""A frame with the AO-speckle statistics of its whole exposure (docs/SCIENCE.md, "Frames").

A simulated frame averages M snapshots taken in S short AO segments. Its AO-speckle fluctuation
about the controller's mean halo has, per pixel, the variance ``sigma^2 V_own`` with

    V_own = sum_ij rho(k_i - k_j) / M^2           (the snapshots' AO frames k_i),

where a real exposure whose coadds integrate over the windows W has ``sigma^2 V_exp``,

    V_exp = sum_{t, t' in W} rho(t - t') / |W|^2  (W in AO frames),

rho being the normalised autocovariance of the coronagraphic intensity at that separation. With
``s = sqrt(V_exp / V_own)`` (at most 1) the frame

    F = E + s (own - E) + companions

has the mean of ``own`` and the fluctuation of the exposure: ``own`` is the frame's star image,
``E`` its expected star image (the mean over one pool of the same controller's residuals, spread
over the half, each propagated with this frame's static aberrations and pointing), and the
companions are kept as simulated (their own speckle noise is 1e-4 of the star's). 1 / V_exp and
1 / V_own are the independent realisations the exposure and the simulated frame hold.

rho is measured in annuli 2 lambda/D wide every lambda/D on a contiguous probe of each
controller's loop (a snapshot every AO frame), summed to its first negative lag
(:func:`annulus_autocorrelation`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Annuli (lambda/D) where rho is measured: centred on 1, 2, 3, ... lambda/D, each the pixels
#: within ANNULUS_HALF_WIDTH_LOD of its centre (choice: 2 lambda/D wide, so that at 3 lambda/D
#: some 40 speckles enter each estimate, three times as many as in 1 lambda/D, where six 2 s
#: probes of the tiny system scattered by +-9 %; s is interpolated in radius between the centres)
ANNULUS_HALF_WIDTH_LOD = 1.0

#: Every PIXEL_STRIDE-th pixel along each axis enters rho, at least (choice: speckles are
#: lambda/D = 7 px wide in L', 4 px in K; a stride of 2 loses nothing and quarters the probe's
#: memory), and no more than MAX_PROBE_PIXELS pixels (the stride grows on larger frames: 20 000
#: pixels of a 2000-frame probe are 160 MB; a 256-px frame keeps its stride of 2)
PIXEL_STRIDE, MAX_PROBE_PIXELS = 2, 20_000

#: pixels whose time series are Fourier transformed at once (memory: 4096 x 1024 complex, 64 MB)
CHUNK_PIXELS = 1024


def probe_pixels(radius_lod: np.ndarray) -> np.ndarray:
    """The pixels (boolean map) whose intensity the probe records: beyond 0.5 lambda/D, on a grid
    of stride at least :data:`PIXEL_STRIDE`, at most :data:`MAX_PROBE_PIXELS` of them."""
    outside = radius_lod >= 0.5
    stride = max(PIXEL_STRIDE, int(np.ceil(np.sqrt(outside.sum() / MAX_PROBE_PIXELS))))
    keep = np.zeros(radius_lod.shape, bool)
    keep[::stride, ::stride] = True
    return keep & outside


@dataclass(frozen=True)
class SpeckleCorrelation:
    """The normalised autocovariance of the coronagraphic intensity per annulus.

    Attributes
    ----------
    centres_lod : ndarray, (n_rings,)
        Annulus centres (lambda/D).
    rho : ndarray, (n_rings, n_lags)
        rho at lags 0, 1, ... AO frames (rho[:, 0] = 1), zero from each annulus's first
        negative lag on.
    frame_rate_hz : float
        AO frame rate (Hz): a lag of 1 is 1 / frame_rate_hz seconds.
    """

    centres_lod: np.ndarray
    rho: np.ndarray
    frame_rate_hz: float

    def lifetime_s(self) -> np.ndarray:
        """Integrated correlation time per annulus (s): int_0^inf rho dt by the trapezoid rule,
        (sum_l rho_l - 1/2) / frame_rate. For rho = exp(-t / tau) it is tau, and a long exposure
        T holds T / (2 tau) independent realisations."""
        return (self.rho.sum(axis=1) - 0.5) / self.frame_rate_hz

    def at_lod(self, values: np.ndarray, lod: float) -> float:
        """``values`` (one per annulus) interpolated at ``lod`` lambda/D."""
        return float(np.interp(lod, self.centres_lod, values))


def annulus_autocorrelation(snapshots: np.ndarray, radius_lod: np.ndarray, frame_rate_hz: float,
                            max_lag: int | None = None) -> SpeckleCorrelation:
    """rho per annulus from a contiguous time series of images, one per AO frame.

    Parameters
    ----------
    snapshots : ndarray, (P, n_pix)
        Intensity (any unit) of ``n_pix`` pixels at P consecutive AO frames.
    radius_lod : ndarray, (n_pix,)
        Each pixel's distance from the star (lambda/D).
    frame_rate_hz : float
        AO frame rate (Hz).
    max_lag : int, optional
        Largest lag (AO frames); default P // 2.

    Returns
    -------
    SpeckleCorrelation
        For each annulus, c(l) = mean over its pixels and over t of dI(t) dI(t + l) (dI about
        each pixel's mean over the probe), rho = c / c(0), corrected for the removed mean
        (:func:`_unbiased`) and set to 0 from its first negative lag on (the noise of the tail).
    """
    x = np.asarray(snapshots)
    n_t = x.shape[0]
    max_lag = n_t // 2 if max_lag is None else min(int(max_lag), n_t - 1)
    centres = np.arange(1, int(np.ceil(radius_lod.max())) + 1, dtype=float)
    member = np.abs(radius_lod[None, :] - centres[:, None]) < ANNULUS_HALF_WIDTH_LOD  # (rings, pixels)
    n_fft = 1 << int(np.ceil(np.log2(2 * n_t)))
    ring_sums = np.zeros((max_lag + 1, centres.size))
    for start in range(0, x.shape[1], CHUNK_PIXELS):  # the FFT of every pixel at once would need GBs
        dx = x[:, start:start + CHUNK_PIXELS].astype(float)
        dx -= dx.mean(axis=0)
        spec = np.fft.rfft(dx, n=n_fft, axis=0)
        acov = np.fft.irfft(spec.real ** 2 + spec.imag ** 2, n=n_fft, axis=0)[:max_lag + 1]  # sums over t
        ring_sums += acov @ member[:, start:start + CHUNK_PIXELS].T
    counts = member.sum(axis=1)
    keep = counts > 0
    acov = ring_sums[:, keep] / counts[keep] / (n_t - np.arange(max_lag + 1))[:, None]
    good = acov[0] > 0
    rhos = [_unbiased(c / c[0], n_t) for c in acov[:, good].T]
    return SpeckleCorrelation(centres[keep][good], np.array(rhos), float(frame_rate_hz))


def _truncated(rho: np.ndarray) -> np.ndarray:
    """rho set to 0 from its first negative lag on."""
    negative = np.flatnonzero(rho < 0)
    return np.concatenate([rho[:negative[0]], np.zeros(rho.size - negative[0])]) if negative.size else rho


def _unbiased(rho_hat: np.ndarray, n_t: int, iterations: int = 10) -> np.ndarray:
    """rho from its estimate about the probe's own mean, truncated (:func:`_truncated`).

    Removing the mean of P frames lowers every lag's autocovariance by the variance of that mean,
    sigma^2 V_P (V_P the :func:`exposure_variance` of one contiguous window of P frames):
    rho_hat = (rho - V_P) / (1 - V_P). Solved by fixed-point iteration (V_P ~ 2 tau / P is small;
    a 1 s probe of 30 ms speckles reads rho 6 % low at every lag without it)."""
    rho = _truncated(rho_hat)
    pairs, norm = _lag_pairs(np.ones(n_t, bool), rho.size)  # one contiguous window of the probe's P frames
    for _ in range(iterations):
        v_p = float((rho[None, :pairs.size] @ pairs / norm)[0])  # exposure_variance, the pairs counted once
        rho = _truncated(rho_hat * (1.0 - v_p) + v_p)
    return rho


def exposure_windows(itime_s: float, coadds: int, coadd_period_s: float, frame_rate_hz: float) -> np.ndarray:
    """Indicator (AO frames) of a frame's integration: ``coadds`` windows of ``itime_s``, one every
    ``coadd_period_s`` (itime + read), as booleans over the whole span, both rounded to whole
    AO frames."""
    period = max(1, int(round(coadd_period_s * frame_rate_hz)))
    return (np.arange(coadds * period) % period) < max(1, int(round(itime_s * frame_rate_hz)))


def exposure_variance(rho: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """V_exp per annulus: sum_{t, t' in W} rho(|t - t'|) / |W|^2 (rho: (n_rings, n_lags) at lags of
    one AO frame, zero beyond; windows: the indicator of :func:`exposure_windows`)."""
    pairs, norm = _lag_pairs(windows, rho.shape[1])
    return rho[:, :pairs.size] @ pairs / norm


def _lag_pairs(windows: np.ndarray, n_lags: int) -> tuple[np.ndarray, float]:
    """The pairs (t, t') of the windows at each lag |t - t'| < n_lags, and |W|^2: V_exp = rho @
    pairs / |W|^2."""
    w = windows.astype(float)
    n_lags = min(n_lags, w.size)
    pairs = np.array([w[:w.size - lag] @ w[lag:] for lag in range(n_lags)])  # ordered pairs at +lag
    return np.concatenate([[pairs[0]], 2 * pairs[1:]]), w.sum() ** 2


def snapshot_variance(rho: np.ndarray, snapshot_frames) -> np.ndarray:
    """V_own per annulus: sum_ij rho(|k_i - k_j|) / M^2 over the M snapshots' AO frames k
    (rho: (n_rings, n_lags), zero beyond its lags)."""
    k = np.asarray(snapshot_frames, dtype=np.int64)
    lags = np.abs(k[:, None] - k[None, :]).ravel()
    inside = lags < rho.shape[1]
    return rho[:, lags[inside]].sum(axis=1) / k.size ** 2


def fluctuation_scale(v_exp: np.ndarray, v_own: np.ndarray) -> np.ndarray:
    """s = sqrt(V_exp / V_own) per annulus, at most 1 (a simulated frame never holds fewer
    realisations' worth of fluctuation than it has)."""
    return np.minimum(1.0, np.sqrt(v_exp / v_own))


def scale_map(scale: np.ndarray, centres_lod: np.ndarray, radius_lod: np.ndarray) -> np.ndarray:
    """s at every pixel: linear in radius between the annulus centres, constant beyond them."""
    return np.interp(radius_lod, centres_lod, scale)


def exposure_frame(own_star: np.ndarray, expected_star: np.ndarray, companions: np.ndarray,
                   scale: np.ndarray) -> np.ndarray:
    """F = E + s (own - E) + companions (e-/s/px; ``scale`` a map or a number)."""
    return expected_star + scale * (own_star - expected_star) + companions


@dataclass
class HeldFrame:
    """One frame of :class:`ExposureFrames` until its pool is complete: the means of its
    snapshots (e-/s/px), its static aberrations (m, science grid) and its snapshots' AO frames."""

    own_star: np.ndarray
    companions: np.ndarray | float
    static_opd_m: np.ndarray
    snapshot_frames: list


class ExposureFrames:
    """The frames of one controller, held until all its snapshots are in, then composed with
    :func:`exposure_frame`.

    Parameters
    ----------
    n_frames, snapshots_per_frame : int
        The half's frames and each frame's snapshots.
    pool_size : int
        Residuals averaged into each frame's expected image E (at most; evenly spread over the
        half). One snapshot's residual in ``stride`` is held, so that about ``pool_size`` are.
    """

    def __init__(self, n_frames: int, snapshots_per_frame: int, pool_size: int):
        self.pool_size = int(pool_size)
        self.stride = max(1, (n_frames * snapshots_per_frame) // self.pool_size)
        self.frames: list[HeldFrame] = []
        self.pool: list[tuple[int, np.ndarray, tuple]] = []  # (frame index, residual OPD float32, tilt)
        self._seen = 0
        self._star = self._companions = 0.0
        self._frames_k: list[int] = []

    def add(self, star: np.ndarray, companions, tilt, residual_opd_m: np.ndarray, ao_frame: int) -> None:
        """One snapshot of the current frame: its star and companion images (e-/s/px), the star's
        tilt (rad), the residual it was made from (m, loop grid) and its AO frame."""
        self._star = self._star + star
        self._companions = self._companions + companions
        self._frames_k.append(int(ao_frame))
        if self._seen % self.stride == 0:
            self.pool.append((len(self.frames), np.asarray(residual_opd_m, np.float32).copy(), tuple(tilt)))
        self._seen += 1

    def close_frame(self, static_opd_m: np.ndarray) -> None:
        """End the current frame, whose snapshots saw the static aberrations ``static_opd_m``."""
        m = len(self._frames_k)
        if m == 0:
            raise ValueError("no snapshot was added to the frame")
        self.frames.append(HeldFrame(self._star / m, self._companions / m, np.array(static_opd_m, copy=True),
                                     self._frames_k))
        self._star = self._companions = 0.0
        self._frames_k = []

    def pool_residuals(self) -> list:
        """The pool of the expected images: the same for every frame, at
        most ``pool_size`` of the held residuals, evenly spread over the half. One pool for all
        keeps E from varying between frames but through their static aberrations: a pool drawn
        anew per frame (say, the other frames') adds its own sampling noise, sigma^2 / pool_size,
        to every frame, more than a 27 s exposure's sigma^2 / 300 (20 % too much variance on
        synthetic speckles)."""
        pick = np.unique(np.linspace(0, len(self.pool) - 1, min(self.pool_size, len(self.pool))).round().astype(int))
        return [self.pool[i] for i in pick]

    def compose(self, star_image, correlation: SpeckleCorrelation, v_exp: np.ndarray, radius_lod: np.ndarray):
        """Yield each frame's image F = E + s (own - E) + companions (e-/s/px) with its
        1 / V_own at the annuli (the realisations the simulated frame holds).

        ``star_image(residual, static_opd, tilt)`` is the camera's star image
        (:meth:`e2e.science.camera.ScienceCamera.star_image`)."""
        pool = self.pool_residuals()
        for frame in self.frames:
            expected = sum(star_image(res, frame.static_opd_m, tilt) for _, res, tilt in pool) / len(pool)
            v_own = snapshot_variance(correlation.rho, frame.snapshot_frames)
            scale = scale_map(fluctuation_scale(v_exp, v_own), correlation.centres_lod, radius_lod)
            yield exposure_frame(frame.own_star, expected, frame.companions, scale), 1.0 / v_own
