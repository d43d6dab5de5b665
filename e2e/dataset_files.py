"""The files of an observed dataset, as docs/FORMATS.md lays them out: each controller's cube
(streamed plane by plane, NIRC2 keywords, the ``FRAMES`` table), angles, telemetry and
non-coronagraphic frames, and the dataset's PSFs and vortex transmission. Every file is
written atomically."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from astropy.io import fits

from . import __version__
from .config import Config
from .io import StreamingCube, atomic_write_hdul
from .nirc2_raw import ROTPOSN_DEG
from .science import ScienceCamera
from .simulation import telemetry_header
from .system import AOSystem
from .telemetry import Telemetry


@dataclass(frozen=True)
class FrameRecord:
    """What a written NIRC2 frame records of the sky (its row of the cube's ``FRAMES`` table)."""

    parang_deg: float  # parallactic angle at mid-exposure, continuous over the sequence
    utc: str  # UT of the exposure's start (ISO 8601, ms)
    elevation_deg: float  # at mid-exposure
    azimuth_deg: float  # at mid-exposure
    start_s: float  # sky time of the exposure's start (s from the sequence's start)


@dataclass
class Half:
    """The frames of one controller while they are written: the cube, the telemetry and the
    record of each frame written."""

    name: str
    n_frames: int
    cube: StreamingCube
    telemetry: Telemetry
    records: list[FrameRecord] = field(default_factory=list)
    noncoro: list = field(default_factory=list)
    exposure: object = None  # e2e.science.exposure.ExposureFrames, frames held until composed
    correlation: object = None  # e2e.science.exposure.SpeckleCorrelation, from the half's probe

    @property
    def angles(self) -> list[float]:
        """The parallactic angle of each frame written (deg, mid-exposure)."""
        return [r.parang_deg for r in self.records]


def cube_header(cfg: Config, camera: ScienceCamera, controller: str) -> dict:
    """NIRC2 keywords of a controller's cube (the angles are added when it closes)."""
    return {
        "TARGNAME": cfg.target.name, "FILTER": camera.band.nirc2_filter, "CAMNAME": "narrow",
        "ITIME": cfg.science.itime_s, "COADDS": cfg.science.coadds, "PIXSCALE": camera.pxscale_arcsec,
        "BUNIT": "DN", "CONTROLR": controller, "INSTRUME": "NIRC2 (pwfc simulation)",
        "DATE-OBS": cfg.observation.date_obs, "PWFCVER": __version__,
        "CORONAGR": bool(cfg.science.coronagraph),
        "FROZFRAC": cfg.atmosphere.frozen_fraction, "TURBREP": "never",
    }


def new_half(out: Path, name: str, cfg: Config, system: AOSystem, camera: ScienceCamera,
             ao_frames_per_frame: int) -> Half:
    """Open the cube and the telemetry of controller ``name`` ("integrator" or "predictor")."""
    n = cfg.observation.frames_per_controller
    tel = Telemetry(n * ao_frames_per_frame, system.dm.num_actuators, cfg.loop.save_vectors,
                    cfg.loop.vector_decimation,
                    telemetry_header(cfg, system, name if name == "integrator" else cfg.predictor.kind,
                                     cfg.predictor.lag),  # the POL of both halves (Observation: make_loop)
                    actuator_ij=system.dm.actuator_ij)
    cube = StreamingCube(out / name / "cube.fits", n, camera.shape, cube_header(cfg, camera, name))
    return Half(name, n, cube, tel)


def finish_half(out: Path, half: Half) -> None:
    """Close the cube (with its ``FRAMES`` table) and write the angles, the telemetry and the
    non-coronagraphic frames of ``half``."""
    pa = np.array(half.angles)
    rec = half.records
    cols = [fits.Column(name="PARANG", format="D", unit="deg", array=pa),
            fits.Column(name="DATE-OBS", format="23A", array=np.array([r.utc for r in rec])),
            fits.Column(name="EL", format="D", unit="deg", array=np.array([r.elevation_deg for r in rec])),
            fits.Column(name="AZ", format="D", unit="deg", array=np.array([r.azimuth_deg for r in rec])),
            fits.Column(name="T_START", format="D", unit="s", array=np.array([r.start_s for r in rec]))]
    half.cube.close([fits.BinTableHDU.from_columns(cols, name="FRAMES")])
    _set_primary_keywords(half.cube.path, rec)
    atomic_write_hdul(out / half.name / "angles.fits", fits.HDUList([fits.PrimaryHDU(pa.astype(np.float64))]))
    half.telemetry.write(out / half.name / "telemetry.fits")
    if half.noncoro:
        atomic_write_hdul(out / half.name / "noncoro.fits",
                          fits.HDUList([fits.PrimaryHDU(np.array(half.noncoro, dtype=np.float32))]))


def _set_primary_keywords(path: Path, records: list[FrameRecord]) -> None:
    """PARANG, EL, AZ of the first frame and the rotator keywords in the cube's primary header.
    Pupil tracking: ROTPOSN and INSTANGL are written so that pyKLIP's vertical angle
    PARANG + ROTPOSN - INSTANGL - 0.262 deg equals PARANG, the angles of angles.fits."""
    with fits.open(path, mode="update") as hdul:
        h = hdul[0].header
        if records:
            first = records[0]
            h["PARANG"] = (float(first.parang_deg), "parallactic angle of the first frame (deg)")
            h["EL"] = (first.elevation_deg, "elevation of the first frame (deg)")
            h["AZ"] = (first.azimuth_deg, "azimuth of the first frame (deg)")
            h["UTC"] = (first.utc, "start of the first frame")
        h["ROTPOSN"] = (ROTPOSN_DEG, "rotator position (deg), pupil tracking")
        h["INSTANGL"] = (0.0, "instrument angle (deg)")
        h["ROTMODE"] = ("vertical angle", "pupil tracking")


def write_psfs(out: Path, camera: ScienceCamera, residual_opds_m: list) -> tuple[np.ndarray, np.ndarray]:
    """``psf.fits`` (off-axis, through the residuals ``residual_opds_m`` if any), ``psf_perfect.fits``
    and, with the coronagraph, ``transmission.fits``; returns the two PSFs (DN per frame)."""
    psf = camera.offaxis_psf(np.array(residual_opds_m) if residual_opds_m else None)
    perfect = camera.perfect_psf()
    for name, data in (("psf.fits", psf.astype(np.float32)), ("psf_perfect.fits", perfect.astype(np.float32)),
                       ("transmission.fits", camera.transmission_curve() if camera.coronagraph else None)):
        if data is not None:
            atomic_write_hdul(out / name, fits.HDUList([fits.PrimaryHDU(data)]))
    return psf, perfect


def write_half_psf(out: Path, name: str, camera: ScienceCamera, residual_opds_m: list) -> None:
    """``NAME/psf.fits``: the off-axis PSF through the residuals of controller ``name`` (DN per
    frame), with which the pipelines inject that half's fake companions (``psf.fits`` is the
    integrator's)."""
    psf = camera.offaxis_psf(np.array(residual_opds_m) if residual_opds_m else None)
    atomic_write_hdul(out / name / "psf.fits", fits.HDUList([fits.PrimaryHDU(psf.astype(np.float32))]))
