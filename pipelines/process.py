"""From ADI cubes to contrast curves: one cube, or an integrator/predictor pair with identical settings.

This is the sequence the paper applied (Sec. 5.2): trim both sequences to the same total
parallactic rotation, crop to the region that matters (DM control radius, ~10 lambda/D), median
ADI, throughput-corrected student-t contrast curves, and their ratio (the contrast gain).
The CLI (``pwfc contrast``), ``build_report`` and the notebooks all call these functions.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace

import numpy as np

from . import adi, contrast, io, uncertainty
from .errors import PipelineInputError

# the settings a user gives, with their command-line option: (field, option, kind, lower bound,
# upper bound); a float lies in (low, high], an integer in [low, high]. The upper bounds are where
# the work would exhaust memory or processes, hang, or give inf (choices, docs/SOURCES.md): a
# FWHM of at most 1 px leaves VIP's apertures without pixels (1e-300 hung), 7 sigma is the most
# whose Gaussian CDF a float resolves (Phi(8.3) = 1), nproc above the cores forks as many
# processes (1e18 exhausted the memory), 36 branches at 10 deg are as many as fit apart; lambda/D
# of 0.5 px or less is below the smallest FWHM.
_CHECKS = (("fwhm_px", "--fwhm", float, 1.0, 1000.0), ("pxscale_arcsec", "--pxscale", float, 0.0, 10.0),
           ("starphot", "--starphot", float, 0.0, 1e300), ("sigma", "--sigma", float, 0.0, 7.0),
           ("nbranch", "--nbranch", int, 1, 36), ("fc_snr", "--fc-snr", float, 0.0, 1e4),
           ("lod_px", "--wavelength/--diameter", float, 0.5, 1000.0), ("outer_lod", "--outer-lod", float, 0.0, 1000.0),
           ("crop_radius_px", "--crop", int, 1, 100_000), ("nproc", "--nproc", int, 1, os.cpu_count() or 1),
           ("fc_iterations", "--fc-iterations", int, 1, 10), ("noise_step_px", "--noise-step", float, 0.0, 1000.0))

#: the separation range (lambda/D) of the mean log-gain, and the gain's headline separation
GAIN_RANGE_LOD, GAIN_AT_LOD = (3.0, 7.0), 3.0
#: contrast.csv flags: fake companions that move less than this along their arc (FWHM), or an
#: ADI throughput below this, make the curve there unreliable (choice)
MIN_ARC_FWHM, MIN_THROUGHPUT = 1.5, 0.3
#: the raw-noise (no ADI) gain is reported beside the ADI gain inside this separation (lambda/D)
RAW_GAIN_INSIDE_LOD = 4.0


@dataclass
class ContrastSettings:
    """Everything that must be identical between the integrator and predictor processing.

    Units: ``fwhm_px`` px, ``pxscale_arcsec`` arcsec/px, ``starphot`` cube units in a 1-FWHM
    aperture, ``lod_px`` px per lambda/D (None if unknown), ``outer_lod`` lambda/D (crop so the
    curve reaches it), ``crop_radius_px`` px (overrides ``outer_lod``; None: no crop unless
    ``lod_px`` is known). Noise every ``noise_step_px`` px (VIP's resolution; None: every FWHM);
    throughput from ``nbranch`` azimuths of fake companions injected at ``fc_snr`` x noise,
    then (``fc_iterations`` = 2) at the detection limit that pass implies: median ADI is not
    linear, and VIP's fixed 100 x noise overestimates the throughput of faint companions
    (0.92 instead of 0.80 at 3 FWHM on the NACO data).
    """

    fwhm_px: float
    pxscale_arcsec: float
    starphot: float
    sigma: float = 5.0
    nbranch: int = 4
    theta_deg: float = 0.0
    fc_rad_sep: int = 3
    fc_snr: float = 10.0
    fc_iterations: int = 2
    noise_step_px: float | None = 1.0
    inner_rad: int = 1
    lod_px: float | None = None
    outer_lod: float = 10.0
    crop_radius_px: int | None = None
    imlib: str = "vip-fft"
    interpolation: str = "lanczos4"
    nproc: int = 1

    def __post_init__(self):
        """Every number finite and in range, before any work: one sentence naming the setting."""
        for name, option, kind, low, high in _CHECKS:
            value = getattr(self, name)
            if value is None and name in ("lod_px", "crop_radius_px", "noise_step_px"):
                continue
            ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
                and np.isfinite(value) and (low <= value <= high if kind is int else low < value <= high) \
                and (kind is float or float(value).is_integer())
            if not ok:
                what = (f"an integer from {low} to {high}" if kind is int
                        else f"a number above {low:g} and at most {high:g}")
                error = PipelineInputError(f"{name} ({option}) = {value!r} is invalid: it must be {what}.")
                error.setting = name  # which setting, for a caller that knows where each came from
                raise error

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
        fc_rad_sep=s.fc_rad_sep, fc_snr=s.fc_snr, fc_iterations=s.fc_iterations,
        noise_step_px=s.noise_step_px, transmission=transmission, lod_px=s.lod_px,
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
    (sampled like the ADI curves, from 1 FWHM), turned into a 5-sigma contrast with the same
    student-t correction and vortex transmission; no algorithmic throughput (nothing is
    subtracted). The final frame is the median frame."""
    cropped = adi.crop_cube(cube, s.crop_radius())
    sep, noise, frame_noise = contrast.raw_noise_curve(cropped, s.fwhm_px, step_px=s.noise_step_px or s.fwhm_px)
    if transmission is not None:
        trans = np.interp(sep, transmission[0], transmission[1])
    else:
        trans = np.ones_like(sep)
    sigma_t = contrast.student_sigma(sep, s.fwhm_px, s.sigma)
    scale = noise / (np.maximum(trans, 1e-12) * s.starphot)
    return contrast.ContrastCurve(sep, noise, trans, s.sigma * scale, sigma_t * scale, sigma_t,
                                  np.median(cropped, axis=0), s.fwhm_px, s.pxscale_arcsec, s.starphot, s.sigma,
                                  s.lod_px, {"metric": "raw noise curve (no field rotation)"},
                                  frame_noise=frame_noise)


@dataclass
class PairResult:
    """Integrator and predictor curves made with identical settings, their gain and what the
    gain is worth: ``log_gain_cov`` the covariance of ln(gain) between separation samples
    (:mod:`pipelines.uncertainty`), ``gain_3lod_estimate`` and ``log_gain_range`` (mean ln gain
    over 3-7 lambda/D) with their errors (NaN when lambda/D is unknown), ``gain_raw`` the
    ratio of the raw (no ADI) noise curves, ``rotation_arc_fwhm`` the arc a companion moves
    across the shorter half (FWHM) and ``adi_throughput`` the smaller of the two halves'."""

    integrator: contrast.ContrastCurve
    predictor: contrast.ContrastCurve
    gain: np.ndarray
    gain_3lod: float
    frames_integrator: slice
    frames_predictor: slice
    rotation_deg: tuple[float, float]
    log_gain_cov: np.ndarray | None = None
    gain_3lod_estimate: uncertainty.Estimate | None = None
    log_gain_range: uncertainty.Estimate | None = None
    gain_raw: np.ndarray | None = None
    rotation_arc_fwhm: np.ndarray | None = None
    adi_throughput: np.ndarray | None = None

    def gain_band(self, level: float = 0.68) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample interval of the gain at ``level`` (normal in ln gain)."""
        sd = np.sqrt(np.diag(self.log_gain_cov)) if self.log_gain_cov is not None else np.full(len(self.gain), np.nan)
        q = uncertainty.quantile(level)
        return self.gain * np.exp(-q * sd), self.gain * np.exp(q * sd)


def process_pair(cube_int: np.ndarray, angles_int: np.ndarray, cube_pred: np.ndarray,
                 angles_pred: np.ndarray, psf: np.ndarray, settings: ContrastSettings,
                 transmission: np.ndarray | None = None, match: bool = True,
                 psf_pred: np.ndarray | None = None) -> PairResult:
    """Both halves with the same rotation (``match``), crop and settings; gain C_int/C_pred
    with its intervals, the raw-noise gain, and the rotation and throughput flags.

    ``psf`` is the off-axis PSF of the integrator half, ``psf_pred`` the predictor's (default
    ``psf``): each half's fake companions are injected with its own PSF, and its contrast is
    normalised by that PSF's flux in a FWHM aperture (``settings.starphot`` x
    starphot(psf_pred) / starphot(psf)), as a real companion would appear in it.

    The gain at 3 lambda/D is NaN when lambda/D is unknown or 3 lambda/D is not sampled.
    """
    adi.check_cube_angles(cube_int, angles_int, "integrator cube")
    adi.check_cube_angles(cube_pred, angles_pred, "predictor cube")
    psfs, per_half = _half_psfs(psf, psf_pred, settings)
    if adi.total_rotation(np.asarray(angles_int)) == 0 and adi.total_rotation(np.asarray(angles_pred)) == 0:
        return _raw_pair(cube_int, cube_pred, psfs, per_half, settings, transmission)
    s_int, s_pred = (adi.match_rotation(angles_int, angles_pred) if match
                     else (slice(0, len(angles_int)), slice(0, len(angles_pred))))
    radius = min(r for r in (settings.crop_radius(), adi.max_crop_radius(cube_int.shape),
                             adi.max_crop_radius(cube_pred.shape)) if r is not None)
    curves, raws = [], []
    for cube, angles, sl, half_psf, half_settings in ((cube_int, angles_int, s_int, psfs[0], per_half[0]),
                                                      (cube_pred, angles_pred, s_pred, psfs[1], per_half[1])):
        cropped = adi.crop_cube(cube[sl], radius)
        curves.append(_curve(cropped, np.asarray(angles, dtype=float)[sl], half_psf, half_settings,
                             transmission))
        raws.append(contrast.raw_noise_curve(cropped, settings.fwhm_px, settings.noise_step_px or settings.fwhm_px))
    gain = contrast.contrast_gain(curves[0], curves[1])
    cov = uncertainty.log_gain_covariance(curves[0], curves[1])
    rot = (adi.total_rotation(np.asarray(angles_int)[s_int]),
           adi.total_rotation(np.asarray(angles_pred)[s_pred]))
    sep = curves[0].sep_px
    raw_int, raw_pred = (np.interp(sep, r[0], r[1]) for r in raws)
    adi_thr = np.minimum(*(np.interp(sep, c.throughput_sep_px, c.throughput_branches.mean(axis=0)) for c in curves))
    pair = PairResult(curves[0], curves[1], gain, float("nan"), s_int, s_pred, rot, cov,
                      gain_raw=raw_int / raw_pred, rotation_arc_fwhm=np.deg2rad(min(rot)) * sep / settings.fwhm_px,
                      adi_throughput=adi_thr)
    return _with_estimates(pair, settings)


def _with_estimates(pair: PairResult, settings: ContrastSettings) -> PairResult:
    """The gain at 3 lambda/D and the mean log-gain over 3-7 lambda/D, with their errors."""
    nan = uncertainty.Estimate(float("nan"), float("nan"))
    if not settings.lod_px:
        pair.gain_3lod_estimate = pair.log_gain_range = nan
        return pair
    with np.errstate(divide="ignore", invalid="ignore"):
        log_gain = np.log(pair.gain)
    sep_lod = pair.integrator.sep_px[:len(pair.gain)] / settings.lod_px
    pair.gain_3lod_estimate = uncertainty.at_separation(sep_lod, log_gain, pair.log_gain_cov, GAIN_AT_LOD)
    pair.log_gain_range = uncertainty.over_range(sep_lod, log_gain, pair.log_gain_cov, *GAIN_RANGE_LOD)
    pair.gain_3lod = float(np.exp(pair.gain_3lod_estimate.log))
    return pair


def _half_psfs(psf, psf_pred, settings: ContrastSettings):
    """Each half's PSF and settings (the predictor's starphot scaled by its PSF's)."""
    if psf_pred is None:
        return (psf, psf), (settings, settings)
    io.check_psf(np.asarray(psf_pred), "of the predictor")
    scale = contrast.starphot(psf_pred, settings.fwhm_px) / contrast.starphot(psf, settings.fwhm_px)
    return (psf, psf_pred), (settings, replace(settings, starphot=settings.starphot * scale))


def _raw_pair(cube_int, cube_pred, psfs, per_half, settings, transmission) -> PairResult:
    """Both halves by their raw noise curves (no rotation); the gain is the noise ratio, its
    covariance between samples from the frame-to-frame scatter of the per-frame curves
    (pi/2 / n: the variance of a median)."""
    curves = [raw_curve(c, p, s, transmission) for c, p, s in zip((cube_int, cube_pred), psfs, per_half)]
    n = min(len(curves[0].sep_px), len(curves[1].sep_px))
    gain = curves[0].contrast_student[:n] / curves[1].contrast_student[:n]
    logs = [np.log(np.maximum(c.frame_noise[:, :n], 1e-300)) for c in curves]
    if len(logs[0]) == len(logs[1]) and len(logs[0]) > 1:  # frame by frame (common quasi-statics)
        cov = np.pi / 2 * np.atleast_2d(np.cov(logs[0] - logs[1], rowvar=False)) / len(logs[0])
    else:
        cov = sum(np.pi / 2 * np.atleast_2d(np.cov(lg, rowvar=False)) / len(lg) if len(lg) > 1
                  else np.full((n, n), np.nan) for lg in logs)
    pair = PairResult(curves[0], curves[1], gain, float("nan"), slice(0, len(cube_int)), slice(0, len(cube_pred)),
                      (0.0, 0.0), cov, gain_raw=gain.copy())
    return _with_estimates(pair, settings)


# --------------------------------------------------------------------------------------------
# tables


def single_columns(curve: contrast.ContrastCurve) -> dict[str, np.ndarray]:
    """Columns of ``contrast.csv`` for one cube: separations (px, arcsec, lambda/D when known),
    noise, throughput, Gaussian and student-t contrast."""
    return curve.columns()


def pair_columns(pair: PairResult) -> dict[str, np.ndarray]:
    """Columns of ``contrast.csv`` for a pair (student-t contrasts; ``sep_lod`` only if known):
    the gain with its 68 % band (``gain_lo``, ``gain_hi``), the raw-noise gain, the flags
    (``flag_rotation``: the companion's arc below 1.5 FWHM; ``flag_throughput``: ADI throughput
    below 0.3), then the throughputs and the Gaussian contrasts."""
    ci, cp = pair.integrator, pair.predictor
    n = len(pair.gain)
    cols = {"sep_px": ci.sep_px[:n]}
    if ci.sep_lod is not None:
        cols["sep_lod"] = ci.sep_lod[:n]
    lo, hi = pair.gain_band(0.68)
    cols.update(sep_arcsec=ci.sep_arcsec[:n], noise_integrator=ci.noise[:n], noise_predictor=cp.noise[:n],
                contrast_integrator=ci.contrast_student[:n], contrast_predictor=cp.contrast_student[:n],
                gain=pair.gain, gain_lo=lo, gain_hi=hi, gain_raw=pair.gain_raw,
                flag_rotation=(pair.rotation_arc_fwhm < MIN_ARC_FWHM).astype(int)
                if pair.rotation_arc_fwhm is not None else np.zeros(n, int),
                flag_throughput=(pair.adi_throughput < MIN_THROUGHPUT).astype(int)
                if pair.adi_throughput is not None else np.zeros(n, int),
                throughput_integrator=ci.throughput[:n], throughput_predictor=cp.throughput[:n],
                contrast_gaussian_integrator=ci.contrast_gaussian[:n],
                contrast_gaussian_predictor=cp.contrast_gaussian[:n])
    cols.update({k: np.full(n, v) for k, v in halves_used(pair).items()})
    return cols


def halves_used(pair: PairResult) -> dict:
    """Frames and total rotation (deg) of each half that the curves use (after
    :func:`pipelines.adi.match_rotation`): ``frames_int``, ``frames_pred``,
    ``rotation_int_deg``, ``rotation_pred_deg``."""
    s_int, s_pred = pair.frames_integrator, pair.frames_predictor
    return {"frames_int": s_int.stop - s_int.start, "frames_pred": s_pred.stop - s_pred.start,
            "rotation_int_deg": float(pair.rotation_deg[0]), "rotation_pred_deg": float(pair.rotation_deg[1])}


def gain_summary(pair: PairResult) -> dict:
    """The headline gains with their intervals (JSON-ready): ``contrast_gain_3lod`` with
    ``_lo``/``_hi`` (68 %) and ``_lo95``/``_hi95``; ``log_gain_3_7lod`` (natural log of the mean
    gain over 3-7 lambda/D) likewise; the raw-noise gain inside 4 lambda/D beside the ADI one."""
    out = {}
    for key, est, fmt in (("contrast_gain_3lod", pair.gain_3lod_estimate, "gain"),
                          ("log_gain_3_7lod", pair.log_gain_range, "log")):
        est = est or uncertainty.Estimate(float("nan"), float("nan"))
        d = est.as_gain() if fmt == "gain" else est.as_log()
        out[key] = d[fmt]
        out[f"{key}_lo"], out[f"{key}_hi"] = d[f"{fmt}_lo68"], d[f"{fmt}_hi68"]
        out[f"{key}_lo95"], out[f"{key}_hi95"] = d[f"{fmt}_lo95"], d[f"{fmt}_hi95"]
        out[f"{key}_sd_log"] = est.sd
    out.update(halves_used(pair))
    lod = pair.integrator.sep_lod
    if lod is not None and pair.gain_raw is not None:
        inner = lod[:len(pair.gain)] <= RAW_GAIN_INSIDE_LOD
        with np.errstate(divide="ignore", invalid="ignore"):
            out["raw_gain_inside_4lod"] = float(np.exp(np.nanmean(np.log(pair.gain_raw[inner])))) if inner.any() else None
            out["adi_gain_inside_4lod"] = float(np.exp(np.nanmean(np.log(pair.gain[inner])))) if inner.any() else None
    return out


def pair_summary(pair: PairResult, settings: ContrastSettings) -> dict:
    """Provenance and headline numbers of a pair (for JSON)."""
    out = {"gain_at_3_lod": pair.gain_3lod}
    out.update(gain_summary(pair))
    out.update({"frames_integrator": [pair.frames_integrator.start, pair.frames_integrator.stop],
                "frames_predictor": [pair.frames_predictor.start, pair.frames_predictor.stop],
                "rotation_deg": list(pair.rotation_deg),
                "frame_px": pair.integrator.final_frame.shape[-1],
                "throughput_uncertainty": "between branches" if settings.nbranch > 1
                else "not estimated (nbranch = 1)",
                "settings": settings.as_dict()})
    return out
