"""NIRC2 science path: AO residual OPD -> vortex coronagraph -> Lyot stop -> narrow camera frames.

Optics (monochromatic at the band centre, or ``n_wavelengths`` equal-photon samples across it)
    pupil field  E = A exp(2 pi i [OPD_AO + OPD_NCPA + OPD_quasistatic + tilt] / lambda)
    vortex       HCIPy's multi-scale ``VortexCoronagraph`` (charge 2), precomputed once as the
                 exact pupil-plane convolution it performs (see :class:`VortexFilter`)
    Lyot stop    ``e2e.lyot``
    detector     a matrix Fourier transform straight onto NIRC2 pixels (9.971 mas), the star on
                 pixel (n/2, n/2) as VIP expects (``vip_hci.var.frame_center``).
    Off-axis sources (companions) are tilted copies of the same field, added in intensity.

Detector
    e-/s/px images (star + companions) are averaged over a frame's snapshots by
    :class:`FrameAccumulator`, scaled to the frame's integration ``itime_s x coadds``, the sky +
    thermal background and the dark added, then photon noise (Poisson), read noise (Gaussian, per
    coadd) and the gain give DN summed over the coadds, as NIRC2 writes them.

Frame synthesis and its approximation are described in ``docs/SCIENCE.md``.
"""
from __future__ import annotations

import copy

from dataclasses import dataclass
from typing import Callable

import numpy as np
import hcipy
import scipy.fft as sfft
from scipy import ndimage

from . import lyot, sky
from .config.base import ConfigError
from .telescope import KECK_DIAMETER_M, PUPIL_SUPERSAMPLING, keck_aperture, make_pupil_grid


# =========================================================================== aberrations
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
        """Complex standard normal Fourier coefficients (E|c|^2 = 1)."""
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


# =========================================================================== optics
class VortexFilter:
    """HCIPy's ``VortexCoronagraph`` (without Lyot stop) as one FFT convolution.

    A focal-plane mask is a convolution in the pupil plane, and every level of HCIPy's
    multi-scale vortex (the q = 2 ``FourierFilter`` on a 2x zero-padded grid and the matrix
    Fourier transforms of the finer levels) depends only on the difference of pupil positions.
    Its whole action on an n x n pupil is therefore ``K * E`` for a kernel K on the (2n-1)^2
    differences, which fits without wrap-around in a 2n x 2n FFT. We read K off HCIPy by
    propagating four corner deltas, once; a snapshot then costs two 2n x 2n FFTs whatever q is,
    and equals HCIPy's result to rounding (tests/test_science_optics.py).

    Parameters
    ----------
    grid : hcipy.CartesianGrid
        Square pupil grid (n x n).
    charge : int
        Topological charge.
    q : int
        HCIPy's sampling of the finest level (pixels per lambda/D).
    """

    def __init__(self, grid: hcipy.CartesianGrid, charge: int = 2, q: int = 1024):
        self.n = grid.shape[0]
        self.reference = hcipy.VortexCoronagraph(grid, charge, q=q)
        kernel = np.zeros((2 * self.n, 2 * self.n), dtype=complex)
        last = self.n - 1
        for r0, c0 in ((0, 0), (0, last), (last, 0), (last, last)):
            delta = np.zeros(grid.size)
            delta[r0 * self.n + c0] = 1.0
            out = self.reference.forward(hcipy.Wavefront(hcipy.Field(delta, grid), 1.0))
            rows = (np.arange(self.n) - r0) % (2 * self.n)
            cols = (np.arange(self.n) - c0) % (2 * self.n)
            kernel[np.ix_(rows, cols)] = out.electric_field.shaped
        self.transfer = sfft.fft2(kernel)

    def __call__(self, field: np.ndarray) -> np.ndarray:
        """Lyot-plane field (n, n) of the pupil field ``field`` (n, n)."""
        pad = np.zeros(self.transfer.shape, dtype=complex)
        pad[: self.n, : self.n] = field
        return sfft.ifft2(self.transfer * sfft.fft2(pad))[: self.n, : self.n]


class FocalPlane:
    """Matrix Fourier transform of a (cropped) pupil field onto sky angles theta_x, theta_y.

    I(theta) = |1/lambda sum E(x) exp(-2 pi i theta.x / lambda) dA|^2 Omega_px, so that with E in
    sqrt(photons s^-1 m^-2) the image is in photons s^-1 px^-1 (Parseval: a large enough image
    sums to the pupil's power). The two matrix products, most of a snapshot's cost, run in
    complex64: the image differs from complex128 by ~5e-7 of its maximum
    (tests/test_science_optics.py checks 1e-5 against HCIPy).

    Parameters
    ----------
    x_m, y_m : ndarray
        Pupil coordinates (m) of the cropped field's columns and rows.
    wavelength_m : float
        Wavelength (m).
    theta_x_rad, theta_y_rad : ndarray
        Sky angles (rad) of the image columns and rows.
    pixel_rad : float
        Pixel side (rad), for the solid angle.
    dtype : numpy dtype
        Complex type of the transform.
    """

    def __init__(self, x_m, y_m, wavelength_m, theta_x_rad, theta_y_rad, pixel_rad, dtype=np.complex64):
        k = -2j * np.pi / wavelength_m
        self.dtype = dtype
        self.ax_t = np.ascontiguousarray(np.exp(k * np.outer(theta_x_rad, x_m)).T.astype(dtype))
        self.ay = np.exp(k * np.outer(theta_y_rad, y_m)).astype(dtype)
        dx, dy = x_m[1] - x_m[0], y_m[1] - y_m[0]
        self.norm2 = (dx * dy / wavelength_m * pixel_rad) ** 2

    def intensity(self, field: np.ndarray) -> np.ndarray:
        """Image (photons/s/px, float64 (len(theta_y), len(theta_x))) of the cropped pupil field."""
        e = self.ay @ field.astype(self.dtype, copy=False) @ self.ax_t
        return (e.real.astype(float) ** 2 + e.imag.astype(float) ** 2) * self.norm2


def detector_angles_rad(n: int, pixel_rad: float, offset_rad: float = 0.0) -> np.ndarray:
    """Angles of n detector pixels (rad): pixel n//2 on ``offset_rad`` (VIP's frame centre)."""
    return (np.arange(n) - n // 2) * pixel_rad + offset_rad


def _bounding_slices(mask: np.ndarray) -> tuple[slice, slice]:
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


# =========================================================================== detector
@dataclass(frozen=True)
class Detector:
    """NIRC2's Aladdin-3 in one frame of ``coadds`` x ``itime_s`` (units in the names)."""

    itime_s: float
    coadds: int
    read_noise_e: float
    gain_e_per_dn: float
    dark_e_per_s: float

    @property
    def integration_s(self) -> float:
        """Total integration of a frame (s)."""
        return self.itime_s * self.coadds

    def expected_dn(self, rate_e_per_s: np.ndarray) -> np.ndarray:
        """Noiseless DN of a frame (sum of the coadds) for a rate in e-/s/px, dark included."""
        return (rate_e_per_s + self.dark_e_per_s) * self.integration_s / self.gain_e_per_dn

    def frame(self, rate_e_per_s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy DN of a frame: Poisson(electrons summed over the coadds) + read noise of every
        coadd (Gaussian, sigma = read_noise_e sqrt(coadds) in the sum), divided by the gain."""
        electrons = rng.poisson(np.clip(rate_e_per_s + self.dark_e_per_s, 0, None) * self.integration_s)
        read = rng.normal(0.0, self.read_noise_e * np.sqrt(self.coadds), size=np.shape(rate_e_per_s))
        return (electrons + read) / self.gain_e_per_dn


class FrameAccumulator:
    """Averages snapshots (e-/s/px) over a frame's simulated AO segment, then makes the frame.

    The mean image is taken as the rate over the whole integration ``itime_s x coadds`` (the
    approximation of ``docs/SCIENCE.md`` when the segment is shorter).

    Parameters
    ----------
    detector : Detector
        Exposure and noise.
    background_e_per_s : float or ndarray
        Sky + thermal background (e-/s/px).
    """

    def __init__(self, detector: Detector, background_e_per_s):
        self.detector = detector
        self.background_e_per_s = background_e_per_s
        self._sum = None
        self.n_snapshots = 0

    def add(self, image_e_per_s: np.ndarray) -> None:
        """Add one snapshot (e-/s/px)."""
        if self._sum is None:
            self._sum = np.zeros_like(image_e_per_s, dtype=float)
        self._sum += image_e_per_s
        self.n_snapshots += 1

    def mean_rate(self) -> np.ndarray:
        """Mean of the snapshots (e-/s/px, star and companions, no background)."""
        if self.n_snapshots == 0:
            raise ValueError("no snapshot was added to the frame")
        return self._sum / self.n_snapshots

    def expected_dn(self) -> np.ndarray:
        """Noiseless frame (DN, sum of the coadds), background and dark included."""
        return self.detector.expected_dn(self.mean_rate() + self.background_e_per_s)

    def frame(self, rng: np.random.Generator) -> np.ndarray:
        """The noisy frame (DN, sum of the coadds, float64 (ny, nx))."""
        return self.detector.frame(self.mean_rate() + self.background_e_per_s, rng)


def segment_schedule(ao_seconds_per_frame: float, snapshot_every: int, frame_rate_hz: float,
                     segments: int = 1) -> tuple[int, int, int]:
    """How the AO of one NIRC2 frame is simulated.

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
    the simulated AO segment is shorter."""
    return frame_start_s + (np.arange(n_snapshots) + 0.5) * integration_s / n_snapshots


# =========================================================================== the camera
def band_wavelengths(band: sky.Band, n_wavelengths: int) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths (m) and photon weights (sum 1): the centre, or the centres of
    ``n_wavelengths`` equal slices of the filter width (flat photon spectrum)."""
    if n_wavelengths == 1:
        return np.array([band.wavelength_m]), np.array([1.0])
    frac = (np.arange(n_wavelengths) + 0.5) / n_wavelengths - 0.5
    return band.wavelength_m + band.width_m * frac, np.full(n_wavelengths, 1.0 / n_wavelengths)


class _Resampler:
    """Bilinear resampling of an OPD from the loop's pupil grid to the science grid."""

    def __init__(self, src: hcipy.CartesianGrid, dst: hcipy.CartesianGrid):
        self.same = tuple(src.shape) == tuple(dst.shape) and np.allclose(src.x, dst.x) and np.allclose(src.y, dst.y)
        self.src_shape = tuple(src.shape)
        if not self.same:
            xs, ys = src.separated_coords
            xd, yd = dst.separated_coords
            cols = (xd - xs[0]) / (xs[1] - xs[0])
            rows = (yd - ys[0]) / (ys[1] - ys[0])
            rr, cc = np.meshgrid(rows, cols, indexing="ij")
            self.coords = np.stack([rr.ravel(), cc.ravel()])
            self.dst_shape = tuple(dst.shape)

    def __call__(self, values: np.ndarray) -> np.ndarray:
        field = np.asarray(values, dtype=float).reshape(self.src_shape)
        if self.same:
            return field
        out = ndimage.map_coordinates(field, self.coords, order=1, mode="nearest")
        return out.reshape(self.dst_shape)


@dataclass(frozen=True)
class Companion:
    """A companion on the sky: separation (rad), position angle (deg, E of N), flux ratio."""

    separation_rad: float
    position_angle_deg: float
    contrast: float


class ScienceCamera:
    """NIRC2 behind the Keck II AO: coronagraphic (or not) images of the AO residuals.

    Build it with :meth:`from_config`. Images are float64 (n, n), n = ``subarray_px``, in
    photo-electrons per second per pixel, the star at pixel (n/2, n/2) (VIP's frame centre).

    Attributes
    ----------
    band : sky.Band
        The filter.
    pxscale_arcsec : float
        Pixel scale (arcsec/px).
    lambda_over_d_px : float
        lambda / D at the band centre (px, D = 10.95 m).
    fwhm_px : float
        FWHM of the diffraction-limited PSF through the Lyot stop (px), measured.
    star_rate_e_per_s : float
        Star photo-electrons per second collected by the full Keck pupil (before the stop).
    background_e_per_s : float
        Sky + thermal background (e-/s/px) through the Lyot stop.
    detector : Detector
        Exposure and noise model.
    """

    def __init__(self, science_cfg, target_cfg, pupil_grid, aperture, rng, lyot_stop=None):
        self.cfg = science_cfg
        self.rng = rng
        self.band = sky.BANDS[science_cfg.band]
        self.coronagraph = science_cfg.coronagraph
        self._setup_grids(pupil_grid, aperture, lyot_stop)
        self._setup_photometry(target_cfg)
        self._check_sampling()
        self.wavelengths_m, self.weights = band_wavelengths(self.band, science_cfg.n_wavelengths)
        self.vortex = VortexFilter(self.grid, science_cfg.vortex_charge, science_cfg.vortex_q) \
            if self.coronagraph else None
        n = science_cfg.subarray_px
        self.shape = (n, n)
        theta = detector_angles_rad(n, self.pixel_rad)
        self._planes = [self._focal_plane(lam, theta, theta) for lam in self.wavelengths_m]
        self._setup_aberrations(science_cfg, rng)
        self.companions = [self._companion(c) for c in target_cfg.companions]
        self.jitter_rad = science_cfg.jitter_mas * sky.MAS_RAD
        self.offset_rad = (science_cfg.pointing_offset_x_mas * sky.MAS_RAD,
                           science_cfg.pointing_offset_y_mas * sky.MAS_RAD)
        self.fwhm_px = self._measure_fwhm_px()

    @classmethod
    def from_config(cls, science_cfg, target_cfg, pupil_grid, aperture, rng, lyot_stop=None):
        """Build the camera.

        Parameters
        ----------
        science_cfg : e2e.config.science.ScienceConfig
        target_cfg : e2e.config.science.TargetConfig
        pupil_grid : hcipy.CartesianGrid
            The loop's pupil grid; the residual OPDs given to :meth:`snapshot` live on it.
        aperture : hcipy.Field, callable or None
            Telescope pupil transmission on ``pupil_grid`` (resampled bilinearly if the science
            grid differs), or a field generator (evaluated supersampled on the science grid);
            None: the Keck aperture.
        rng : numpy.random.Generator
            Draws the NCPA, the quasi-static evolution and the jitter.
        lyot_stop : hcipy.Field, callable or None
            Overrides the config's stop (tests use an ideal circular one).
        """
        return cls(science_cfg, target_cfg, pupil_grid, aperture, rng, lyot_stop)

    # ------------------------------------------------------------------ construction helpers
    def _setup_grids(self, pupil_grid, aperture, stop) -> None:
        n = self.cfg.pupil_pixels or pupil_grid.shape[0]
        extent = pupil_grid.shape[0] * pupil_grid.delta[0]
        self.grid = pupil_grid if n == pupil_grid.shape[0] else make_pupil_grid(n, extent)
        self.resample = _Resampler(pupil_grid, self.grid)
        self.aperture = self._on_grid(aperture, pupil_grid, keck_aperture)
        if stop is None:
            name = self.cfg.lyot_stop
            self.lyot_stop_name = lyot.default_stop_name(self.cfg.band, self.coronagraph) if name == "auto" else name
            self.stop = np.asarray(lyot.lyot_stop(self.lyot_stop_name, self.grid)).reshape(self.grid.shape)
        else:
            self.lyot_stop_name = "custom"
            self.stop = self._on_grid(stop, pupil_grid, None)
        self.rows, self.cols = _bounding_slices(self.stop > 0)
        self.stop_crop = self.stop[self.rows, self.cols]
        xs, ys = self.grid.separated_coords
        self.x_crop, self.y_crop = xs[self.cols], ys[self.rows]
        self.xx, self.yy = np.meshgrid(xs, ys)
        self.pixel_area_m2 = self.grid.delta[0] * self.grid.delta[1]

    def _on_grid(self, thing, src_grid, default: Callable | None) -> np.ndarray:
        if thing is None:
            return np.asarray(default(self.grid)).reshape(self.grid.shape)
        if callable(thing) and not isinstance(thing, np.ndarray):
            return np.asarray(hcipy.evaluate_supersampled(thing, self.grid, PUPIL_SUPERSAMPLING)).reshape(self.grid.shape)
        return np.clip(self.resample(np.asarray(thing)), 0, 1)

    def _setup_photometry(self, target_cfg) -> None:
        cfg = self.cfg
        self.geometric_area_m2 = float(self.aperture.sum() * self.pixel_area_m2)
        self.star_rate_m2 = self.band.photon_rate_m2(target_cfg.mag_science) * cfg.throughput
        self.star_rate_e_per_s = self.star_rate_m2 * self.geometric_area_m2
        # field amplitude such that sum |E|^2 dA = photons over the geometric area
        power = (self.aperture**2).sum() * self.pixel_area_m2
        self.amplitude = self.aperture * np.sqrt(self.star_rate_e_per_s / power)
        self.pxscale_arcsec = cfg.pxscale_mas / 1000.0
        self.pixel_rad = cfg.pxscale_mas * sky.MAS_RAD
        self.lambda_over_d_px = self.band.wavelength_m / KECK_DIAMETER_M / self.pixel_rad
        self.stop_area_m2 = float((self.stop * self.aperture).sum() * self.pixel_area_m2)
        per_arcsec2 = self.band.sky_photon_rate_m2_arcsec2(cfg.sky_mag_arcsec2) + \
            self.band.thermal_photon_rate_m2_arcsec2(cfg.emissivity, cfg.warm_optics_temperature_k)
        self.background_e_per_s = per_arcsec2 * self.stop_area_m2 * self.pxscale_arcsec**2 * cfg.throughput
        self.detector = Detector(cfg.itime_s, cfg.coadds, cfg.read_noise_e, cfg.gain_e_per_dn, cfg.dark_e_per_s)

    def _check_sampling(self) -> None:
        """The pupil sampling sets a field of view of +-(n_pupil / 2) lambda/D free of aliasing
        (a replica of the PSF sits n_pupil lambda/D away); the sub-array must fit in it."""
        n_pupil = self.grid.shape[0]
        lod_min = (self.band.wavelength_m - (self.band.width_m / 2 if self.cfg.n_wavelengths > 1 else 0)) \
            / KECK_DIAMETER_M / self.pixel_rad
        half = self.cfg.subarray_px / 2
        if half > n_pupil / 2 * lod_min:
            need = int(np.ceil(2 * half / lod_min))
            raise ConfigError(
                f"science.subarray_px = {self.cfg.subarray_px} is invalid: the {n_pupil}-pixel science "
                f"pupil only samples +-{n_pupil / 2 * lod_min:.0f} px in {self.band.name}; set "
                f"science.pupil_pixels >= {need} or a smaller sub-array."
            )

    def _focal_plane(self, wavelength_m, theta_x, theta_y) -> FocalPlane:
        return FocalPlane(self.x_crop, self.y_crop, wavelength_m, theta_x, theta_y, self.pixel_rad)

    def _setup_aberrations(self, cfg, rng) -> None:
        mask = self.aperture > 0.5
        self.ncpa_opd = np.zeros(self.grid.shape)
        if cfg.ncpa_rms_nm > 0:
            screen = PowerLawScreen(mask, cfg.ncpa_power_law, cfg.ncpa_rms_nm * 1e-9)
            self.ncpa_opd = screen.opd(screen.coefficients(rng))
        self.quasistatic = QuasiStaticAberrations(
            PowerLawScreen(mask, cfg.quasistatic_power_law, cfg.quasistatic_rms_nm * 1e-9),
            cfg.quasistatic_timescale_s, rng) if cfg.quasistatic_rms_nm > 0 else None
        self._update_static()

    def _update_static(self) -> None:
        qs = self.quasistatic.opd() if self.quasistatic is not None else 0.0
        self.static_opd = self.ncpa_opd + qs

    def _companion(self, c) -> Companion:
        if c.separation_mas is not None:
            sep = c.separation_mas * sky.MAS_RAD
        else:
            sep = c.separation_lod * self.band.wavelength_m / KECK_DIAMETER_M
        limit = 0.9 * self.grid.shape[0] / 2 * self.band.wavelength_m / KECK_DIAMETER_M
        if sep > limit:
            raise ConfigError(
                f"target.companions separation = {sep / sky.MAS_RAD:.0f} mas is invalid: the "
                f"{self.grid.shape[0]}-pixel science pupil represents tilts up to {limit / sky.MAS_RAD:.0f} mas; "
                "raise science.pupil_pixels or bring the companion closer."
            )
        return Companion(sep, c.position_angle_deg, c.contrast)

    def _measure_fwhm_px(self) -> float:
        """FWHM (px) of the diffraction-limited PSF through the stop, from fine cuts along x, y."""
        lod = self.band.wavelength_m / KECK_DIAMETER_M
        cut = np.linspace(0, 1.2 * lod, 481)
        zero = np.zeros(1)
        widths = []
        for tx, ty in ((cut, zero), (zero, cut)):
            img = sum(w * self._focal_plane(lam, tx, ty).intensity(self._crop(self.amplitude))
                      for lam, w in zip(self.wavelengths_m, self.weights)).ravel()
            half = img[0] / 2
            i = np.nonzero(img < half)[0][0]
            r = np.interp(half, [img[i], img[i - 1]], [cut[i], cut[i - 1]])
            widths.append(2 * r / self.pixel_rad)
        return float(np.mean(widths))

    # ------------------------------------------------------------------ propagation
    def _crop(self, field: np.ndarray) -> np.ndarray:
        return field[self.rows, self.cols] * self.stop_crop

    def _lyot_field(self, pupil_field: np.ndarray, coronagraph: bool) -> np.ndarray:
        """Cropped field after the (optional) vortex and the Lyot stop."""
        if coronagraph:
            return self._crop(self.vortex(pupil_field))
        return self._crop(pupil_field)

    def _tilt_opd(self, ax_rad: float, ay_rad: float) -> np.ndarray:
        return ax_rad * self.xx + ay_rad * self.yy

    def _image(self, opd_m, planes, coronagraph, sources) -> np.ndarray:
        """Sum over wavelengths and sources [(tilt_x_rad, tilt_y_rad, flux ratio)] (e-/s/px)."""
        out = 0.0
        for lam, w, plane in zip(self.wavelengths_m, self.weights, planes):
            k = 2 * np.pi / lam
            base = self.amplitude * np.exp(1j * k * opd_m)
            for tx, ty, ratio in sources:
                field = base if tx == 0 and ty == 0 else base * np.exp(1j * k * self._tilt_opd(tx, ty))
                out = out + (w * ratio) * plane.intensity(self._lyot_field(field, coronagraph))
        return out

    def _pointing(self) -> tuple[float, float]:
        jx, jy = self.rng.normal(0.0, self.jitter_rad, 2) if self.jitter_rad > 0 else (0.0, 0.0)
        return self.offset_rad[0] + jx, self.offset_rad[1] + jy

    # ------------------------------------------------------------------ public API
    def snapshot(self, residual_opd_m: np.ndarray, parallactic_angle_deg: float = 0.0) -> np.ndarray:
        """Instantaneous image (e-/s/px, float64 (n, n)) of the star and its companions.

        Parameters
        ----------
        residual_opd_m : ndarray
            AO residual OPD (m) on the loop's pupil grid (``pupil_grid.size`` values), the same
            for every wavelength.
        parallactic_angle_deg : float
            Parallactic angle (deg) placing the companions (VIP's convention, ``e2e.sky``).
        """
        opd = self.resample(residual_opd_m) + self.static_opd
        px, py = self._pointing()
        sources = [(px, py, 1.0)]
        for c in self.companions:
            dx, dy = sky.companion_offset(c.separation_rad, c.position_angle_deg, parallactic_angle_deg)
            sources.append((px + dx, py + dy, c.contrast))
        return self._image(opd, self._planes, self.coronagraph, sources)

    def __deepcopy__(self, memo):
        """A camera with the same future (the paired protocol forks the sky): its random stream
        (jitter, quasi-statics) and quasi-static state are copied; optics, grids and detector,
        never written, are shared."""
        new = copy.copy(self)
        memo[id(self)] = new
        new.rng = copy.deepcopy(self.rng, memo)
        if self.quasistatic is not None:
            new.quasistatic = copy.copy(self.quasistatic)
            new.quasistatic.rng = new.rng if self.quasistatic.rng is self.rng else copy.deepcopy(self.quasistatic.rng, memo)
            new.quasistatic.coefficients = np.array(self.quasistatic.coefficients)
        new.static_opd = np.array(self.static_opd)
        return new

    def advance(self, dt_s: float) -> None:
        """Evolve the quasi-static aberrations by ``dt_s`` seconds of observing time (call it once
        per frame with the frame's duration)."""
        if self.quasistatic is not None:
            self.quasistatic.advance(dt_s)
            self._update_static()

    def new_accumulator(self) -> FrameAccumulator:
        """An empty :class:`FrameAccumulator` for one frame of this camera."""
        return FrameAccumulator(self.detector, self.background_e_per_s)

    def to_dn_per_frame(self, image_e_per_s: np.ndarray) -> np.ndarray:
        """Convert a noiseless image (e-/s/px) to DN per frame (sum of coadds), no background."""
        return image_e_per_s * self.detector.integration_s / self.detector.gain_e_per_dn

    def psf_size_px(self) -> int:
        """Default odd side of the PSF cutouts: +-5 lambda/D."""
        return 2 * int(np.ceil(5 * self.lambda_over_d_px)) + 1

    def _cutout(self, opds, size_px, aberrated: bool, offset_rad=(0.0, 0.0), coronagraph=False) -> np.ndarray:
        size = size_px or self.psf_size_px()
        if size % 2 == 0:
            raise ValueError(f"PSF cutout size must be odd, got {size}")
        tx = detector_angles_rad(size, self.pixel_rad, offset_rad[0])
        ty = detector_angles_rad(size, self.pixel_rad, offset_rad[1])
        planes = [self._focal_plane(lam, tx, ty) for lam in self.wavelengths_m]
        static = self.static_opd if aberrated else 0.0
        if opds is None:
            opds = [np.zeros(self.grid.shape)]
        else:
            opds = [self.resample(o) for o in np.atleast_2d(np.asarray(opds, dtype=float))]
        src = [(offset_rad[0], offset_rad[1], 1.0)]
        return sum(self._image(o + static, planes, coronagraph, src) for o in opds) / len(opds)

    def offaxis_psf(self, residual_opd_m=None, size_px: int | None = None) -> np.ndarray:
        """Off-axis (non-coronagraphic) PSF of the star through the same Lyot stop, in DN per frame
        (noiseless, no background), centred on the middle pixel of an odd ``size_px`` cutout.

        Parameters
        ----------
        residual_opd_m : ndarray or None
            AO residual OPD(s) (m) on the loop's grid, ``(pupil_grid.size,)`` or
            ``(n, pupil_grid.size)``, averaged over (e.g. a few snapshots of the loop); None:
            only the static (NCPA + quasi-static) aberrations.
        size_px : int or None
            Odd side (px); None: :meth:`psf_size_px`.
        """
        return self.to_dn_per_frame(self._cutout(residual_opd_m, size_px, aberrated=True))

    def perfect_psf(self, size_px: int | None = None) -> np.ndarray:
        """Diffraction-limited PSF (no aberration at all), same pupil, stop, pixels and units as
        :meth:`offaxis_psf` (DN per frame): Strehl = peak(image) / peak(perfect_psf)."""
        return self.to_dn_per_frame(self._cutout(None, size_px, aberrated=False))

    def transmission_curve(self, n_inner: int = 60, n_outer: int = 20,
                           position_angles_deg=(0.0, 45.0, 90.0, 135.0)) -> np.ndarray:
        """Off-axis transmission of the vortex against separation, VIP's ``transmission`` format.

        VIP 2.1.1's ``contrast_curve`` takes a (2, n) array: row 0 the separation in pixels,
        row 1 the transmission between 0 and 1 (``vip_hci/metrics/contrcurve.py``). It
        interpolates it linearly and, if row 0 does not start at 0 or stops short of the
        half-diagonal of the frame, pads it with (0, 0) and (diagonal, 1) itself; we give it from
        0 to the sub-array's half-diagonal.

        The transmission at separation r is the flux of an off-axis source in a 1-FWHM-diameter
        aperture centred on it, with the vortex, over the same without (both through the Lyot
        stop, no aberration), averaged over ``position_angles_deg``. Beyond 90 % of the pupil
        sampling's alias-free radius the last value is repeated (the vortex is transparent there).
        """
        if not self.coronagraph:
            raise ValueError("transmission_curve needs the coronagraph (science.coronagraph = true)")
        lod = self.lambda_over_d_px
        r_max = np.ceil(np.sqrt(2) * self.shape[0] / 2)
        r_alias = 0.9 * self.grid.shape[0] / 2 * lod
        r_end = min(r_max, r_alias)
        r_mid = min(10 * lod, r_end)
        inner = np.linspace(0, r_mid, n_inner, endpoint=False)
        outer = np.linspace(r_mid, r_end, n_outer) if r_end > r_mid else np.array([r_mid])
        seps = np.concatenate([inner, outer])
        size = 2 * int(np.ceil(self.fwhm_px)) + 1
        yy, xx = np.mgrid[:size, :size] - size // 2
        aperture = np.hypot(xx, yy) <= self.fwhm_px / 2
        reference = self._cutout(None, size, aberrated=False)[aperture].sum()
        trans = []
        for r in seps:
            values = []
            for pa in position_angles_deg:
                off = (r * self.pixel_rad * np.cos(np.radians(pa)), r * self.pixel_rad * np.sin(np.radians(pa)))
                values.append(self._cutout(None, size, False, off, coronagraph=True)[aperture].sum())
            trans.append(np.mean(values) / reference)
        if r_max > seps[-1]:
            seps = np.append(seps, r_max)
            trans.append(trans[-1])
        return np.vstack([seps, np.clip(trans, 0, None)])

    def strehl(self, image: np.ndarray, perfect: np.ndarray | None = None) -> float:
        """Strehl ratio of a noiseless non-coronagraphic image of the star in DN per frame (no
        background, e.g. :meth:`offaxis_psf` or a mean snapshot through :meth:`to_dn_per_frame`):
        its peak over the peak of :meth:`perfect_psf`, which has the same total flux."""
        perfect = self.perfect_psf() if perfect is None else perfect
        return float(image.max() / perfect.max())


# =========================================================================== reference
class HcipyReference:
    """The straightforward HCIPy pipeline, kept as the reference of :class:`ScienceCamera`:
    ``hcipy.VortexCoronagraph`` (default q = 1024, Lyot stop inside) and a
    ``hcipy.FraunhoferPropagator`` onto the camera's detector pixels, monochromatic, at the
    band centre. Images in the camera's units (e-/s/px)."""

    def __init__(self, camera: ScienceCamera, q: int = 1024):
        self.camera = camera
        grid = camera.grid
        stop = hcipy.Field(camera.stop.ravel(), grid)
        self.coronagraph = hcipy.VortexCoronagraph(grid, camera.cfg.vortex_charge, lyot_stop=stop, q=q) \
            if camera.coronagraph else hcipy.Apodizer(stop)
        n = camera.shape[0]
        theta = detector_angles_rad(n, camera.pixel_rad)
        focal_grid = hcipy.CartesianGrid(hcipy.SeparatedCoords((theta, theta)))
        self.wavelength_m = camera.band.wavelength_m
        self.propagator = hcipy.FraunhoferPropagator(grid, focal_grid, focal_length=1.0)
        self.amplitude = hcipy.Field(camera.amplitude.ravel(), grid)

    def snapshot(self, residual_opd_m: np.ndarray) -> np.ndarray:
        """Coronagraphic image (e-/s/px, (n, n)) of the star alone (static aberrations included)."""
        opd = self.camera.resample(residual_opd_m) + self.camera.static_opd
        phase = hcipy.Field((2 * np.pi / self.wavelength_m * opd).ravel(), self.camera.grid)
        wf = hcipy.Wavefront(self.amplitude * np.exp(1j * phase), self.wavelength_m)
        img = self.propagator(self.coronagraph(wf)).power  # photons/s per unit solid angle x dOmega
        return np.asarray(img).reshape(self.camera.shape)
