"""Propagation from the science pupil to NIRC2's pixels: pupil field -> vortex -> Lyot stop ->
a matrix Fourier transform straight onto the detector.

The pupil field is E = A exp(2 pi i OPD / lambda), monochromatic at the band centre or at
``n_wavelengths`` equal-photon samples across the filter; off-axis sources (companions, the
jittered star) are tilted copies of the same field, added in intensity. The detector pixels are
9.971 mas, the star on pixel (n/2, n/2) as VIP expects (``vip_hci.var.frame_center``).
"""
from __future__ import annotations

import numpy as np

from .. import sky
from ..config.base import ConfigError
from ..telescope import KECK_DIAMETER_M
from .coronagraph import VortexFilter


def band_wavelengths(band: sky.Band, n_wavelengths: int) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths (m) and photon weights (sum 1): the centre, or the centres of
    ``n_wavelengths`` equal slices of the filter width (flat photon spectrum)."""
    if n_wavelengths == 1:
        return np.array([band.wavelength_m]), np.array([1.0])
    frac = (np.arange(n_wavelengths) + 0.5) / n_wavelengths - 0.5
    return band.wavelength_m + band.width_m * frac, np.full(n_wavelengths, 1.0 / n_wavelengths)


def detector_angles_rad(n: int, pixel_rad: float, offset_rad: float = 0.0) -> np.ndarray:
    """Angles of n detector pixels (rad): pixel n//2 on ``offset_rad`` (VIP's frame centre)."""
    return (np.arange(n) - n // 2) * pixel_rad + offset_rad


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

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Image of the cropped pupil field.

        Parameters
        ----------
        field : ndarray, complex (len(y_m), len(x_m))
            Cropped pupil field (sqrt(photons s^-1 m^-2)).

        Returns
        -------
        ndarray, float64 (len(theta_y), len(theta_x))
            Intensity (photons/s/px).
        """
        e = self.ay @ field.astype(self.dtype, copy=False) @ self.ax_t
        return (e.real.astype(float) ** 2 + e.imag.astype(float) ** 2) * self.norm2


def check_sampling(n_pupil: int, band: sky.Band, science_cfg, pixel_rad: float) -> None:
    """Raise :class:`ConfigError` unless the sub-array fits the field free of aliasing.

    The pupil sampling sets a field of view of +-(n_pupil / 2) lambda/D free of aliasing (a
    replica of the PSF sits n_pupil lambda/D away), at the shortest wavelength simulated; the
    sub-array (``science_cfg.subarray_px`` pixels of ``pixel_rad`` rad) must fit in it.
    """
    cfg = science_cfg
    lod_min = (band.wavelength_m - (band.width_m / 2 if cfg.n_wavelengths > 1 else 0)) / KECK_DIAMETER_M / pixel_rad
    half = cfg.subarray_px / 2
    if half > n_pupil / 2 * lod_min:
        need = int(np.ceil(2 * half / lod_min))
        raise ConfigError(
            f"science.subarray_px = {cfg.subarray_px} is invalid: the {n_pupil}-pixel science "
            f"pupil only samples +-{n_pupil / 2 * lod_min:.0f} px in {band.name}; set "
            f"science.pupil_pixels >= {need} or a smaller sub-array."
        )


class ScienceOptics:
    """The optics from the science pupil to the detector, at each simulated wavelength.

    Parameters
    ----------
    pupil : e2e.science.pupil.SciencePupil
        Grid, aperture and Lyot stop.
    amplitude : ndarray, (n, n)
        Pupil field amplitude (sqrt(e-/s/m^2)), e.g. :attr:`Photometry.amplitude`.
    band : e2e.sky.Band
        The filter.
    science_cfg : e2e.config.science.ScienceConfig
        ``n_wavelengths``, ``subarray_px``, ``coronagraph``, ``vortex_charge``, ``vortex_q``.
    pixel_rad : float
        Detector pixel (rad).

    Attributes
    ----------
    wavelengths_m, weights : ndarray
        Simulated wavelengths (m) and their photon weights (sum 1).
    vortex : VortexFilter or None
        The focal-plane mask (None without coronagraph).
    shape : (int, int)
        The sub-array (px).
    planes : list of FocalPlane
        One per wavelength, onto the whole sub-array.
    """

    def __init__(self, pupil, amplitude: np.ndarray, band: sky.Band, science_cfg, pixel_rad: float):
        cfg = science_cfg
        check_sampling(pupil.grid.shape[0], band, cfg, pixel_rad)
        self.pupil, self.amplitude, self.pixel_rad = pupil, amplitude, pixel_rad
        self.wavelengths_m, self.weights = band_wavelengths(band, cfg.n_wavelengths)
        self.vortex = VortexFilter(pupil.grid, cfg.vortex_charge, cfg.vortex_q) if cfg.coronagraph else None
        n = cfg.subarray_px
        self.shape = (n, n)
        theta = detector_angles_rad(n, pixel_rad)
        self.planes = self.focal_planes(theta, theta)

    def focal_planes(self, theta_x_rad: np.ndarray, theta_y_rad: np.ndarray) -> list[FocalPlane]:
        """One :class:`FocalPlane` per wavelength onto the sky angles (rad) of columns and rows."""
        p = self.pupil
        return [FocalPlane(p.x_crop, p.y_crop, lam, theta_x_rad, theta_y_rad, self.pixel_rad)
                for lam in self.wavelengths_m]

    def lyot_field(self, pupil_field: np.ndarray, coronagraph: bool) -> np.ndarray:
        """Cropped field after the (optional) vortex and the Lyot stop (same unit as the input)."""
        if coronagraph:
            return self.pupil.crop(self.vortex.forward(pupil_field))
        return self.pupil.crop(pupil_field)

    def image(self, opd_m: np.ndarray, planes: list[FocalPlane], coronagraph: bool, sources) -> np.ndarray:
        """Image summed over wavelengths and sources.

        Parameters
        ----------
        opd_m : ndarray, (n, n)
            OPD on the science grid (m), the same at every wavelength.
        planes : list of FocalPlane
            One per wavelength (:meth:`focal_planes`, or :attr:`planes`).
        coronagraph : bool
            Through the vortex (True) or only the Lyot stop.
        sources : iterable of (float, float, float)
            (tilt_x_rad, tilt_y_rad, flux ratio) of each source, the star's flux being 1.

        Returns
        -------
        ndarray, float64
            Intensity (e-/s/px) on the planes' pixels.
        """
        out = 0.0
        for lam, w, plane in zip(self.wavelengths_m, self.weights, planes):
            k = 2 * np.pi / lam
            base = self.amplitude * np.exp(1j * k * opd_m)
            for tx, ty, ratio in sources:
                field = base if tx == 0 and ty == 0 else base * np.exp(1j * k * self.pupil.tilt_opd(tx, ty))
                out = out + (w * ratio) * plane.forward(self.lyot_field(field, coronagraph))
        return out
