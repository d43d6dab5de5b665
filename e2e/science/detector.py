"""NIRC2's detector and the photometry that feeds it: photo-electron rates to DN.

The star's rate comes from its magnitude, the filter's zero point and the throughput over the
telescope's geometric area; the sky + thermal background from the sky brightness and a grey body
of the warm optics, through the Lyot stop onto one pixel (``e2e.sky``, ``docs/SOURCES.md``).
e-/s/px images are averaged over a frame's snapshots by :class:`FrameAccumulator`, scaled to the
frame's integration ``itime_s x coadds``, the background and the dark added, then photon noise
(Poisson), read noise (Gaussian, per coadd) and the gain give DN summed over the coadds, as NIRC2
writes them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Detector:
    """NIRC2's Aladdin-3 in one frame of ``coadds`` x ``itime_s`` (units in the names)."""

    itime_s: float
    coadds: int
    read_noise_e: float
    gain_e_per_dn: float
    dark_e_per_s: float

    @classmethod
    def from_config(cls, science_cfg) -> Detector:
        """From the ``[science]`` section (``itime_s``, ``coadds``, ``read_noise_e``, ...)."""
        cfg = science_cfg
        return cls(cfg.itime_s, cfg.coadds, cfg.read_noise_e, cfg.gain_e_per_dn, cfg.dark_e_per_s)

    @property
    def integration_s(self) -> float:
        """Total integration of a frame (s)."""
        return self.itime_s * self.coadds

    def to_dn_per_frame(self, rate_e_per_s: np.ndarray) -> np.ndarray:
        """Noiseless DN of a frame (sum of the coadds) for a rate in e-/s/px, no dark."""
        return rate_e_per_s * self.integration_s / self.gain_e_per_dn

    def expected_dn(self, rate_e_per_s: np.ndarray) -> np.ndarray:
        """Noiseless DN of a frame (sum of the coadds) for a rate in e-/s/px, dark included."""
        return (rate_e_per_s + self.dark_e_per_s) * self.integration_s / self.gain_e_per_dn

    def frame(self, rate_e_per_s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy DN of a frame: Poisson(electrons summed over the coadds) + read noise of every
        coadd (Gaussian, sigma = read_noise_e sqrt(coadds) in the sum), divided by the gain.

        Parameters
        ----------
        rate_e_per_s : ndarray
            Rate (e-/s/px), background included, dark not.
        rng : numpy.random.Generator
            Draws the noise.

        Returns
        -------
        ndarray
            DN, sum of the coadds, float64 of the shape of ``rate_e_per_s``.
        """
        electrons = rng.poisson(np.clip(rate_e_per_s + self.dark_e_per_s, 0, None) * self.integration_s)
        read = rng.normal(0.0, self.read_noise_e * np.sqrt(self.coadds), size=np.shape(rate_e_per_s))
        return (electrons + read) / self.gain_e_per_dn


@dataclass(frozen=True, eq=False)
class Photometry:
    """Rates of the star and the background in the science path (units in the names).

    Attributes
    ----------
    geometric_area_m2 : float
        Collecting area of the telescope pupil (m^2).
    stop_area_m2 : float
        Area of the pupil through the Lyot stop (m^2).
    star_rate_m2 : float
        Star photo-electrons per second per m^2 of pupil (e-/s/m^2), throughput included.
    star_rate_e_per_s : float
        Star photo-electrons per second over the geometric area (e-/s, before the stop).
    background_e_per_s : float
        Sky + thermal background through the Lyot stop (e-/s/px).
    amplitude : ndarray, (n, n)
        Pupil field amplitude (sqrt(e-/s/m^2)) such that sum |E|^2 dA = ``star_rate_e_per_s``.
    """

    geometric_area_m2: float
    stop_area_m2: float
    star_rate_m2: float
    star_rate_e_per_s: float
    background_e_per_s: float
    amplitude: np.ndarray

    @classmethod
    def from_config(cls, band, science_cfg, target_cfg, pupil) -> Photometry:
        """The rates of ``target_cfg.mag_science`` in ``band`` (``e2e.sky.Band``) with the
        throughput, sky, emissivity and pixel scale of ``science_cfg``, on the aperture and stop
        of ``pupil`` (:class:`e2e.science.pupil.SciencePupil`)."""
        cfg = science_cfg
        aperture, pixel_area_m2 = pupil.aperture, pupil.pixel_area_m2
        geometric_area_m2 = float(aperture.sum() * pixel_area_m2)
        star_rate_m2 = band.photon_rate_m2(target_cfg.mag_science) * cfg.throughput
        star_rate_e_per_s = star_rate_m2 * geometric_area_m2
        # field amplitude such that sum |E|^2 dA = photons over the geometric area
        power = (aperture**2).sum() * pixel_area_m2
        amplitude = aperture * np.sqrt(star_rate_e_per_s / power)
        stop_area_m2 = float((pupil.stop * aperture).sum() * pixel_area_m2)
        per_arcsec2 = band.sky_photon_rate_m2_arcsec2(cfg.sky_mag_arcsec2) + \
            band.thermal_photon_rate_m2_arcsec2(cfg.emissivity, cfg.warm_optics_temperature_k)
        background_e_per_s = per_arcsec2 * stop_area_m2 * (cfg.pxscale_mas / 1000.0)**2 * cfg.throughput
        return cls(geometric_area_m2, stop_area_m2, star_rate_m2, star_rate_e_per_s, background_e_per_s, amplitude)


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
