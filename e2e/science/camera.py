"""NIRC2's narrow camera behind the Keck II AO: one image of the AO residuals per call.

:class:`ScienceCamera` composes the science pupil (``pupil``), the photometry and the detector
(``detector``), the optics to the pixels (``propagation``, ``coronagraph``), the science path's
own aberrations and pointing (``aberrations``) and the companions on the sky; the calibration
images (PSFs, Strehl, transmission) are in ``psf``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import sky
from ..config.base import ConfigError
from ..telescope import KECK_DIAMETER_M
from . import psf
from .aberrations import Pointing, StaticAberrations, _copy_evolving
from .detector import Detector, FrameAccumulator, Photometry
from .propagation import ScienceOptics
from .pupil import SciencePupil


@dataclass(frozen=True)
class Companion:
    """A companion on the sky: separation (rad), position angle (deg, E of N), flux ratio."""

    separation_rad: float
    position_angle_deg: float
    contrast: float

    @classmethod
    def from_config(cls, companion_cfg, band: sky.Band, n_pupil: int) -> Companion:
        """From a ``[[target.companions]]`` entry (separation in mas or in lambda/D of ``band``);
        a :class:`ConfigError` beyond 90 % of the tilts an ``n_pupil``-pixel pupil represents."""
        c = companion_cfg
        if c.separation_mas is not None:
            sep = c.separation_mas * sky.MAS_RAD
        else:
            sep = c.separation_lod * band.wavelength_m / KECK_DIAMETER_M
        limit = 0.9 * n_pupil / 2 * band.wavelength_m / KECK_DIAMETER_M
        if sep > limit:
            raise ConfigError(
                f"target.companions separation = {sep / sky.MAS_RAD:.0f} mas is invalid: the "
                f"{n_pupil}-pixel science pupil represents tilts up to {limit / sky.MAS_RAD:.0f} mas; "
                "raise science.pupil_pixels or bring the companion closer."
            )
        return cls(sep, c.position_angle_deg, c.contrast)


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
    grid : hcipy.CartesianGrid
        The science pupil grid (``pupil.grid``).
    shape : (int, int)
        The sub-array (px).
    pupil, photometry, optics, aberrations, pointing
        The parts: :class:`SciencePupil`, :class:`Photometry`, :class:`ScienceOptics`,
        :class:`StaticAberrations`, :class:`Pointing`.
    """

    def __init__(self, science_cfg, target_cfg, pupil_grid, aperture, rng, lyot_stop=None):
        cfg = self.cfg = science_cfg
        self.rng = rng
        self.band = sky.BANDS[cfg.band]
        self.coronagraph = cfg.coronagraph
        self.pxscale_arcsec = cfg.pxscale_mas / 1000.0
        self.pixel_rad = cfg.pxscale_mas * sky.MAS_RAD
        self.lambda_over_d_px = self.band.wavelength_m / KECK_DIAMETER_M / self.pixel_rad
        self.pupil = SciencePupil(cfg, pupil_grid, aperture, lyot_stop)
        self.grid = self.pupil.grid
        self.photometry = Photometry.from_config(self.band, cfg, target_cfg, self.pupil)
        self.star_rate_e_per_s = self.photometry.star_rate_e_per_s
        self.background_e_per_s = self.photometry.background_e_per_s
        self.detector = Detector.from_config(cfg)
        self.optics = ScienceOptics(self.pupil, self.photometry.amplitude, self.band, cfg, self.pixel_rad)
        self.shape = self.optics.shape
        self.aberrations = StaticAberrations(self.pupil.aperture > 0.5, cfg, rng)
        self.companions = [Companion.from_config(c, self.band, self.grid.shape[0]) for c in target_cfg.companions]
        self.pointing = Pointing.from_config(cfg, rng)
        self.fwhm_px = psf.measure_fwhm_px(self)

    @classmethod
    def from_config(cls, science_cfg, target_cfg, pupil_grid, aperture, rng, lyot_stop=None):
        """Build the camera.

        Parameters
        ----------
        science_cfg : e2e.config.science.ScienceConfig
        target_cfg : e2e.config.science.TargetConfig
        pupil_grid : hcipy.CartesianGrid
            The loop's pupil grid; the residual OPDs given to :meth:`forward` live on it.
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

    @property
    def ncpa_opd(self) -> np.ndarray:
        """The frozen NCPA (m, (n, n) on :attr:`grid`)."""
        return self.aberrations.ncpa_opd

    @property
    def static_opd(self) -> np.ndarray:
        """The current NCPA + quasi-static OPD (m, (n, n) on :attr:`grid`)."""
        return self.aberrations.opd_m

    def forward(self, residual_opd_m: np.ndarray, parallactic_angle_deg: float = 0.0) -> np.ndarray:
        """Instantaneous image (e-/s/px, float64 (n, n)) of the star and its companions.

        Parameters
        ----------
        residual_opd_m : ndarray
            AO residual OPD (m) on the loop's pupil grid (``pupil_grid.size`` values), the same
            for every wavelength.
        parallactic_angle_deg : float
            Parallactic angle (deg) placing the companions (VIP's convention, ``e2e.sky``).
        """
        opd = self.pupil.resample(residual_opd_m) + self.static_opd
        px, py = self.pointing.draw()
        sources = [(px, py, 1.0)]
        for c in self.companions:
            dx, dy = sky.companion_offset(c.separation_rad, c.position_angle_deg, parallactic_angle_deg)
            sources.append((px + dx, py + dy, c.contrast))
        return self.optics.image(opd, self.optics.planes, self.coronagraph, sources)

    def forward_parts(self, residual_opd_m: np.ndarray, parallactic_angle_deg: float = 0.0):
        """The snapshot of :meth:`forward` split for :mod:`e2e.science.exposure`: the star's image,
        the companions' image (e-/s/px, float64 (n, n); 0.0 without companions) and the star's tilt
        (rad, x and y) drawn for it. Their sum is :meth:`forward`'s image."""
        opd = self.pupil.resample(residual_opd_m) + self.static_opd
        tilt = self.pointing.draw()
        star = self.optics.image(opd, self.optics.planes, self.coronagraph, [(tilt[0], tilt[1], 1.0)])
        sources = [(tilt[0] + dx, tilt[1] + dy, c.contrast) for c in self.companions
                   for dx, dy in [sky.companion_offset(c.separation_rad, c.position_angle_deg, parallactic_angle_deg)]]
        companions = self.optics.image(opd, self.optics.planes, self.coronagraph, sources) if sources else 0.0
        return star, companions, tilt

    def star_image(self, residual_opd_m: np.ndarray, static_opd_m: np.ndarray, tilt_rad) -> np.ndarray:
        """The star's image (e-/s/px) through a residual (loop grid), given static aberrations
        (science grid, m; e.g. an earlier :attr:`static_opd`) and tilt (rad): no random draw."""
        opd = self.pupil.resample(residual_opd_m) + static_opd_m
        return self.optics.image(opd, self.optics.planes, self.coronagraph, [(tilt_rad[0], tilt_rad[1], 1.0)])

    def radius_lod(self) -> np.ndarray:
        """Each pixel's distance from the star (pixel (n/2, n/2)) in lambda/D, (n, n)."""
        n = self.shape[0]
        y, x = np.indices(self.shape) - n // 2
        return np.hypot(x, y) / self.lambda_over_d_px

    def __deepcopy__(self, memo):
        """A camera with the same future (the paired protocol forks the sky): its random stream
        (jitter, quasi-statics) and quasi-static state are copied; optics, grids and detector,
        never written, are shared."""
        return _copy_evolving(self, memo, ("rng", "aberrations", "pointing"))

    def advance(self, dt_s: float) -> None:
        """Evolve the quasi-static aberrations by ``dt_s`` seconds of observing time (call it once
        per frame with the frame's duration)."""
        self.aberrations.advance(dt_s)

    def new_accumulator(self) -> FrameAccumulator:
        """An empty :class:`FrameAccumulator` for one frame of this camera."""
        return FrameAccumulator(self.detector, self.background_e_per_s)

    def to_dn_per_frame(self, image_e_per_s: np.ndarray) -> np.ndarray:
        """Convert a noiseless image (e-/s/px) to DN per frame (sum of coadds), no background."""
        return self.detector.to_dn_per_frame(image_e_per_s)

    def psf_size_px(self) -> int:
        """Default odd side (px) of the PSF cutouts: +-5 lambda/D."""
        return psf.psf_size_px(self.lambda_over_d_px)

    def offaxis_psf(self, residual_opd_m=None, size_px: int | None = None) -> np.ndarray:
        """Off-axis PSF of the star (DN per frame, odd cutout): :func:`e2e.science.psf.offaxis_psf`."""
        return psf.offaxis_psf(self, residual_opd_m, size_px)

    def perfect_psf(self, size_px: int | None = None) -> np.ndarray:
        """Diffraction-limited PSF (DN per frame, odd cutout): :func:`e2e.science.psf.perfect_psf`."""
        return psf.perfect_psf(self, size_px)

    def transmission_curve(self, n_inner: int = 60, n_outer: int = 20,
                           position_angles_deg=(0.0, 45.0, 90.0, 135.0)) -> np.ndarray:
        """Vortex transmission (px, 0 to 1) in VIP's format: :func:`e2e.science.psf.transmission_curve`."""
        return psf.transmission_curve(self, n_inner, n_outer, position_angles_deg)

    def strehl(self, image: np.ndarray, perfect: np.ndarray | None = None) -> float:
        """Strehl ratio (dimensionless) of a noiseless non-coronagraphic image of the star in DN per
        frame (no background, e.g. :meth:`offaxis_psf` or a mean snapshot through
        :meth:`to_dn_per_frame`): its peak over the peak of ``perfect`` (default
        :meth:`perfect_psf`, which has the same total flux)."""
        return psf.strehl(image, self.perfect_psf() if perfect is None else perfect)
