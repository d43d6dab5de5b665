"""From ADI cubes to contrast curves: one cube, or an integrator/predictor pair with identical settings.

This is the sequence the paper applied (Sec. 5.2): trim both sequences to the same total
parallactic rotation, crop to the region that matters (DM control radius, ~10 lambda/D), median
ADI, throughput-corrected student-t contrast curves, and their ratio (the contrast gain).
The CLI (``pwfc contrast``), ``build_report`` and the notebooks all call these functions.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from . import adi, contrast
from .errors import PipelineInputError

# the settings a user gives, with their command-line option: (field, option, kind, lower bound)
_CHECKS = (("fwhm_px", "--fwhm", float, 0.0), ("pxscale_arcsec", "--pxscale", float, 0.0),
           ("starphot", "--starphot", float, 0.0), ("sigma", "--sigma", float, 0.0),
           ("nbranch", "--nbranch", int, 1), ("fc_snr", "--fc-snr", float, 0.0),
           ("lod_px", "--wavelength/--diameter", float, 0.0), ("outer_lod", "--outer-lod", float, 0.0),
           ("crop_radius_px", "--crop", int, 1), ("nproc", "--nproc", int, 1))


@dataclass
class ContrastSettings:
    """Everything that must be identical between the integrator and predictor processing.

    Units: ``fwhm_px`` px, ``pxscale_arcsec`` arcsec/px, ``starphot`` cube units in a 1-FWHM
    aperture, ``lod_px`` px per lambda/D (None if unknown), ``outer_lod`` lambda/D (crop so the
    curve reaches it), ``crop_radius_px`` px (overrides ``outer_lod``; None: no crop unless
    ``lod_px`` is known). ``fc_snr`` = 10 puts the fake companions near the detection limit:
    median ADI is not linear, and VIP's default 100 overestimates the throughput of faint
    companions (0.92 instead of 0.80 at 3 FWHM on the NACO data).
    """

    fwhm_px: float
    pxscale_arcsec: float
    starphot: float
    sigma: float = 5.0
    nbranch: int = 1
    theta_deg: float = 0.0
    fc_rad_sep: int = 3
    fc_snr: float = 10.0
    inner_rad: int = 1
    lod_px: float | None = None
    outer_lod: float = 10.0
    crop_radius_px: int | None = None
    imlib: str = "vip-fft"
    interpolation: str = "lanczos4"
    nproc: int = 1

    def __post_init__(self):
        """Every number finite and in range, before any work: one sentence naming the setting."""
        for name, option, kind, low in _CHECKS:
            value = getattr(self, name)
            if value is None and name in ("lod_px", "crop_radius_px"):
                continue
            ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
                and np.isfinite(value) and (value >= low if kind is int else value > low) \
                and (kind is float or float(value).is_integer())
            if not ok:
                what = f"an integer >= {low}" if kind is int else "a finite number > 0"
                raise PipelineInputError(f"{name} ({option}) = {value!r} is invalid: it must be {what}.")

    def crop_radius(self) -> int | None:
        """Crop radius (px) around the star, or None for the whole frame."""
        if self.crop_radius_px is not None:
            return int(self.crop_radius_px)
        if self.lod_px:
            return adi.analysis_radius_px(self.fwhm_px, self.outer_lod * self.lod_px)
        return None

    def as_dict(self) -> dict:
        """Plain dict (for JSON provenance)."""
        return asdict(self)


def _curve(cube: np.ndarray, angles: np.ndarray, psf: np.ndarray, s: ContrastSettings,
           transmission: np.ndarray | None) -> contrast.ContrastCurve:
    return contrast.contrast_curve(
        cube, angles, psf, s.fwhm_px, s.pxscale_arcsec, s.starphot, sigma=s.sigma,
        nbranch=s.nbranch, theta_deg=s.theta_deg, inner_rad=s.inner_rad,
        fc_rad_sep=s.fc_rad_sep, fc_snr=s.fc_snr, transmission=transmission, lod_px=s.lod_px,
        imlib=s.imlib, interpolation=s.interpolation, nproc=s.nproc)


def process_single(cube: np.ndarray, angles: np.ndarray, psf: np.ndarray,
                   settings: ContrastSettings, transmission: np.ndarray | None = None
                   ) -> contrast.ContrastCurve:
    """Crop, median ADI and contrast curve of one ADI sequence."""
    adi.check_cube_angles(cube, angles)
    cropped = adi.crop_cube(cube, settings.crop_radius())
    return _curve(cropped, np.asarray(angles, dtype=float), psf, settings, transmission)


def raw_curve(cube: np.ndarray, psf: np.ndarray, s: ContrastSettings,
              transmission: np.ndarray | None = None) -> contrast.ContrastCurve:
    """Without field rotation (daytime, internal source) ADI cannot work: the paper's metric is
    then the raw noise curve, the median over frames of each frame's ring-of-apertures noise
    (sampled every FWHM from 1 FWHM), turned into a 5-sigma contrast with the same student-t
    correction and vortex transmission; no algorithmic throughput (nothing is subtracted). The
    final frame is the median frame."""
    cropped = adi.crop_cube(cube, s.crop_radius())
    sep, noise = contrast.raw_noise_curve(cropped, s.fwhm_px, step_px=s.fwhm_px)
    if transmission is not None:
        trans = np.interp(sep, transmission[0], transmission[1])
    else:
        trans = np.ones_like(sep)
    sigma_t = contrast.student_sigma(sep, s.fwhm_px, s.sigma)
    scale = noise / (np.maximum(trans, 1e-12) * s.starphot)
    return contrast.ContrastCurve(sep, noise, trans, s.sigma * scale, sigma_t * scale, sigma_t,
                                  np.median(cropped, axis=0), s.fwhm_px, s.pxscale_arcsec, s.starphot, s.sigma,
                                  s.lod_px, {"metric": "raw noise curve (no field rotation)"})


@dataclass
class PairResult:
    """Integrator and predictor curves made with identical settings, and their gain."""

    integrator: contrast.ContrastCurve
    predictor: contrast.ContrastCurve
    gain: np.ndarray
    gain_3lod: float
    frames_integrator: slice
    frames_predictor: slice
    rotation_deg: tuple[float, float]


def process_pair(cube_int: np.ndarray, angles_int: np.ndarray, cube_pred: np.ndarray,
                 angles_pred: np.ndarray, psf: np.ndarray, settings: ContrastSettings,
                 transmission: np.ndarray | None = None, match: bool = True) -> PairResult:
    """Both halves with the same rotation (``match``), crop, PSF and settings; gain C_int/C_pred.

    The gain at 3 lambda/D is NaN when lambda/D is unknown or 3 lambda/D is not sampled.
    """
    adi.check_cube_angles(cube_int, angles_int, "integrator cube")
    adi.check_cube_angles(cube_pred, angles_pred, "predictor cube")
    if adi.total_rotation(np.asarray(angles_int)) == 0 and adi.total_rotation(np.asarray(angles_pred)) == 0:
        return _raw_pair(cube_int, cube_pred, psf, settings, transmission)
    s_int, s_pred = (adi.match_rotation(angles_int, angles_pred) if match
                     else (slice(0, len(angles_int)), slice(0, len(angles_pred))))
    radius = min(r for r in (settings.crop_radius(), adi.max_crop_radius(cube_int.shape),
                             adi.max_crop_radius(cube_pred.shape)) if r is not None)
    curves = []
    for cube, angles, sl in ((cube_int, angles_int, s_int), (cube_pred, angles_pred, s_pred)):
        cropped = adi.crop_cube(cube[sl], radius)
        curves.append(_curve(cropped, np.asarray(angles, dtype=float)[sl], psf, settings,
                             transmission))
    gain = contrast.contrast_gain(curves[0], curves[1])
    gain_3 = (contrast.gain_at(curves[0].sep_lod, gain, 3.0) if settings.lod_px
              else float("nan"))
    rot = (adi.total_rotation(np.asarray(angles_int)[s_int]),
           adi.total_rotation(np.asarray(angles_pred)[s_pred]))
    return PairResult(curves[0], curves[1], gain, gain_3, s_int, s_pred, rot)


def _raw_pair(cube_int, cube_pred, psf, settings, transmission) -> PairResult:
    """Both halves by their raw noise curves (no rotation); the gain is the noise ratio."""
    curves = [raw_curve(c, psf, settings, transmission) for c in (cube_int, cube_pred)]
    n = min(len(curves[0].sep_px), len(curves[1].sep_px))
    gain = curves[0].contrast_student[:n] / curves[1].contrast_student[:n]
    gain_3 = contrast.gain_at(curves[0].sep_lod[:n], gain, 3.0) if settings.lod_px else float("nan")
    return PairResult(curves[0], curves[1], gain, gain_3, slice(0, len(cube_int)), slice(0, len(cube_pred)),
                      (0.0, 0.0))


# --------------------------------------------------------------------------------------------
# tables


def single_columns(curve: contrast.ContrastCurve) -> dict[str, np.ndarray]:
    """Columns of ``contrast.csv`` for one cube: separations (px, arcsec, lambda/D when known),
    noise, throughput, Gaussian and student-t contrast."""
    return curve.columns()


def pair_columns(pair: PairResult) -> dict[str, np.ndarray]:
    """Columns of ``contrast.csv`` for a pair (student-t contrasts; ``sep_lod`` only if known),
    followed by the throughputs and the Gaussian contrasts."""
    ci, cp = pair.integrator, pair.predictor
    cols = {"sep_px": ci.sep_px}
    if ci.sep_lod is not None:
        cols["sep_lod"] = ci.sep_lod
    cols.update(sep_arcsec=ci.sep_arcsec, noise_integrator=ci.noise, noise_predictor=cp.noise,
                contrast_integrator=ci.contrast_student, contrast_predictor=cp.contrast_student,
                gain=pair.gain, throughput_integrator=ci.throughput,
                throughput_predictor=cp.throughput,
                contrast_gaussian_integrator=ci.contrast_gaussian,
                contrast_gaussian_predictor=cp.contrast_gaussian)
    return cols


def pair_summary(pair: PairResult, settings: ContrastSettings) -> dict:
    """Provenance and headline numbers of a pair (for JSON)."""
    return {"gain_at_3_lod": pair.gain_3lod,
            "frames_integrator": [pair.frames_integrator.start, pair.frames_integrator.stop],
            "frames_predictor": [pair.frames_predictor.start, pair.frames_predictor.stop],
            "rotation_deg": list(pair.rotation_deg),
            "frame_px": pair.integrator.final_frame.shape[-1],
            "settings": settings.as_dict()}

