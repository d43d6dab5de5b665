"""NIRC2 raw files: one 2-D FITS file per frame, keyed as NIRC2 writes them and the Keck
Observatory Archive serves them, so that pyKLIP's ``NIRC2Data`` and KOA-minded scripts read a
simulated sequence as they read a night's data (``pwfc observe --raw``; docs/FORMATS.md).

``DATASET/raw/n0001.fits``, ``n0002.fits``, ...: the integrator's frames, then the predictor's
(the night's order; ``CONTROLR`` says which, ``raw/frames.csv`` lists them). Each holds the frame
of ``cube.fits`` in DN (the sum of the coadds), padded with NaN to the ``readout_px`` NIRC2 read:
pyKLIP takes the read time of a coadd from ``NAXIS1``.

Angles. NIRC2 writes its header at the start of an exposure, so ``PARANG``, ``PARANTEL``, ``EL``,
``AZ``, ``HA``, ``LST`` and ``ROTPPOSN`` are those of the first coadd's start, and ``UTC`` and
``EXPSTART`` its time; pyKLIP adds the rotation during the exposure itself. In vertical-angle
mode (pupil tracking) pyKLIP's position angle is ``PARANG + ROTPOSN - INSTANGL - 0.262 deg``
(the post-2015 narrow-camera offset; docs/SOURCES.md); we write ``INSTANGL = 0`` and
``ROTPOSN = 0.262 deg`` (choice), so that angle is the parallactic angle, the convention of
``angles.fits`` (which holds it at mid-exposure). The physical rotator follows the elevation in
that mode, ``ROTPPOSN = ROTPOSN + EL``, so the community's ``PARANG + ROTPPOSN - EL - INSTANGL``
gives the same angle.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from astropy.io import fits

from pwfc_files.atomic import write_rows

from . import __version__, lyot, sky
from .config import Config
from .io import atomic_write_hdul

#: NIRC2 narrow-camera offset of the position angle after the 2015 servicing (deg; pyKLIP, Service et al. 2016)
NARROW_PA_OFFSET_DEG = -0.262
#: ROTPOSN written for pupil tracking (deg; choice: cancels the offset, see the module docstring)
ROTPOSN_DEG = -NARROW_PA_OFFSET_DEG
#: NIRC2's focal-plane (SLITNAME) and pupil (PMSNAME) wheel names of our optics (choice: pyKLIP
#: knows the pupil names; it has no entry for the vortex, so give it ``guess_star``)
SLITNAME = {True: "LVortex", False: "none"}
PMSNAME = {"lband_2018": "largehex", "kband": "incircle", "open": "open"}


def sampling(fowler_samples: int) -> tuple[int, int]:
    """NIRC2's ``SAMPMODE`` and ``MULTISAM`` for ``fowler_samples`` reads per coadd: CDS (2, 1)
    for two reads, MCDS (3, reads / 2) for more."""
    return (2, 1) if fowler_samples == 2 else (3, fowler_samples // 2)


def _hms(hours: float, decimals: int = 3) -> str:
    """``HH:MM:SS.sss`` of a time in hours, in [0, 24)."""
    seconds = round((hours % 24.0) * 3600.0, decimals) % 86400.0
    hh, rest = divmod(seconds, 3600.0)
    mm, ss = divmod(rest, 60.0)
    return f"{int(hh):02d}:{int(mm):02d}:{ss:0{3 + decimals}.{decimals}f}"


def _clock(t) -> str:
    return _hms(t.hour + t.minute / 60 + (t.second + t.microsecond * 1e-6) / 3600)


def raw_header(cfg: Config, t_start_s: float, number: int, controller: str, pxscale_arcsec: float) -> fits.Header:
    """Primary header of raw frame ``number`` starting at sky time ``t_start_s`` (s after the
    sequence start), as NIRC2 writes it (module docstring)."""
    sc, target, obs = cfg.science, cfg.target, cfg.observation
    pa, el, az, ha_h = sky.pointing(target.dec_deg, target.hour_angle_start_h, obs.pointing_time_s(t_start_s))
    start = sky.utc_at(obs.date_obs, obs.start_utc_h, t_start_s)
    stop = sky.utc_at(obs.date_obs, obs.start_utc_h, t_start_s + sc.exposure_span_s)
    lst_h = sky.local_sidereal_time_h(start)
    sampmode, multisam = sampling(sc.fowler_samples)
    h = fits.Header()
    for key, value, comment in (
        ("TELESCOP", "Keck II", "telescope"), ("INSTRUME", "NIRC2", "instrument"),
        ("CURRINST", "NIRC2", "current instrument"), ("CAMNAME", "narrow", "camera"),
        ("FILENAME", f"n{number:04d}.fits", "file name"), ("FRAMENO", number, "frame number"),
        ("TARGNAME", target.name, "target"), ("OBJECT", target.name, "object"),
        ("DATE-OBS", start.strftime("%Y-%m-%d"), "UT date of the exposure start"),
        ("UTC", _clock(start), "UT at the exposure start"),
        ("EXPSTART", _clock(start), "UT of the exposure start"),
        ("EXPSTOP", _clock(stop), "UT of the exposure end"),
        ("MJD-OBS", _mjd(start), "MJD at the exposure start"),
        ("ITIME", sc.itime_s, "integration time per coadd (s)"), ("COADDS", sc.coadds, "coadds"),
        ("SAMPMODE", sampmode, "2: CDS, 3: MCDS"), ("MULTISAM", multisam, "reads per MCDS group"),
        ("FILTER", f"{sky.BANDS[sc.band].nirc2_filter} + clear", "filter wheels"),
        ("SLITNAME", SLITNAME[bool(sc.coronagraph)], "focal-plane mask"),
        ("PMSNAME", PMSNAME[lyot.stop_name(sc)], "pupil mask"),
        ("ROTMODE", "vertical angle", "pupil tracking"),
        ("ROTPOSN", ROTPOSN_DEG, "rotator user position (deg)"),
        ("ROTPPOSN", ROTPOSN_DEG + el, "rotator physical position (deg)"),
        ("INSTANGL", 0.0, "instrument angle (deg)"),
        ("PARANG", pa, "parallactic angle at the exposure start (deg)"),
        ("PARANTEL", pa, "parallactic angle, telescope (deg)"),
        ("EL", el, "elevation at the exposure start (deg)"), ("AZ", az, "azimuth (deg)"),
        ("AIRMASS", 1.0 / np.sin(np.radians(el)), "airmass (plane parallel)"),
        ("HA", 15.0 * ha_h, "hour angle at the exposure start (deg)"),
        ("LST", _hms(lst_h, 2), "local sidereal time at the exposure start"),
        ("RA", 15.0 * ((lst_h - ha_h) % 24.0), "right ascension (deg; LST - HA)"),
        ("DEC", target.dec_deg, "declination (deg)"), ("RAOFF", 0.0, "RA offset (deg)"),
        ("DECOFF", 0.0, "DEC offset (deg)"), ("EQUINOX", 2000.0, "equinox"),
        ("PIXSCALE", pxscale_arcsec, "pixel scale (arcsec)"), ("BUNIT", "DN", "sum of the coadds"),
        ("CONTROLR", controller, "pwfc: the AO controller"), ("PWFCVER", __version__, "pwfc version"),
    ):
        h[key] = (value, comment)
    return h


def _mjd(t) -> float:
    from astropy.time import Time

    return float(Time(t, scale="utc").mjd)


def _padded(frame: np.ndarray, side_px: int) -> tuple[np.ndarray, int]:
    """``frame`` centred in a NaN frame of ``side_px`` (no padding if it is as large); returns the
    padded frame and the offset of ``frame``'s first pixel."""
    n = frame.shape[0]
    if side_px <= n:
        return frame, 0
    offset = side_px // 2 - n // 2  # the star stays on pixel side_px // 2
    out = np.full((side_px, side_px), np.nan, dtype=np.float32)
    out[offset:offset + n, offset:offset + n] = frame
    return out, offset


def write_raw(dataset_dir: str | Path, cfg: Config) -> list[Path]:
    """Write ``DATASET/raw/nNNNN.fits`` and ``raw/frames.csv`` from a dataset written by
    ``pwfc observe`` with ``cfg`` (module docstring); returns the paths of the frames."""
    dataset_dir = Path(dataset_dir)
    raw = dataset_dir / "raw"
    raw.mkdir(exist_ok=True)
    paths, rows, number = [], [], 0
    for controller in ("integrator", "predictor"):
        with fits.open(dataset_dir / controller / "cube.fits") as hdul:
            cube, header, frames = hdul[0].data, hdul[0].header, hdul["FRAMES"].data
            for plane, t_start_s in zip(cube, frames["T_START"]):
                number += 1
                data, offset = _padded(np.asarray(plane, dtype=np.float32), cfg.science.readout_px)
                h = raw_header(cfg, float(t_start_s), number, controller, float(header["PIXSCALE"]))
                h["PSFCENTX"] = (float(offset + plane.shape[1] // 2), "star x (numpy, pyKLIP's keyword)")
                h["PSFCENTY"] = (float(offset + plane.shape[0] // 2), "star y (numpy, pyKLIP's keyword)")
                path = raw / h["FILENAME"]
                atomic_write_hdul(path, fits.HDUList([fits.PrimaryHDU(data, h)]))
                paths.append(path)
                rows.append((h["FILENAME"], controller, f"{h['PARANG']:.6f}", h["DATE-OBS"], h["UTC"]))
    write_rows(raw / "frames.csv", ("file", "controller", "parang_start_deg", "date_obs", "utc"), rows)
    return paths
