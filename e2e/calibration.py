"""Calibration as on the Keck RTC: push-pull interaction matrix on Zernike modes, the full command
matrix ``CM_full`` and the controller's ``CM`` (number of modes, LO/HO modal gains).

- Modes: Zernike modes (Noll order, tip first) defined on the circular 10.95 m aperture, as at
  Keck, fitted by the DM (least squares over the circle): ``M2C`` (volts per nm RMS of mode).
- Interaction matrix ``IM`` (slopes per nm of mode), push-pull of +-``poke_nm``, noise-free.
- ``CM_full = M2C pinv(IM)``: slopes -> volts, with every calibrated mode.
- ``CM = M2C_N G_N [pinv(IM)]_N``: the first N modes of the modal reconstruction, each with its
  modal gain. The paper applies the LO/HO gains "in Fourier space" (LO gain below the cut-off
  frequency CoF, HO gain above) and then keeps N Zernike modes (Sec. 3.1). Here each mode is
  low or high order by its spatial frequency, the median of its power spectrum
  (:func:`mode_frequency_lod`; about 0.4 x radial order + 0.6): ``lo_gain`` at or below the
  CoF, ``ho_gain`` above (with CoF = 5, radial orders up to 10, the first 64 modes, are LO;
  with CoF = 3, orders up to 5). A diagonal in the basis of the reconstruction keeps ``CM IM``
  positive: its nonzero eigenvalues are those of ``G_N^(1/2) [pinv(IM) IM]_NN G_N^(1/2)``, a
  symmetric matrix with eigenvalues in [0, max g], so the leaky integrator is stable for every
  gain setting with which it is stable at unit modal gain (``e2e.stability``, tested). The
  paper's literal reading, the Fourier step filter on the voltage map, is
  :func:`fourier_gain_operator` (kept for comparison): with HO gain 0 it makes ``CM IM`` lose
  positivity and the loop unstable (tests/test_stability.py). With a diagonal, "gains then N
  modes" and "N modes then gains" are the same matrix.

``CM x [S - S_ref]`` is then the residual in volts: the DM command whose OPD reproduces the
residual; the integrator of Eq. 1 subtracts it.

The interaction matrix, the mode commands, the modes' frequencies and the reference are cached on
disk, keyed by a hash of everything that produced them: the configuration and the code
(``CALIBRATION_CODE``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
import hcipy

from . import __version__
from .config.system import CalibrationConfig, ControllerConfig
from .dm import DeformableMirror
from .io import atomic_write_npz
from .pywfs import PyramidWFS

log = logging.getLogger(__name__)

CACHE_ENV = "PWFC_CACHE"


def cache_dir() -> Path:
    """Folder of the calibration cache: ``$PWFC_CACHE`` or ``~/.cache/pwfc`` (an empty
    ``$PWFC_CACHE`` is unset: never the current directory)."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "pwfc")


def zernike_modes(pupil_grid: hcipy.Grid, num_modes: int, diameter_m: float) -> np.ndarray:
    """Zernike modes (Noll, starting at tip), unit RMS over the circle of ``diameter_m``, shape
    (n_pix, num_modes); zero outside the circle."""
    basis = hcipy.make_zernike_basis(num_modes, diameter_m, pupil_grid, starting_mode=2)
    return np.asarray(basis.transformation_matrix, dtype=float)


def mode_frequency_lod(modes: np.ndarray, n: int, pad: int = 4, step_lod: float = 0.05) -> np.ndarray:
    """Spatial frequency of each mode (cycles per pupil = lambda/D): the median of its power
    spectrum, from its ``pad`` x zero-padded FFT on the n x n pupil grid (``modes``: (n*n,
    n_modes)). For Zernike radial order n it is about 0.4 n + 0.6 (tip/tilt 1.0, order 10
    4.7, order 11 5.2)."""
    size = pad * n
    f = np.fft.fftfreq(size) * n  # the pupil spans n pixels
    fr = np.hypot(f[:, None], np.fft.rfftfreq(size)[None, :] * n)
    weight = np.ones_like(fr)
    weight[:, 1:(size + 1) // 2] = 2.0  # rfft: the columns 0 < k < size/2 stand for +k and -k
    order = np.argsort(fr.ravel())
    radius = fr.ravel()[order]
    out = np.empty(modes.shape[1])
    for start in range(0, modes.shape[1], 32):
        chunk = modes[:, start:start + 32].T.reshape(-1, n, n)
        power = (np.abs(np.fft.rfft2(chunk, s=(size, size))) ** 2 * weight).reshape(len(chunk), -1)[:, order]
        cumulative = np.cumsum(power, axis=1)
        half = np.argmax(cumulative >= 0.5 * cumulative[:, -1:], axis=1)
        out[start:start + len(chunk)] = radius[half]
    return out


def fourier_gain_operator(actuator_ij: np.ndarray, actuators_across: int, pitch_m: float, diameter_m: float,
                          cutoff_lod: float, lo_gain: float, ho_gain: float, pad: int = 4) -> np.ndarray:
    """Linear operator (m, m) applying ``lo_gain`` to spatial frequencies below ``cutoff_lod``
    (lambda/D) and ``ho_gain`` above, on commands of the actuator grid (zero-padded FFT): the
    paper's literal Fourier-space gains on the voltage map. Not used by the controller (its CM IM
    is not positive for HO gain 0, see the module docstring); kept as the reference of the
    stability test."""
    n = actuators_across * pad
    m = len(actuator_ij)
    maps = np.zeros((m, n, n))
    maps[np.arange(m), actuator_ij[:, 0], actuator_ij[:, 1]] = 1.0
    f = np.fft.fftfreq(n, pitch_m) * diameter_m  # cycles per pupil = lambda/D
    fr = np.hypot(f[:, None], f[None, :])
    gains = np.where(fr <= cutoff_lod, lo_gain, ho_gain)
    filtered = np.fft.ifft2(np.fft.fft2(maps) * gains).real
    return filtered[:, actuator_ij[:, 0], actuator_ij[:, 1]].T  # column i: response to actuator i


@dataclass
class Calibration:
    """Interaction and command matrices of one system configuration."""

    m2c: np.ndarray  # (m, n_modes) volts per nm RMS of each mode
    im: np.ndarray  # (n_slopes, n_modes) slopes per nm of mode
    reconstructor: np.ndarray  # (n_modes, n_slopes) nm of each mode per slope: pinv(IM)
    s_ref: np.ndarray  # (n_slopes,) reference slopes
    key: str
    mode_frequency_lod: np.ndarray  # (n_modes,) spatial frequency of each mode (lambda/D)

    @cached_property
    def cm_full(self) -> np.ndarray:
        """CM_full (m, n_slopes): slopes -> volts with every calibrated mode, M2C pinv(IM)."""
        return self.m2c @ self.reconstructor

    def modal_gains(self, ctrl: ControllerConfig) -> np.ndarray:
        """Gain of each calibrated mode: ``lo_gain`` if its spatial frequency is at or below
        ``cutoff_lod``, ``ho_gain`` above."""
        return np.where(self.mode_frequency_lod <= ctrl.cutoff_lod, ctrl.lo_gain, ctrl.ho_gain)

    def command_matrix(self, ctrl: ControllerConfig, modal_gains: bool = True) -> np.ndarray:
        """The controller's CM (m, n_slopes): the first N modes of the modal reconstruction, each
        with its modal gain (unit gains if ``modal_gains`` is False)."""
        n_modes = min(ctrl.num_modes, self.m2c.shape[1])
        rows = self.reconstructor[:n_modes]
        if modal_gains:
            rows = self.modal_gains(ctrl)[:n_modes, None] * rows
        return (self.m2c[:, :n_modes] @ rows).astype(np.float32)


CALIBRATION_CODE = ("calibration.py", "pywfs.py", "_kernels.py", "fft.py", "dm.py", "telescope.py")
"""The modules whose code produces a calibration: a change in any of them, even one that only
moves the rounding, gives new cache keys, so a cached calibration is always the one this code
would compute (and a run gives the same numbers with a cold cache and a warm one)."""


@lru_cache(maxsize=1)
def _code_fingerprint() -> str:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in CALIBRATION_CODE:
        digest.update((here / name).read_bytes())
    return digest.hexdigest()[:16]


def calibration_key(parts: dict) -> str:
    """Stable hash of the configuration and the code that produced a calibration."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(f"{__version__}|{_code_fingerprint()}|{text}".encode()).hexdigest()[:16]


def calibrate(wfs: PyramidWFS, dm: DeformableMirror, pupil_grid: hcipy.Grid, diameter_m: float,
              cfg: CalibrationConfig, reference_opd_m: np.ndarray | None = None, key_parts: dict | None = None
              ) -> Calibration:
    """Push-pull calibration (noise-free) of ``cfg.calibrated_modes`` Zernike modes, cached.
    ``reference_opd_m`` is the WFS-path OPD whose slopes become S_ref (default flat)."""
    key = calibration_key({"calibration": cfg.model_dump(), **(key_parts or {})})
    path = cache_dir() / f"calibration-{key}.npz"
    if cfg.cache and path.exists():
        try:
            with np.load(path) as data:
                cal = Calibration(data["m2c"], data["im"], data["reconstructor"], data["s_ref"], key,
                                  data["mode_frequency_lod"])
            log.debug("calibration loaded from %s", path)
            return cal
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # e.g. a truncated file
            log.warning("unreadable calibration cache %s; recalibrating", path)
    cal = _measure(wfs, dm, pupil_grid, diameter_m, cfg, reference_opd_m, key)
    if cfg.cache:
        try:
            atomic_write_npz(path, m2c=cal.m2c, im=cal.im, reconstructor=cal.reconstructor, s_ref=cal.s_ref,
                             mode_frequency_lod=cal.mode_frequency_lod)
        except OSError as exc:
            log.warning("cannot write the calibration cache %s: %s", path, exc)
    return cal


def _measure(wfs: PyramidWFS, dm: DeformableMirror, pupil_grid: hcipy.Grid, diameter_m: float,
             cfg: CalibrationConfig, reference_opd_m: np.ndarray | None, key: str) -> Calibration:
    n = int(pupil_grid.shape[0])
    modes = zernike_modes(pupil_grid, cfg.calibrated_modes, diameter_m)
    circle = np.asarray(hcipy.make_circular_aperture(diameter_m)(pupil_grid), dtype=float)
    fit = np.linalg.pinv(dm.influence.astype(float) * circle[:, None], rcond=1e-3) * circle[None, :]
    m2c = fit @ modes * 1e-9 / dm.volts_to_opd_m  # volts per nm RMS
    zero = np.zeros((n, n))
    im = np.empty((wfs.num_slopes, modes.shape[1]))
    for i in range(modes.shape[1]):
        opd = dm.opd_m(m2c[:, i] * cfg.poke_nm).reshape(n, n)
        im[:, i] = (wfs.measure(zero + opd) - wfs.measure(zero - opd)) / (2 * cfg.poke_nm)
    reconstructor = np.linalg.pinv(im, rcond=cfg.rcond)
    # S_ref: the slopes of the WFS-path wavefront that leaves the science path best corrected
    # (minus the DM-correctable part of the NIRC2 NCPA), as the RTC's reference slopes encode it
    reference = zero if reference_opd_m is None else np.asarray(reference_opd_m).reshape(n, n)
    s_ref = wfs.measure(reference)
    return Calibration(m2c, im, reconstructor, s_ref, key, mode_frequency_lod(modes, n))
