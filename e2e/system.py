"""Builds the AO system of a config: Keck pupil, DM, PyWFS and the RTC calibration."""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import hcipy

from .calibration import Calibration, calibrate
from .config import Config
from .dm import DeformableMirror
from .pywfs import PyramidWFS
from .rng import rng_for
from .telescope import KECK_DIAMETER_M, keck_aperture, make_pupil_grid, segment_piston_opd

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AOSystem:
    """The fixed parts of the Keck II AO system of one config. Immutable: a system with another
    reference wavefront is a new one (:meth:`with_reference`), passed to the loop that uses it."""

    config: Config
    grid: hcipy.Grid
    aperture: np.ndarray  # (n*n,) transmission 0..1
    support: np.ndarray  # indices of the pupil pixels with light
    dm: DeformableMirror
    wfs: PyramidWFS
    calibration: Calibration
    cm: np.ndarray  # (m, n_slopes) controller command matrix
    static_opd_m: np.ndarray  # (n_support,) segment pistons
    s_ref: np.ndarray  # (n_slopes,) the loop's reference slopes S_ref (Eq. 1's CM [S(t) - S_ref])

    def with_reference(self, reference_opd_m: np.ndarray) -> "AOSystem":
        """This system with S_ref the PyWFS's slopes of ``reference_opd_m`` (the WFS-path OPD, m,
        full pupil grid), e.g. minus the DM-correctable part of the NIRC2 NCPA, as the RTC's
        reference slopes encode it (:func:`e2e.observation.reference_opd`)."""
        reference = np.asarray(reference_opd_m, dtype=float).reshape(self.n, self.n)
        s_ref = self.wfs.measure(reference)
        s_ref.flags.writeable = False
        return dataclasses.replace(self, s_ref=s_ref)

    @property
    def n(self) -> int:
        return int(self.grid.shape[0])

    @property
    def weights(self) -> np.ndarray:
        """Aperture weights of the support pixels, summing to 1."""
        w = self.aperture[self.support]
        return w / w.sum()

    @cached_property
    def cm_full(self) -> np.ndarray:
        """CM_full in float32, computed once."""
        return self.calibration.cm_full.astype(np.float32)

    @cached_property
    def zonal_im(self) -> np.ndarray:
        """The zonal interaction matrix D (slopes per volt of each actuator), measured once, for
        the linear models of ``e2e.stability``."""
        from .stability import zonal_interaction_matrix

        return zonal_interaction_matrix(self.wfs, self.dm)


def _calibration_key_parts(cfg: Config) -> dict:
    wfs = cfg.wfs.model_dump(exclude={"guide_star_mag_h", "throughput", "read_noise_e", "photon_noise",
                                      "fft_workers", "frame_rate_hz"})
    return {"telescope": cfg.telescope.model_dump(), "wfs": wfs, "dm": cfg.dm.model_dump(), "reference": "flat"}


def build_system(cfg: Config) -> AOSystem:
    """Pupil, DM, PyWFS, calibration (cached) and the controller's CM for ``cfg``; S_ref the slopes
    of a flat wavefront (another reference: :meth:`AOSystem.with_reference`)."""
    grid = make_pupil_grid(cfg.telescope.pupil_pixels, KECK_DIAMETER_M)
    aperture = np.asarray(keck_aperture(grid), dtype=float)
    support = np.flatnonzero(aperture > 0)
    dm = DeformableMirror(cfg.dm, grid, aperture)
    wfs = PyramidWFS(cfg.wfs, grid, aperture)
    cal = calibrate(wfs, dm, grid, KECK_DIAMETER_M, cfg.calibration, _calibration_key_parts(cfg), aperture)
    cm = cal.command_matrix(cfg.controller)
    pistons = segment_piston_opd(grid, cfg.telescope.segment_piston_rms_nm, rng_for(cfg.seed, "segments"))
    return AOSystem(cfg, grid, aperture, support, dm, wfs, cal, cm, np.asarray(pistons)[support], cal.s_ref)
