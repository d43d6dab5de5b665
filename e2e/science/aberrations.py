"""Aberrations of the science path that the AO loop does not see, and where the star falls.

The non-common-path aberrations (NCPA) are a frozen power-law OPD screen; the quasi-static
aberrations are a screen of the same kind whose Fourier coefficients evolve as an
Ornstein-Uhlenbeck process over ``quasistatic_timescale_s``; both have piston, tip and tilt
removed over the pupil (``docs/SCIENCE.md``). The pointing is a fixed offset of the star plus a
Gaussian jitter drawn once per snapshot. All OPDs are in metres on the science pupil grid.
"""
from __future__ import annotations

import copy

import numpy as np
import scipy.fft as sfft

from .. import sky


def _copy_evolving(obj, memo: dict, names: tuple[str, ...]):
    """A copy of ``obj`` with the same future: a shallow copy whose attributes ``names`` (the
    state that evolves, random streams included) are deep copies through ``memo``, so a stream
    shared by several objects stays shared in the copy; the rest, never written, is shared."""
    new = copy.copy(obj)
    memo[id(obj)] = new
    for name in names:
        setattr(new, name, copy.deepcopy(getattr(obj, name), memo))
    return new


def _tip_tilt_piston_basis(mask: np.ndarray) -> np.ndarray:
    """Orthonormal (over the True pixels of ``mask``) piston, tip and tilt, shape (3, n_mask)."""
    yy, xx = np.nonzero(mask)
    q, _ = np.linalg.qr(np.stack([np.ones(xx.size), xx - xx.mean(), yy - yy.mean()], axis=1))
    return q.T


class PowerLawScreen:
    """Random OPD screens with a power-law PSD (PSD ~ f^-index) on an n x n pupil, piston and
    tip/tilt removed over the pupil, with an *expected* RMS over the pupil of ``rms_m``.

    A screen is ``Re(FFT(amp x c))`` on a 2n x 2n periodic grid cropped to n x n, where ``c`` are
    complex standard normal Fourier coefficients. The normalisation is exact (not a Monte-Carlo
    estimate): the expected variance over the pupil after removing piston/tip/tilt is computed
    from the screen's covariance, ``1/2 Re FFT(amp^2)``.

    Parameters
    ----------
    mask : ndarray of bool, (n, n)
        Pupil pixels over which the RMS is defined and piston/tip/tilt removed.
    index : float
        Power-law index of the 2-D PSD.
    rms_m : float
        Expected RMS (m).
    """

    def __init__(self, mask: np.ndarray, index: float, rms_m: float):
        self.mask = np.asarray(mask, dtype=bool)
        n = self.mask.shape[0]
        m = 2 * n
        f = np.hypot(*np.meshgrid(sfft.fftfreq(m), sfft.fftfreq(m)))
        with np.errstate(divide="ignore"):
            self.amp = np.where(f > 0, f ** (-index / 2.0), 0.0)
        self.basis = _tip_tilt_piston_basis(self.mask)
        self.shape = (m, m)
        variance = self._expected_variance()
        self.scale = rms_m / np.sqrt(variance) if variance > 0 and rms_m > 0 else 0.0

    def _expected_variance(self) -> float:
        n = self.mask.shape[0]
        cov = 0.5 * np.real(sfft.fft2(self.amp**2))  # Cov(x, y) = cov[(x - y) mod m]
        cov_f = sfft.fft2(cov)
        total = self.mask.sum() * cov[0, 0]
        removed = 0.0
        for q in self.basis:
            pad = np.zeros(self.shape)
            pad[:n, :n][self.mask] = q
            cq = np.real(sfft.ifft2(cov_f * sfft.fft2(pad)))[:n, :n][self.mask]
            removed += q @ cq
        return (total - removed) / self.mask.sum()

    def coefficients(self, rng: np.random.Generator) -> np.ndarray:
        """Complex standard normal Fourier coefficients (dimensionless, E|c|^2 = 1, (2n, 2n))."""
        return (rng.standard_normal(self.shape) + 1j * rng.standard_normal(self.shape)) / np.sqrt(2)

    def opd(self, coefficients: np.ndarray) -> np.ndarray:
        """The screen (m, (n, n)) of the given coefficients, zero outside the pupil."""
        n = self.mask.shape[0]
        raw = np.real(sfft.fft2(self.amp * coefficients))[:n, :n]
        values = raw[self.mask]
        values = values - self.basis.T @ (self.basis @ values)
        out = np.zeros((n, n))
        out[self.mask] = values * self.scale
        return out


class QuasiStaticAberrations:
    """A power-law screen whose Fourier coefficients follow an Ornstein-Uhlenbeck process:
    c(t + dt) = a c(t) + sqrt(1 - a^2) w, a = exp(-dt / tau), w white. Exact for any dt, starts in
    the stationary state, so the stationary RMS is the configured one at all times.

    Parameters
    ----------
    screen : PowerLawScreen
        Spatial statistics (PSD and RMS).
    timescale_s : float
        Correlation time tau (s).
    rng : numpy.random.Generator
        Source of the process's randomness.
    """

    def __init__(self, screen: PowerLawScreen, timescale_s: float, rng: np.random.Generator):
        self.screen = screen
        self.timescale_s = timescale_s
        self.rng = rng
        self.coefficients = screen.coefficients(rng)

    def advance(self, dt_s: float) -> None:
        """Evolve the aberrations by ``dt_s`` seconds."""
        a = np.exp(-dt_s / self.timescale_s)
        self.coefficients = a * self.coefficients + np.sqrt(1 - a * a) * self.screen.coefficients(self.rng)

    def opd(self) -> np.ndarray:
        """Current OPD (m, (n, n))."""
        return self.screen.opd(self.coefficients)

    def __deepcopy__(self, memo):
        """The same future: the coefficients and the random stream copied, the screen shared."""
        return _copy_evolving(self, memo, ("rng", "coefficients"))


class StaticAberrations:
    """The science path's own OPD: frozen NCPA plus the quasi-static screen (if any).

    Parameters
    ----------
    mask : ndarray of bool, (n, n)
        Pupil pixels of the science grid.
    science_cfg : e2e.config.science.ScienceConfig
        ``ncpa_rms_nm``, ``ncpa_power_law``, ``quasistatic_rms_nm``, ``quasistatic_power_law``,
        ``quasistatic_timescale_s``.
    rng : numpy.random.Generator
        Draws the NCPA, then the quasi-static screen and its evolution.

    Attributes
    ----------
    ncpa_opd : ndarray, (n, n)
        The NCPA (m).
    quasistatic : QuasiStaticAberrations or None
        The evolving part (None when ``quasistatic_rms_nm`` is 0).
    opd_m : ndarray, (n, n)
        Their current sum (m).
    """

    def __init__(self, mask: np.ndarray, science_cfg, rng: np.random.Generator):
        cfg = science_cfg
        self.ncpa_opd = np.zeros(mask.shape)
        if cfg.ncpa_rms_nm > 0:
            screen = PowerLawScreen(mask, cfg.ncpa_power_law, cfg.ncpa_rms_nm * 1e-9)
            self.ncpa_opd = screen.opd(screen.coefficients(rng))
        self.quasistatic = QuasiStaticAberrations(
            PowerLawScreen(mask, cfg.quasistatic_power_law, cfg.quasistatic_rms_nm * 1e-9),
            cfg.quasistatic_timescale_s, rng) if cfg.quasistatic_rms_nm > 0 else None
        self._update()

    def _update(self) -> None:
        qs = self.quasistatic.opd() if self.quasistatic is not None else 0.0
        self.opd_m = self.ncpa_opd + qs

    def advance(self, dt_s: float) -> None:
        """Evolve the quasi-static part by ``dt_s`` seconds (s)."""
        if self.quasistatic is not None:
            self.quasistatic.advance(dt_s)
            self._update()

    def __deepcopy__(self, memo):
        """The same future: the quasi-static state and the current OPD copied, the NCPA shared."""
        return _copy_evolving(self, memo, ("quasistatic", "opd_m"))


class Pointing:
    """Where the star falls on the detector: a fixed offset plus a Gaussian jitter per snapshot.

    Parameters
    ----------
    offset_rad : (float, float)
        Offset of the star from the frame centre along x and y (rad on the sky).
    jitter_rad : float
        RMS jitter per axis (rad); 0: none (and no random draw).
    rng : numpy.random.Generator
        Draws the jitter.
    """

    def __init__(self, offset_rad: tuple[float, float], jitter_rad: float, rng: np.random.Generator):
        self.offset_rad = offset_rad
        self.jitter_rad = jitter_rad
        self.rng = rng

    @classmethod
    def from_config(cls, science_cfg, rng: np.random.Generator) -> Pointing:
        """From ``pointing_offset_x_mas``, ``pointing_offset_y_mas`` and ``jitter_mas`` (mas)."""
        return cls((science_cfg.pointing_offset_x_mas * sky.MAS_RAD, science_cfg.pointing_offset_y_mas * sky.MAS_RAD),
                   science_cfg.jitter_mas * sky.MAS_RAD, rng)

    def draw(self) -> tuple[float, float]:
        """The star's tilt for one snapshot (rad on the sky, x and y)."""
        jx, jy = self.rng.normal(0.0, self.jitter_rad, 2) if self.jitter_rad > 0 else (0.0, 0.0)
        return self.offset_rad[0] + jx, self.offset_rad[1] + jy
