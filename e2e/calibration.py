"""Calibration as on the Keck RTC: push-pull interaction matrix on a modal basis, the full command
matrix ``CM_full`` and the controller's ``CM`` (number of modes, LO/HO modal gains).

- Modes (``calibration.basis``):

  - ``"kl"`` (default): Karhunen-Loeve modes of von Karman turbulence made by the DM on the real
    Keck pupil (segmented, obscured, with spiders: the aperture the PyWFS sees), built as OOPAO
    builds its KL basis (``OOPAO/calibration/compute_KL_modal_basis.py``, ``compute_M2C``, with
    the helpers of ``ao_cockpit_psim.py``: ``build_SpecificBasis_C``, ``build_SeedBasis_C``,
    ``DO_HHt``, ``build_KLBasis``; COMPASS does the same): (1) the metric ``DELTA = IF^T W IF``
    of the influence functions over the pupil (W the aperture weights, normalised to a sum of
    1, so "orthonormal" means unit RMS and uncorrelated over the pupil); (2) piston, tip and
    tilt fitted by the DM and orthonormalised (QR); (3) the seed basis: the DM shapes
    DELTA-orthogonal to them, the eigenvectors of ``G^T DELTA G`` (G the projector) whose
    eigenvalue is above ``kl_threshold`` x the largest, normalised (the others are actuator
    combinations that hardly reach the pupil: modes the DM cannot make); (4) the covariance
    ``HHt`` of the projections of a von Karman phase (outer scale ``kl_outer_scale_m``) on the
    influence functions, from the FFT of the pupil-weighted influence functions on a 2x padded
    grid, with OOPAO's piston-filtered spectrum (``VK_DSP_up``); (5) its eigenvectors in the
    seed basis, in decreasing variance. The basis is tip, tilt, then the KL modes: piston
    removed, orthonormal on the pupil, ordered by decreasing turbulence variance, i.e. by
    increasing spatial frequency; the last ones are the finest, waffle-like and edge modes.
    At most ``actuators - 1`` modes exist (348 on 349 actuators); on the Keck pupil 301 pass
    the threshold (61 of the 349 actuators have less than 10 % of their influence inside it).
    ``calibrated_modes`` asking for more is clamped to what exists (logged; the summary reports
    ``calibrated_modes``). The interaction matrix is then well conditioned (condition number
    15 on the reference system, 5 on the tests' tiny one), so pinv(IM) needs no truncation and
    its controlled block ``[pinv(IM) IM]`` is the identity: every controlled mode runs at the
    loop gain it is given.
  - ``"zernike"``: Zernike modes (Noll order, tip first) defined on the circular 10.95 m
    aperture, as at Keck, fitted by the DM (least squares over the circle): the calibration of
    earlier versions, kept to reproduce their results. Sensed on the hexagonal, obscured pupil
    they make the 350-mode IM ill-conditioned (condition number 1.1e4): ``rcond = 0.05`` keeps
    271 of its 350 singular values, and the truncated pinv(IM) leaves low orders partly
    uncontrolled (eigenvalues of the controlled block down to 0.27 at CoF 3 and 0.011 at CoF 5
    with HO gain 0, docs/SOURCES.md).

  ``M2C``: volts per nm RMS of each mode.
- Interaction matrix ``IM`` (slopes per nm of mode), push-pull of +-``poke_nm``, noise-free.
- ``CM_full = M2C pinv(IM)``: slopes -> volts, with every calibrated mode.
- ``CM = M2C_N G_N [pinv(IM)]_N``: the first N modes of the modal reconstruction, each with its
  modal gain. The paper applies the LO/HO gains "in Fourier space" (LO gain below the cut-off
  frequency CoF, HO gain above) and then keeps N modes (Sec. 3.1). Here each mode is
  low or high order by its spatial frequency, the median of its power spectrum
  (:func:`mode_frequency_lod`; for a Zernike about 0.4 x radial order + 0.6): ``lo_gain`` at or
  below the CoF, ``ho_gain`` above (KL: 52 modes at or below CoF = 5, 16 at or below CoF = 3 on
  the reference system; Zernike: the 65 of radial orders up to 10, and 20). A diagonal in the
  basis of the reconstruction keeps ``CM IM`` positive: its nonzero eigenvalues are those of
  ``G_N^(1/2) [pinv(IM) IM]_NN G_N^(1/2)``, a symmetric matrix with eigenvalues in [0, max g],
  so the leaky integrator is stable for every gain setting with which it is stable at unit
  modal gain (``e2e.stability``, tested). The paper's literal reading, the Fourier step filter
  on the voltage map, is :func:`fourier_gain_operator` (kept for comparison): with HO gain 0 it
  makes ``CM IM`` lose positivity and the loop unstable (tests/test_stability.py). With a
  diagonal, "gains then N modes" and "N modes then gains" are the same matrix.
- :meth:`Calibration.controlled_mode_gains`: the eigenvalues of the controlled block of
  ``pinv(IM) IM`` (the first N modes of nonzero modal gain, at unit modal gain), 1 where a mode
  is fully controlled; the simulate summary reports their extremes.

``CM x [S - S_ref]`` is then the residual in volts: the DM command whose OPD reproduces the
residual; the integrator of Eq. 1 subtracts it.

The interaction matrix, the mode commands, the modes' frequencies and the reference are cached on
disk, keyed by a hash of everything that produced them: the configuration (the whole
``[calibration]`` section, ``basis`` included) and the code (``CALIBRATION_CODE``).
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


def kl_modes(influence: np.ndarray, aperture: np.ndarray, n: int, diameter_m: float, outer_scale_m: float,
             threshold: float = 1e-3, pad: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """KL modes of von Karman turbulence made by the DM on the pupil, as OOPAO's ``compute_M2C``
    (module docstring): tip, tilt, then the KL modes in decreasing turbulence variance.

    ``influence`` (n*n, m): the influence functions on the n x n grid; ``aperture`` (n*n,): the
    pupil's transmission, the weights of the metric. Returns the commands (m, n_modes), each
    mode of unit RMS over the pupil (for a unit command scale: ``influence @ commands``), piston
    removed, orthonormal for the aperture weights; and each mode's turbulence variance relative
    to tip's. ``n_modes <= m - 1``: the seed basis keeps the DM shapes orthogonal to piston, tip
    and tilt whose pupil energy (eigenvalue of the metric) is above ``threshold`` x the largest
    (OOPAO's ``lim``, 1e-3)."""
    f = np.asarray(influence, dtype=float)
    w = np.asarray(aperture, dtype=float)
    w = w / w.sum()
    m = f.shape[1]
    delta = f.T @ (w[:, None] * f)  # OOPAO's DELTA: the influence functions' cross products
    # specific modes: piston, tip and tilt fitted by the DM (pupil least squares), orthonormalised
    yy, xx = (np.indices((n, n)).reshape(2, -1) - (n - 1) / 2) * (diameter_m / n)
    target = np.stack([np.ones(n * n), xx, yy], axis=1)
    u, sv, vt = np.linalg.svd(delta)
    keep = sv > threshold * sv[0]
    fit = (vt[keep].T / sv[keep]) @ (u[:, keep].T @ (f.T @ (w[:, None] * target)))
    _, r = np.linalg.qr(np.sqrt(w)[:, None] * (f @ fit))
    specific = fit @ np.linalg.inv(r)  # DELTA-orthonormal: piston, tip, tilt
    # seed basis: the DM shapes DELTA-orthogonal to them, normalised, those the DM can make
    g = np.eye(m) - specific @ np.linalg.solve(specific.T @ delta @ specific, specific.T @ delta)
    energy, vectors = np.linalg.eigh(g.T @ delta @ g)
    energy, vectors = energy[::-1], vectors[:, ::-1]
    n_seed = min(int(np.sum(energy > threshold * energy[0])), m - specific.shape[1])
    seed = g @ (vectors[:, :n_seed] / np.sqrt(energy[:n_seed]))
    # HHt: covariance of <IF_i, phi>_pupil for a von Karman phi (OOPAO's DO_HHt, VK_DSP_up)
    size = pad * n
    dx = diameter_m / n
    fy, fx = np.fft.fftfreq(size, dx), np.fft.rfftfreq(size, dx)
    psd = (fy[:, None] ** 2 + fx[None, :] ** 2 + outer_scale_m ** -2) ** (-11 / 6)
    pupil_power = np.abs(np.fft.rfft2(w.reshape(n, n), s=(size, size))) ** 2
    psd *= 1.0 - pupil_power / pupil_power.max()  # OOPAO's piston filter (Pcor = 1)
    psd[:, 1:(size + 1) // 2] *= 2.0  # rfft: these columns stand for +k and -k
    hht = np.zeros((m, m))
    for start in range(0, m, 64):
        ft = np.fft.rfft2((f[:, start:start + 64] * w[:, None]).T.reshape(-1, n, n), s=(size, size))
        ft = ft.reshape(len(ft), -1)
        for other in range(0, start + 64, 64):
            ft_other = np.fft.rfft2((f[:, other:other + 64] * w[:, None]).T.reshape(-1, n, n), s=(size, size))
            block = ((ft.conj() * psd.ravel()) @ ft_other.reshape(len(ft_other), -1).T).real
            hht[start:start + len(ft), other:other + len(ft_other)] = block
            hht[other:other + len(ft_other), start:start + len(ft)] = block.T
    # KL: diagonalise the turbulence covariance in the (orthonormal) seed basis
    variance, rotation = np.linalg.eigh(seed.T @ hht @ seed)
    variance, rotation = variance[::-1], rotation[:, ::-1]
    commands = np.hstack([specific[:, 1:], seed @ rotation])
    tip_tilt = np.einsum("ij,jk,ki->i", specific[:, 1:].T, hht, specific[:, 1:])
    variance = np.concatenate([tip_tilt, variance])
    return commands, variance / variance[0]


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


@dataclass(frozen=True)
class Calibration:
    """Interaction and command matrices of one system configuration, measured once and never
    changed: its fields cannot be reassigned and its arrays are read only. ``s_ref`` is the PyWFS's
    slopes of a flat wavefront; the loop's own reference (an NCPA encoded in it) is the system's,
    :meth:`e2e.system.AOSystem.with_reference`."""

    m2c: np.ndarray  # (m, n_modes) volts per nm RMS of each mode
    im: np.ndarray  # (n_slopes, n_modes) slopes per nm of mode
    reconstructor: np.ndarray  # (n_modes, n_slopes) nm of each mode per slope: pinv(IM)
    s_ref: np.ndarray  # (n_slopes,) slopes of a flat wavefront
    key: str
    mode_frequency_lod: np.ndarray  # (n_modes,) spatial frequency of each mode (lambda/D)
    basis: str = "zernike"  # calibration.basis
    mode_variance: np.ndarray | None = None  # (n_modes,) KL: turbulence variance relative to tip's

    def __post_init__(self):
        for name in ("m2c", "im", "reconstructor", "s_ref", "mode_frequency_lod", "mode_variance"):
            value = getattr(self, name)
            if value is not None:
                value = np.array(value)  # its own copy, read only
                value.flags.writeable = False
                object.__setattr__(self, name, value)

    @property
    def num_modes(self) -> int:
        """Calibrated modes (``calibrated_modes`` clamped to the modes that exist)."""
        return int(self.m2c.shape[1])

    def controlled_modes(self, ctrl: ControllerConfig) -> np.ndarray:
        """Indices of the controlled modes: the first N (``num_modes``, clamped to the calibrated
        modes) whose modal gain is nonzero."""
        n_modes = min(ctrl.num_modes, self.num_modes)
        return np.flatnonzero(self.modal_gains(ctrl)[:n_modes] != 0)

    def controlled_mode_gains(self, ctrl: ControllerConfig) -> np.ndarray:
        """Eigenvalues (ascending) of the controlled block of ``pinv(IM) IM`` at unit modal gain:
        rows and columns of :meth:`controlled_modes`, R the first N rows of the (truncated)
        pinv(IM) and IM its first N columns. A principal block of a projector: real, in [0,
        1]; 1 for a mode the reconstruction fully controls, below 1 for a direction that runs at
        that fraction of its loop gain (the truncation of an ill-conditioned IM)."""
        c = self.controlled_modes(ctrl)
        block = self.reconstructor[c] @ self.im[:, c]
        return np.sort(np.linalg.eigvalsh(0.5 * (block + block.T)))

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
        n_modes = min(ctrl.num_modes, self.num_modes)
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
              cfg: CalibrationConfig, key_parts: dict | None = None, aperture: np.ndarray | None = None) -> Calibration:
    """Push-pull calibration (noise-free) of ``cfg.calibrated_modes`` modes of ``cfg.basis``
    (clamped to the modes that exist), cached. ``aperture`` (the pupil's transmission on
    ``pupil_grid``; default the WFS's) is the metric of the KL modes. S_ref is the slopes of a flat
    wavefront (a reference wavefront is the system's, :meth:`e2e.system.AOSystem.with_reference`)."""
    key = calibration_key({"calibration": cfg.model_dump(), **(key_parts or {})})
    path = cache_dir() / f"calibration-{key}.npz"
    if cfg.cache and path.exists():
        try:
            with np.load(path) as data:
                cal = Calibration(data["m2c"], data["im"], data["reconstructor"], data["s_ref"], key,
                                  data["mode_frequency_lod"], str(data["basis"]),
                                  data["mode_variance"] if "mode_variance" in data.files else None)
            log.debug("calibration loaded from %s", path)
            return cal
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # e.g. a truncated file
            log.warning("unreadable calibration cache %s; recalibrating", path)
    from .threads import single_threaded_blas

    with single_threaded_blas():  # the KL modes' eigenvectors (their signs) and the IM's rounding otherwise follow the threads
        cal = _measure(wfs, dm, pupil_grid, diameter_m, cfg, key,
                       wfs.amplitude.ravel() ** 2 if aperture is None else aperture)
    if cfg.cache:
        extra = {} if cal.mode_variance is None else {"mode_variance": cal.mode_variance}
        try:
            atomic_write_npz(path, m2c=cal.m2c, im=cal.im, reconstructor=cal.reconstructor, s_ref=cal.s_ref,
                             mode_frequency_lod=cal.mode_frequency_lod, basis=np.array(cal.basis), **extra)
        except OSError as exc:
            log.warning("cannot write the calibration cache %s: %s", path, exc)
    return cal


def _modes(dm: DeformableMirror, pupil_grid: hcipy.Grid, diameter_m: float, cfg: CalibrationConfig,
           aperture: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """M2C (volts per nm RMS), each mode's spatial frequency (lambda/D) and, for KL, its
    relative turbulence variance."""
    n = int(pupil_grid.shape[0])
    if cfg.basis == "zernike":
        modes = zernike_modes(pupil_grid, cfg.calibrated_modes, diameter_m)
        circle = np.asarray(hcipy.make_circular_aperture(diameter_m)(pupil_grid), dtype=float)
        fit = np.linalg.pinv(dm.influence.astype(float) * circle[:, None], rcond=1e-3) * circle[None, :]
        return fit @ modes * 1e-9 / dm.volts_to_opd_m, mode_frequency_lod(modes, n), None
    commands, variance = kl_modes(dm.influence, aperture, n, diameter_m, cfg.kl_outer_scale_m, cfg.kl_threshold)
    if cfg.calibrated_modes > commands.shape[1]:
        log.info("calibration.calibrated_modes = %d, but the DM makes %d KL modes on the pupil (of %d actuators, "
                 "piston removed): calibrating %d", cfg.calibrated_modes, commands.shape[1], dm.num_actuators,
                 commands.shape[1])
    commands, variance = commands[:, :cfg.calibrated_modes], variance[:cfg.calibrated_modes]
    shapes = dm.influence.astype(float) @ commands * np.asarray(aperture, dtype=float)[:, None]
    return commands * 1e-9 / dm.volts_to_opd_m, mode_frequency_lod(shapes, n), variance


def _measure(wfs: PyramidWFS, dm: DeformableMirror, pupil_grid: hcipy.Grid, diameter_m: float,
             cfg: CalibrationConfig, key: str, aperture: np.ndarray) -> Calibration:
    n = int(pupil_grid.shape[0])
    m2c, frequency, variance = _modes(dm, pupil_grid, diameter_m, cfg, aperture)
    zero = np.zeros((n, n))
    im = np.empty((wfs.num_slopes, m2c.shape[1]))
    for i in range(m2c.shape[1]):
        opd = dm.opd_m(m2c[:, i] * cfg.poke_nm).reshape(n, n)
        im[:, i] = (wfs.measure(zero + opd) - wfs.measure(zero - opd)) / (2 * cfg.poke_nm)
    reconstructor = np.linalg.pinv(im, rcond=cfg.effective_rcond)
    s_ref = wfs.measure(zero)
    return Calibration(m2c, im, reconstructor, s_ref, key, frequency, cfg.basis, variance)
