"""The sky as NIRC2 sees it from Keck II: field rotation, photometry, companions.

Field rotation
    NIRC2 observes in pupil-tracking (vertical-angle) mode: the pupil and its speckles are fixed
    on the detector while the sky turns with the parallactic angle. Angles follow VIP's
    convention (``docs/FORMATS.md``): a companion at angle ``theta`` (deg, counter-clockwise from
    +x in a north-up, east-left image) sits in frame i at ``theta - parang[i]``, and
    ``vip_hci.preproc.cube_derotate(cube, parang)`` puts it back at ``theta``.

Photometry (Vega magnitudes, MKO system)
    Zero points are the flux densities of Vega in the MKO-NIR filters of Tokunaga & Vacca (2005,
    PASP 117, 421, Table 1; also the Gemini/IRTF "vegafluxes" tables): L' 5.31e-11 and
    K 4.00e-10 W m^-2 um^-1. Br gamma (2.166 um) has no MKO value: we scale K's by the
    Rayleigh-Jeans law, F_lambda ~ lambda^-4, i.e. 4.00e-10 x (2.198 / 2.166)^4 = 4.24e-10.
    A band's photon rate is F_lambda x width / (h c / lambda_centre) (a flat spectrum across the
    filter: good to a few per cent for these widths).

Background (per pixel, before the instrument throughput)
    sky: the band's sky surface brightness in mag/arcsec^2 (L' 2.91, NIRC2 filter page, SOURCES.md;
    K 13.5, a typical Maunakea K sky, second-hand), converted with the same zero point;
    thermal: the warm telescope + AO optics as a grey body, ``emissivity`` x B_lambda(T_warm)
    (SOURCES.md: ~30 %, second-hand), at ``warm_optics_temperature_k``. Both fill the
    étendue A_stop x Omega_pixel, where A_stop is the Lyot stop's area on the primary: the stop is
    what cuts the thermal background of the pupil's edges. The 2.91 mag/arcsec^2 was measured
    through the telescope and may already contain part of its emission, so the default total may be
    on the high side by up to the thermal term (~25 % in L'); set ``emissivity = 0`` to use the
    measured sky alone.
"""
from __future__ import annotations

import datetime
from dataclasses import dataclass

import numpy as np

KECK_LATITUDE_DEG = 19.826561  # Keck II (SOURCES.md)
KECK_LONGITUDE_DEG = -155.474234  # Keck II (SOURCES.md)
SIDEREAL_PER_SOLAR = 1.002737909350795  # sidereal seconds per SI (UT1) second (IERS)

H_PLANCK = 6.62607015e-34  # J s
C_LIGHT = 2.99792458e8  # m / s
K_BOLTZMANN = 1.380649e-23  # J / K
ARCSEC_RAD = np.pi / 180 / 3600
MAS_RAD = ARCSEC_RAD / 1000


# --------------------------------------------------------------------------- field rotation
def hour_angle_h(hour_angle_start_h: float, elapsed_s) -> np.ndarray:
    """Hour angle (h) after ``elapsed_s`` seconds of clock time (the sky turns at the sidereal rate)."""
    return hour_angle_start_h + np.asarray(elapsed_s, dtype=float) * SIDEREAL_PER_SOLAR / 3600.0


def parallactic_angle_deg(dec_deg, hour_angle_h, latitude_deg: float = KECK_LATITUDE_DEG) -> np.ndarray:
    """Parallactic angle q (deg, in (-180, 180]): tan q = sin H / (tan(phi) cos(dec) - sin(dec) cos H).

    Parameters
    ----------
    dec_deg : float or array
        Declination of the target (deg).
    hour_angle_h : float or array
        Hour angle (h), positive west of the meridian.
    latitude_deg : float
        Observatory latitude (deg); Keck II by default (SOURCES.md).
    """
    h = np.radians(np.asarray(hour_angle_h, dtype=float) * 15.0)
    dec = np.radians(np.asarray(dec_deg, dtype=float))
    phi = np.radians(latitude_deg)
    return np.degrees(np.arctan2(np.sin(h), np.tan(phi) * np.cos(dec) - np.sin(dec) * np.cos(h)))


def parallactic_angles_deg(dec_deg: float, hour_angle_start_h: float, elapsed_s,
                           latitude_deg: float = KECK_LATITUDE_DEG) -> np.ndarray:
    """Parallactic angles (deg) of a sequence at times ``elapsed_s`` (s) after the start, unwrapped
    so they are continuous (a target passing north of the zenith crosses +-180 deg at transit)."""
    from pipelines.adi import continuous_deg

    q = parallactic_angle_deg(dec_deg, hour_angle_h(hour_angle_start_h, elapsed_s), latitude_deg)
    return continuous_deg(q)


def elevation_azimuth_deg(dec_deg, hour_angle_h, latitude_deg: float = KECK_LATITUDE_DEG):
    """Elevation and azimuth (deg; azimuth from north through east, in [0, 360)) of a target.

    Parameters
    ----------
    dec_deg, hour_angle_h : float or array
        Declination (deg) and hour angle (h, positive west).
    latitude_deg : float
        Observatory latitude (deg).

    Returns
    -------
    elevation_deg, azimuth_deg : ndarray
        Geometric elevation (no refraction) and azimuth.
    """
    h = np.radians(np.asarray(hour_angle_h, dtype=float) * 15.0)
    dec = np.radians(np.asarray(dec_deg, dtype=float))
    phi = np.radians(latitude_deg)
    sin_el = np.sin(phi) * np.sin(dec) + np.cos(phi) * np.cos(dec) * np.cos(h)
    el = np.degrees(np.arcsin(np.clip(sin_el, -1, 1)))
    az = np.degrees(np.arctan2(-np.cos(dec) * np.sin(h),
                               np.sin(dec) * np.cos(phi) - np.cos(dec) * np.cos(h) * np.sin(phi)))
    return el, np.mod(az, 360.0)


def pointing(dec_deg: float, hour_angle_start_h: float, elapsed_s: float,
             latitude_deg: float = KECK_LATITUDE_DEG) -> tuple[float, float, float, float]:
    """Where the telescope points ``elapsed_s`` seconds of clock time after the start.

    Returns
    -------
    parallactic_angle_deg, elevation_deg, azimuth_deg, hour_angle_h : float
        Parallactic angle (deg, in (-180, 180]), geometric elevation and azimuth (deg) and hour
        angle (h, positive west).
    """
    ha = float(hour_angle_h(hour_angle_start_h, elapsed_s))
    el, az = elevation_azimuth_deg(dec_deg, ha, latitude_deg)
    return float(parallactic_angle_deg(dec_deg, ha, latitude_deg)), float(el), float(az), ha


def utc_at(date_obs: str, start_utc_h: float, elapsed_s: float) -> datetime.datetime:
    """UT ``elapsed_s`` seconds after ``start_utc_h`` (h) of the UT date ``date_obs``
    (YYYY-MM-DD); the date advances past midnight."""
    day = datetime.datetime.strptime(date_obs, "%Y-%m-%d")
    return day + datetime.timedelta(hours=start_utc_h, seconds=elapsed_s)


def local_sidereal_time_h(utc: datetime.datetime, longitude_deg: float = KECK_LONGITUDE_DEG) -> float:
    """Local mean sidereal time (h) at ``utc`` (astropy, IAU 2006; UT1 taken as UTC)."""
    import astropy.units as u
    from astropy.time import Time

    return float(Time(utc, scale="utc").sidereal_time("mean", longitude=longitude_deg * u.deg,
                                                       model="IAU2006").hour)


def rotation_rate_at_transit_deg_per_h(dec_deg: float, latitude_deg: float = KECK_LATITUDE_DEG) -> float:
    """|dq/dt| at transit (deg/h): 15.04 cos(phi) / |sin(phi - dec)| (SOURCES.md)."""
    phi, dec = np.radians(latitude_deg), np.radians(dec_deg)
    return 15.041 * np.cos(phi) / abs(np.sin(phi - dec))


# --------------------------------------------------------------------------- companions
def companion_theta_deg(position_angle_deg: float) -> float:
    """VIP's angle (deg, counter-clockwise from +x) of an astronomical position angle (deg, east
    of north) in a north-up, east-left image: theta = PA + 90."""
    return position_angle_deg + 90.0


def companion_offset(separation, position_angle_deg: float, parallactic_angle_deg: float):
    """Offset (dx, dy) of a companion from the star on the detector, in the unit of
    ``separation``, at a given parallactic angle: it sits at theta - parang (VIP's convention),
    x along columns and y along rows."""
    angle = np.radians(companion_theta_deg(position_angle_deg) - parallactic_angle_deg)
    return separation * np.cos(angle), separation * np.sin(angle)


# --------------------------------------------------------------------------- photometry
@dataclass(frozen=True)
class Band:
    """A NIRC2 filter with its Vega zero point (see the module docstring for the sources).

    Attributes
    ----------
    name : str
        Config name (``Lp``, ``K``, ``BrGamma``).
    nirc2_filter : str
        The FILTER keyword NIRC2 writes.
    wavelength_m, width_m : float
        Centre and full width (m), NIRC2 filter page (SOURCES.md); Br gamma second-hand.
    zero_point_w_m2_um : float
        F_lambda of a 0-mag (Vega) star (W m^-2 um^-1).
    sky_mag_arcsec2 : float
        Default sky surface brightness (mag/arcsec^2).
    """

    name: str
    nirc2_filter: str
    wavelength_m: float
    width_m: float
    zero_point_w_m2_um: float
    sky_mag_arcsec2: float

    def photon_energy_j(self) -> float:
        """h c / lambda at the band centre (J)."""
        return H_PLANCK * C_LIGHT / self.wavelength_m

    def photon_rate_m2(self, mag: float) -> float:
        """Photons per second per m^2 above the atmosphere from a star of magnitude ``mag``."""
        power = self.zero_point_w_m2_um * 10 ** (-0.4 * mag) * self.width_m * 1e6  # W m^-2
        return power / self.photon_energy_j()

    def sky_photon_rate_m2_arcsec2(self, sky_mag_arcsec2: float | None = None) -> float:
        """Sky photons per second per m^2 per arcsec^2."""
        return self.photon_rate_m2(self.sky_mag_arcsec2 if sky_mag_arcsec2 is None else sky_mag_arcsec2)

    def thermal_photon_rate_m2_arcsec2(self, emissivity: float, temperature_k: float) -> float:
        """Photons per second per m^2 per arcsec^2 of a grey body (emissivity, T in K) in the band."""
        lam = self.wavelength_m
        x = H_PLANCK * C_LIGHT / (lam * K_BOLTZMANN * temperature_k)
        b_lambda = 2 * H_PLANCK * C_LIGHT**2 / lam**5 / np.expm1(x)  # W m^-2 m^-1 sr^-1
        power = emissivity * b_lambda * self.width_m * ARCSEC_RAD**2  # W m^-2 arcsec^-2
        return power / self.photon_energy_j()


BANDS = {
    "Lp": Band("Lp", "Lp", 3.776e-6, 0.700e-6, 5.31e-11, 2.91),
    "K": Band("K", "K", 2.196e-6, 0.336e-6, 4.00e-10, 13.5),
    # Br gamma: NIRC2 filter page (second-hand: 2.1686 um, 0.0326 um wide; the 2.166 um)
    "BrGamma": Band("BrGamma", "Br_gamma", 2.166e-6, 0.0326e-6, 4.00e-10 * (2.198 / 2.166) ** 4, 13.5),
}
