"""Noise curves, 5-sigma contrast curves and contrast gains (VIP based), on plain arrays.

* :func:`noise_curve`: the paper's raw noise curve. At each separation a ring of FWHM-diameter
  circular apertures; the noise is the standard deviation (ddof=0, VIP's choice) of the aperture
  sums (``vip_hci.metrics.noise_per_annulus``). Units: those of the frame (e.g. DN per frame).
* :func:`contrast_curve`: ``vip_hci.metrics.contrast_curve`` with median ADI: ``sigma``-sigma
  (Gaussian false-alarm probability), student-t corrected (Mawet et al. 2014), corrected for the
  algorithmic throughput measured with fake companions, and for the vortex off-axis transmission
  when given. Contrast is relative to ``starphot`` (the star's flux in a 1-FWHM-diameter aperture
  of the off-axis PSF, in the cube's units).
* :func:`contrast_gain`: C_int / C_pred per separation (its value and interval at 3 lambda/D:
  :mod:`pipelines.uncertainty`).

Choices forced by VIP 2.1.1 (see docs/PITFALLS.md):

* ``noise_sep=None`` so that the fake companions are ``fc_rad_sep`` *FWHM* apart (with VIP's
  default ``noise_sep=1`` they are ``fc_rad_sep`` *pixels* apart and overlap). The curve is then
  sampled every FWHM, starting at ``inner_rad`` FWHM.
* ``smooth=False``: VIP's Savitzky-Golay window is ``2 FWHM`` *samples*, which on a curve sampled
  every FWHM would average over ~10 FWHM.
* VIP clips contrasts above 1 (and negative ones) to exactly 1. A curve clipped everywhere means
  ``starphot`` is in the wrong units and raises :class:`PipelineInputError`; isolated clipped
  samples are returned as NaN.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from .adi import check_cube_angles, check_imlib
from .errors import PipelineInputError
from .io import check_psf

#: radians to arcseconds
RAD_TO_ARCSEC = 180.0 / np.pi * 3600.0


def lambda_over_d_px(wavelength_m: float, diameter_m: float, pxscale_arcsec: float) -> float:
    """lambda/D in pixels, for a wavelength (m), a pupil diameter (m) and a scale (arcsec/px)."""
    for name, value in (("wavelength", wavelength_m), ("diameter", diameter_m),
                        ("pixel scale", pxscale_arcsec)):
        if not (np.isfinite(value) and value > 0):
            raise PipelineInputError(f"The {name} must be a positive number, not {value}.")
    return wavelength_m / diameter_m * RAD_TO_ARCSEC / pxscale_arcsec


def separation_axes(sep_px: np.ndarray, pxscale_arcsec: float,
                    lod_px: float | None = None) -> dict[str, np.ndarray]:
    """Separations in px, arcsec and (when ``lod_px`` is known) lambda/D."""
    sep_px = np.asarray(sep_px, dtype=float)
    axes = {"sep_px": sep_px, "sep_arcsec": sep_px * pxscale_arcsec}
    if lod_px:
        axes["sep_lod"] = sep_px / lod_px
    return axes


def student_sigma(sep_px: np.ndarray, fwhm_px: float, sigma: float = 5.0) -> np.ndarray:
    """Student-t corrected threshold at each separation (Mawet et al. 2014, as VIP codes it).

    With n = floor(2 pi r / FWHM) resolution elements in the ring, the threshold giving the same
    false-alarm probability as ``sigma`` Gaussian sigma is ``t_{n-1}^{-1}(Phi(sigma)) sqrt(1+1/n)``.
    """
    n = np.floor(np.asarray(sep_px, dtype=float) / fwhm_px * 2.0 * np.pi)
    return stats.t.ppf(stats.norm.cdf(sigma), n - 1) * np.sqrt(1.0 + 1.0 / n)


# --------------------------------------------------------------------------------------------
# noise curves


def ring_apertures(frame: np.ndarray, fwhm_px: float, step_px: float = 1.0,
                   init_rad_px: float | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """The rings of ``vip_hci.metrics.noise_per_annulus``: at radii ``init_rad_px`` (1 FWHM by
    default) + k ``step_px`` up to 2 steps inside the frame's edge, ``int(2 pi r / FWHM)``
    FWHM-diameter apertures from position angle 0. Returns ``(sep_px, sums)``, ``sums[k]`` the
    aperture sums of ring k (frame units). VIP's noise is ``sums[k].std()`` (ddof 0).

    ``frame`` may be a cube (n, ny, nx): ``sums[k]`` is then (n, apertures), each frame's sums
    on the same apertures. The sums are photutils' exact-overlap weights (its
    ``aperture_photometry``, ``method = "exact"``) applied to every frame at once."""
    data = np.asarray(frame, dtype=float)
    if data.ndim not in (2, 3):
        raise PipelineInputError(f"A noise curve needs a 2-D frame or a cube, not shape {data.shape}.")
    cube = data if data.ndim == 3 else data[None]
    init = fwhm_px if init_rad_px is None else init_rad_px
    seps, sums = [], []
    for rad, apertures in _ring_masks(cube.shape[1:], float(fwhm_px), float(step_px), float(init)):
        ring = np.empty((cube.shape[0], len(apertures)))
        for i, (large, weights) in enumerate(apertures):
            ring[:, i] = np.einsum("nij,ij->n", cube[:, large[0], large[1]], weights)
        sums.append(ring if data.ndim == 3 else ring[0])
        seps.append(rad)
    return np.array(seps), sums


@functools.lru_cache(maxsize=16)
def _ring_masks(shape: tuple[int, int], fwhm_px: float, step_px: float, init_px: float) -> tuple:
    """The rings of :func:`ring_apertures` on a frame of ``shape``: ``(radius, apertures)`` each,
    an aperture its slices into the frame and photutils' exact-overlap weights there. Made once
    per geometry (both halves' curves and every fake-companion pass share them); read only."""
    import vip_hci as vip
    from photutils.aperture import CircularAperture

    cy, cx = vip.var.frame_center(np.empty(shape))
    rings = []
    for k in range(int(np.floor((cy - init_px) / step_px)) - 1):
        rad = abs(init_px + step_px * k)
        n_points = 2 * np.pi * rad / fwhm_px
        t = np.deg2rad(360.0 / n_points * np.arange(int(n_points)))
        xy = np.c_[cx + rad * np.cos(t), cy + rad * np.sin(t)]
        apertures = []
        for mask in CircularAperture(xy, fwhm_px / 2).to_mask(method="exact"):
            large, small = mask.get_overlap_slices(shape)
            weights = mask.data[small]
            weights.flags.writeable = False
            apertures.append((large, weights))
        rings.append((rad, tuple(apertures)))
    return tuple(rings)


def noise_curve(frame: np.ndarray, fwhm_px: float, step_px: float = 1.0,
                init_rad_px: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise per separation of a frame: std of the sums of FWHM-diameter apertures on a ring.

    Returns ``(sep_px, noise, mean)``; ``noise`` and ``mean`` (the mean aperture sum) are in the
    frame's units summed over an aperture, on the rings of :func:`ring_apertures` (those of
    ``vip_hci.metrics.noise_per_annulus``, which gives the same numbers).
    """
    sep, sums = ring_apertures(frame, fwhm_px, step_px, init_rad_px)
    return sep, np.array([s.std() for s in sums]), np.array([s.mean() for s in sums])


def raw_noise_curve(cube: np.ndarray, fwhm_px: float, step_px: float = 1.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median over frames of the per-frame noise curves (the paper's daytime raw noise curves).

    Returns ``(sep_px, noise, frame_noise)`` in the cube's units summed over an aperture,
    ``frame_noise`` (n_frames, n_sep) each frame's curve.
    """
    sep, sums = ring_apertures(np.asarray(cube), fwhm_px, step_px)
    frame_noise = np.array([s.std(axis=1) for s in sums]).T
    return sep, np.median(frame_noise, axis=0), frame_noise


# --------------------------------------------------------------------------------------------
# contrast curves


@dataclass
class ContrastCurve:
    """A contrast curve and what it was made of (all arrays per separation sample).

    ``noise`` is in the cube's units summed over a FWHM aperture, ``throughput`` includes the
    vortex transmission when given, contrasts are dimensionless (NaN where VIP clipped them).
    ``final_frame`` is the median-ADI image without fake companions (cube units). ``ring_sums``
    holds, per sample, the aperture sums the noise is the std of (for the intervals of
    :mod:`pipelines.uncertainty`); ``throughput_branches`` ``(nbranch, m)`` the ADI throughput of
    each branch of fake companions at ``throughput_sep_px`` (vortex transmission excluded).
    """

    sep_px: np.ndarray
    noise: np.ndarray
    throughput: np.ndarray
    contrast_gaussian: np.ndarray
    contrast_student: np.ndarray
    sigma_student: np.ndarray
    final_frame: np.ndarray
    fwhm_px: float
    pxscale_arcsec: float
    starphot: float
    sigma: float
    lod_px: float | None = None
    settings: dict = field(default_factory=dict)
    ring_sums: list = field(default_factory=list)
    throughput_sep_px: np.ndarray | None = None
    throughput_branches: np.ndarray | None = None
    frame_noise: np.ndarray | None = None

    @property
    def sep_arcsec(self) -> np.ndarray:
        """Separations in arcsec."""
        return self.sep_px * self.pxscale_arcsec

    @property
    def sep_lod(self) -> np.ndarray | None:
        """Separations in lambda/D, or None when lambda/D is unknown."""
        return None if not self.lod_px else self.sep_px / self.lod_px

    def columns(self) -> dict[str, np.ndarray]:
        """The curve as named columns (separations, noise, throughput, both contrasts)."""
        cols = separation_axes(self.sep_px, self.pxscale_arcsec, self.lod_px)
        cols.update(noise=self.noise, throughput=self.throughput,
                    contrast_gaussian=self.contrast_gaussian,
                    contrast_student=self.contrast_student, sigma_student=self.sigma_student)
        return cols


def measure_fwhm(psf: np.ndarray) -> float:
    """FWHM (px) of a PSF: mean of the x and y FWHM of a 2-D Gaussian fit (VIP) of its core."""
    import vip_hci as vip

    check_psf(psf)
    psf = np.asarray(psf, dtype=float)
    rough = 2.0 * np.sqrt(np.count_nonzero(psf >= 0.5 * psf.max()) / np.pi)
    size = int(min(min(psf.shape), max(7, 2 * int(1.5 * rough) + 1)))
    size -= 1 - size % 2
    fit = vip.var.fit_2dgaussian(psf, crop=True, cropsize=size, fwhmx=rough, fwhmy=rough,
                                 full_output=True, debug=False)
    fwhm = float(np.mean([fit["fwhm_x"].iloc[0], fit["fwhm_y"].iloc[0]]))
    if not (np.isfinite(fwhm) and 0 < fwhm < psf.shape[0]):
        raise PipelineInputError(f"Could not measure the PSF FWHM (got {fwhm}); give --fwhm.")
    return fwhm


def fc_rad_sep_range(size_px: int, fwhm_px: float) -> tuple[int, int]:
    """VIP's allowed radial spacing (in FWHM) of fake companions for a frame ``size_px`` wide."""
    return 3, int((size_px / 2.0) / fwhm_px) - 1


def n_separations(size_px: int, fwhm_px: float, inner_rad: int = 1) -> int:
    """Number of separations (1 FWHM apart, from ``inner_rad`` FWHM) VIP samples in a frame."""
    return int(np.floor((size_px // 2 - fwhm_px) / fwhm_px)) - 1 - (int(inner_rad) - 1)


def check_contrast_inputs(cube: np.ndarray, angles: np.ndarray, psf: np.ndarray,
                          fwhm_px: float, pxscale_arcsec: float, starphot: float,
                          fc_rad_sep: int, inner_rad: int = 1) -> None:
    """Raise :class:`PipelineInputError` on anything VIP would reject or silently misuse."""
    check_cube_angles(cube, angles)
    check_psf(psf)
    for name, value in (("FWHM (px)", fwhm_px), ("pixel scale (arcsec/px)", pxscale_arcsec),
                        ("starphot", starphot)):
        if not (np.isscalar(value) and np.isfinite(value) and value > 0):
            raise PipelineInputError(f"The {name} must be a positive number, not {value!r}.")
    if int(inner_rad) != inner_rad or inner_rad < 1:
        raise PipelineInputError(f"inner_rad must be a whole number of FWHM >= 1, not {inner_rad}.")
    n_sep = n_separations(cube.shape[-1], fwhm_px, inner_rad)
    if n_sep < 3:
        raise PipelineInputError(
            f"The frame ({cube.shape[-1]} px) holds only {n_sep} separations 1 FWHM "
            f"({fwhm_px:.3g} px) apart; VIP's contrast curve needs 3: crop less.")
    lo, hi = fc_rad_sep_range(cube.shape[-1], fwhm_px)
    if not lo <= fc_rad_sep <= hi:
        raise PipelineInputError(
            f"The frame ({cube.shape[-1]} px) is too small for fake companions {fc_rad_sep} FWHM "
            f"apart at FWHM = {fwhm_px:.3g} px (allowed {lo}..{hi}); crop less or lower the FWHM.")


def contrast_curve(cube: np.ndarray, angles: np.ndarray, psf: np.ndarray, fwhm_px: float,
                   pxscale_arcsec: float, starphot: float, *, sigma: float = 5.0,
                   nbranch: int = 4, theta_deg: float = 0.0, inner_rad: int = 1,
                   fc_rad_sep: int = 3, fc_snr: float = 10.0, fc_iterations: int = 2,
                   noise_step_px: float | None = 1.0,
                   transmission: np.ndarray | None = None, lod_px: float | None = None,
                   imlib: str = "vip-fft", interpolation: str = "lanczos4",
                   nproc: int = 1) -> ContrastCurve:
    """Median-ADI contrast curve of ``cube``, at VIP's resolution.

    ``vip_hci.metrics.contrast_curve`` step by step, with its default sampling (the noise of
    the empty median-ADI frame on a ring every ``noise_step_px`` px from 1 FWHM, None: every
    FWHM), its student-t threshold (Mawet et al. 2014), its order-2 spline of the throughput
    onto the noise samples and order-1 interpolation of the vortex ``transmission`` (2, n)
    (separation px, transmission), and its contrast ``threshold x noise / (throughput x
    starphot)``. Two things differ (:mod:`pipelines.throughput`): the fake companions are
    always 1 FWHM apart in separation (VIP's ``noise_sep=1`` puts them ``fc_rad_sep`` *pixels*
    apart, overlapping), on ``nbranch`` azimuths from ``theta_deg``; and their flux is
    ``fc_snr`` x noise on the first pass, then (``fc_iterations`` = 2) the limit flux of the
    first pass. With ``fc_iterations = 1`` and ``noise_step_px = None`` the curve is VIP's
    ``contrast_curve(noise_sep=None)``. Units: ``cube`` any flux unit, ``angles`` deg (VIP
    convention), ``psf`` odd-sized off-axis PSF (any normalisation), ``fwhm_px``,
    ``pxscale_arcsec``, ``starphot`` the star's flux in a 1-FWHM-diameter aperture in cube units.
    Crop the cube first (:mod:`pipelines.adi`). VIP's rotations run on
    :func:`pipelines.rotation.rotate_fft` (the same to 1e-12, faster; its transforms on the
    process's cores when ``nproc`` is 1).
    """
    from .rotation import fast_vip_rotation, fft_threads

    cube = np.asarray(cube, dtype=float)
    angles = np.asarray(angles, dtype=float)
    check_contrast_inputs(cube, angles, psf, fwhm_px, pxscale_arcsec, starphot, fc_rad_sep,
                          inner_rad)
    check_imlib(imlib)
    with fast_vip_rotation(fft_threads(int(nproc))):
        return _contrast_curve(cube, angles, psf, fwhm_px, pxscale_arcsec, starphot, sigma, nbranch, theta_deg,
                               inner_rad, fc_rad_sep, fc_snr, fc_iterations, noise_step_px, transmission, lod_px,
                               dict(imlib=imlib, interpolation=interpolation, nproc=int(nproc)))


def _contrast_curve(cube, angles, psf, fwhm_px, pxscale_arcsec, starphot, sigma, nbranch, theta_deg, inner_rad,
                    fc_rad_sep, fc_snr, fc_iterations, noise_step_px, transmission, lod_px, adi_kw) -> ContrastCurve:
    """:func:`contrast_curve` once its inputs are checked."""
    import vip_hci as vip
    from scipy.interpolate import InterpolatedUnivariateSpline

    from . import throughput as thr

    frame_nofc = vip.psfsub.median_sub(cube=cube, angle_list=angles, fwhm=fwhm_px, verbose=False, **adi_kw)
    fc_sep, fc_sums = ring_apertures(frame_nofc, fwhm_px, fwhm_px)
    fc_sep, fc_sums = fc_sep[inner_rad - 1:], fc_sums[inner_rad - 1:]
    fc_noise = np.array([s.std() for s in fc_sums])
    branches = thr.limit_throughput(
        cube, angles, thr.template(psf, fwhm_px), fwhm_px, fc_sep, fc_noise, frame_nofc,
        student_sigma(fc_sep, fwhm_px, sigma), fc_snr=fc_snr, iterations=int(fc_iterations),
        nbranch=int(nbranch), theta_deg=float(theta_deg), fc_rad_sep=int(fc_rad_sep), adi_kw=adi_kw)
    mean_thr = np.mean(branches, axis=0)
    if noise_step_px is None:
        sep, sums = fc_sep, fc_sums
    else:
        sep, sums = ring_apertures(frame_nofc, fwhm_px, noise_step_px)
        keep = _vip_sample_range(sep, cube.shape[-1], fwhm_px)
        sep, sums = sep[keep], [sums[i] for i in np.flatnonzero(keep)]
    noise = np.array([s.std() for s in sums])
    # beyond the last throughput sample (< 1 FWHM) the throughput is held at its last value
    through = InterpolatedUnivariateSpline(fc_sep, mean_thr, k=2, ext=3)(sep) if len(fc_sep) > 2 else mean_thr
    if transmission is not None:
        trans_r, trans_t = _vip_transmission(np.asarray(transmission, dtype=float), cube.shape[-1])
        through = through * InterpolatedUnivariateSpline(trans_r, trans_t, k=1)(sep)
    sigma_t = student_sigma(sep, fwhm_px, sigma)
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero throughput is no detection: NaN
        gauss = clipped_to_nan(sigma * noise / through / float(starphot))
        student = clipped_to_nan(sigma_t * noise / through / float(starphot))
    if np.all(np.isnan(student)):
        raise PipelineInputError(
            f"Every contrast value hit VIP's clip at 1: starphot = {starphot:g} is probably not "
            "the star's flux in the cube's units (DN per frame summed in a 1-FWHM aperture).")
    settings = dict(sigma=sigma, nbranch=nbranch, theta_deg=theta_deg, inner_rad=inner_rad,
                    fc_rad_sep=fc_rad_sep, fc_snr=fc_snr, fc_iterations=fc_iterations,
                    noise_step_px=noise_step_px, imlib=adi_kw["imlib"], interpolation=adi_kw["interpolation"],
                    transmission=transmission is not None, n_frames=int(cube.shape[0]),
                    frame_px=int(cube.shape[-1]))
    return ContrastCurve(sep_px=np.asarray(sep, dtype=float), noise=noise, throughput=np.asarray(through),
                         contrast_gaussian=gauss, contrast_student=student, sigma_student=sigma_t,
                         final_frame=np.asarray(frame_nofc), fwhm_px=float(fwhm_px),
                         pxscale_arcsec=float(pxscale_arcsec), starphot=float(starphot),
                         sigma=float(sigma), lod_px=lod_px, settings=settings, ring_sums=list(sums),
                         throughput_sep_px=fc_sep, throughput_branches=branches)


def _vip_sample_range(sep: np.ndarray, size_px: int, fwhm_px: float) -> np.ndarray:
    """The noise samples VIP's contrast curve keeps: up to FWHM/2 inside the frame's edge
    (radii compared as integers)."""
    r = sep.astype(int)
    top = min(int(r.max()), int((size_px - 1) // 2 - fwhm_px / 2))
    while not np.any(r == top):
        top -= 1
    return np.arange(len(sep)) <= np.flatnonzero(r == top)[0]


def _vip_transmission(transmission: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """VIP's padding of a (2, n) transmission curve: a 0 at radius 0 and a 1 at the frame's
    diagonal when missing."""
    if transmission.ndim != 2 or transmission.shape[0] != 2:
        raise PipelineInputError(f"The transmission must be (2, n) (separation px, value), not {transmission.shape}.")
    r, t = list(transmission[0]), list(transmission[1])
    if r[0] != 0:
        r, t = [0.0] + r, [0.0] + t
    if r[-1] < np.sqrt(2) * size_px / 2.0:
        r, t = r + [np.sqrt(2) * size_px], t + [1.0]
    return np.array(r), np.array(t)


def clipped_to_nan(contrast: np.ndarray) -> np.ndarray:
    """Where VIP would clip a contrast to exactly 1 (above 1 or below 0), NaN (meaningless)."""
    out = np.array(contrast, dtype=float)
    out[(out < 0.0) | (out >= 1.0)] = np.nan
    return out


# --------------------------------------------------------------------------------------------
# contrast gain


def contrast_gain(curve_int: ContrastCurve, curve_pred: ContrastCurve,
                  which: str = "student") -> np.ndarray:
    """C_int / C_pred at each separation (> 1: the predictor reaches deeper contrast).

    Both curves must come from identical settings (same separations).
    """
    if curve_int.sep_px.shape != curve_pred.sep_px.shape or not np.allclose(
            curve_int.sep_px, curve_pred.sep_px):
        raise PipelineInputError("The integrator and predictor contrast curves have different "
                                 "separations; process both with identical settings and crop.")
    attr = "contrast_student" if which == "student" else "contrast_gaussian"
    return getattr(curve_int, attr) / getattr(curve_pred, attr)


# --------------------------------------------------------------------------------------------
# companions


def companion_xy(frame_size: int, sep_px: float, theta_deg: float) -> tuple[float, float]:
    """(x, y) pixel position of a companion at ``sep_px`` and position angle ``theta_deg``
    (ccw from +x) around VIP's centre pixel of a ``frame_size``-px frame."""
    c = frame_size // 2
    t = np.deg2rad(theta_deg)
    return c + sep_px * np.cos(t), c + sep_px * np.sin(t)


def starphot(psf: np.ndarray, fwhm_px: float) -> float:
    """The star's flux in a FWHM-diameter aperture centred on VIP's centre pixel of the off-axis
    ``psf`` (VIP's ``starphot`` convention, ``vip.metrics.aperture_flux``), in the PSF's units.
    The one definition of ``starphot`` for the simulator and the pipelines."""
    import vip_hci as vip

    c = np.asarray(psf).shape[-1] // 2
    return float(vip.metrics.aperture_flux(np.asarray(psf, dtype=float), [c], [c], fwhm_px)[0])


def snr_at(frame: np.ndarray, xy: tuple[float, float], fwhm_px: float) -> float:
    """S/N of a FWHM aperture at ``xy`` against the other apertures of its ring (Mawet 2014)."""
    import vip_hci as vip

    return float(vip.metrics.snr(np.asarray(frame, dtype=float), (float(xy[0]), float(xy[1])),
                                 fwhm_px))
