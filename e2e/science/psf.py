"""Calibration images of the science camera: off-axis and perfect PSF cutouts, Strehl ratio,
FWHM and the coronagraph's off-axis transmission.

These are the noiseless by-products a reduction needs next to the frames (VIP's ``psf``,
``fwhm``, ``starphot`` and ``transmission``, ``docs/SCIENCE.md``): images of the star through the
same pupil, Lyot stop and pixels as the frames, in DN per frame (the sum of the coadds). Each
function takes the :class:`e2e.science.camera.ScienceCamera`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..telescope import KECK_DIAMETER_M
from .propagation import detector_angles_rad

if TYPE_CHECKING:  # pragma: no cover
    from .camera import ScienceCamera


def psf_size_px(lambda_over_d_px: float) -> int:
    """Default odd side (px) of the PSF cutouts: +-5 lambda/D (``lambda_over_d_px`` in px)."""
    return 2 * int(np.ceil(5 * lambda_over_d_px)) + 1


def cutout(camera: ScienceCamera, residual_opd_m, size_px: int | None, aberrated: bool,
           offset_rad=(0.0, 0.0), coronagraph: bool = False) -> np.ndarray:
    """Noiseless image (e-/s/px, float64 (size, size)) of one source, averaged over OPDs.

    Parameters
    ----------
    camera : ScienceCamera
        Its pupil, optics, pixels and current static aberrations.
    residual_opd_m : ndarray or None
        AO residual OPD(s) (m) on the loop's grid, ``(pupil_grid.size,)`` or
        ``(n, pupil_grid.size)``, averaged over; None: none.
    size_px : int or None
        Odd side (px); None: :func:`psf_size_px`.
    aberrated : bool
        Add the camera's static (NCPA + quasi-static) OPD.
    offset_rad : (float, float)
        Position of the source and of the cutout's centre (rad on the sky, x and y).
    coronagraph : bool
        Through the vortex (True) or only the Lyot stop.
    """
    size = size_px or camera.psf_size_px()
    if size % 2 == 0:
        raise ValueError(f"PSF cutout size must be odd, got {size}")
    tx = detector_angles_rad(size, camera.pixel_rad, offset_rad[0])
    ty = detector_angles_rad(size, camera.pixel_rad, offset_rad[1])
    planes = camera.optics.focal_planes(tx, ty)
    static = camera.static_opd if aberrated else 0.0
    if residual_opd_m is None:
        opds = [np.zeros(camera.grid.shape)]
    else:
        opds = [camera.pupil.resample(o) for o in np.atleast_2d(np.asarray(residual_opd_m, dtype=float))]
    src = [(offset_rad[0], offset_rad[1], 1.0)]
    return sum(camera.optics.image(o + static, planes, coronagraph, src) for o in opds) / len(opds)


def offaxis_psf(camera: ScienceCamera, residual_opd_m=None, size_px: int | None = None) -> np.ndarray:
    """Off-axis (non-coronagraphic) PSF of the star through the same Lyot stop, in DN per frame
    (noiseless, no background), centred on the middle pixel of an odd ``size_px`` cutout.

    Parameters
    ----------
    camera : ScienceCamera
        The camera.
    residual_opd_m : ndarray or None
        AO residual OPD(s) (m) on the loop's grid, ``(pupil_grid.size,)`` or
        ``(n, pupil_grid.size)``, averaged over (e.g. a few snapshots of the loop); None:
        only the static (NCPA + quasi-static) aberrations.
    size_px : int or None
        Odd side (px); None: :func:`psf_size_px`.
    """
    return camera.to_dn_per_frame(cutout(camera, residual_opd_m, size_px, aberrated=True))


def perfect_psf(camera: ScienceCamera, size_px: int | None = None) -> np.ndarray:
    """Diffraction-limited PSF (no aberration at all), same pupil, stop, pixels and units as
    :func:`offaxis_psf` (DN per frame): Strehl = peak(image) / peak(perfect_psf)."""
    return camera.to_dn_per_frame(cutout(camera, None, size_px, aberrated=False))


def strehl(image: np.ndarray, perfect: np.ndarray) -> float:
    """Strehl ratio (dimensionless) of a noiseless non-coronagraphic image of the star: its peak
    over the peak of ``perfect`` (:func:`perfect_psf`), in the same units and with the same total
    flux (e.g. both in DN per frame, no background)."""
    return float(image.max() / perfect.max())


def measure_fwhm_px(camera: ScienceCamera) -> float:
    """FWHM (px) of the diffraction-limited PSF through the stop, from fine cuts along x, y."""
    lod = camera.band.wavelength_m / KECK_DIAMETER_M
    cut = np.linspace(0, 1.2 * lod, 481)
    zero = np.zeros(1)
    flat = np.zeros(camera.grid.shape)
    widths = []
    for tx, ty in ((cut, zero), (zero, cut)):
        img = camera.optics.image(flat, camera.optics.focal_planes(tx, ty), False, [(0.0, 0.0, 1.0)]).ravel()
        half = img[0] / 2
        i = np.nonzero(img < half)[0][0]
        r = np.interp(half, [img[i], img[i - 1]], [cut[i], cut[i - 1]])
        widths.append(2 * r / camera.pixel_rad)
    return float(np.mean(widths))


def transmission_curve(camera: ScienceCamera, n_inner: int = 60, n_outer: int = 20,
                       position_angles_deg=(0.0, 45.0, 90.0, 135.0)) -> np.ndarray:
    """Off-axis transmission of the vortex against separation, VIP's ``transmission`` format.

    VIP 2.1.1's ``contrast_curve`` takes a (2, n) array: row 0 the separation in pixels,
    row 1 the transmission between 0 and 1 (``vip_hci/metrics/contrcurve.py``). It
    interpolates it linearly and, if row 0 does not start at 0 or stops short of the
    half-diagonal of the frame, pads it with (0, 0) and (diagonal, 1) itself; we give it from
    0 to the sub-array's half-diagonal.

    The transmission at separation r is the flux of an off-axis source in a 1-FWHM-diameter
    aperture centred on it, with the vortex, over the same without (both through the Lyot
    stop, no aberration), averaged over ``position_angles_deg``. Beyond 90 % of the pupil
    sampling's alias-free radius the last value is repeated (the vortex is transparent there).

    Parameters
    ----------
    camera : ScienceCamera
        A coronagraphic camera.
    n_inner, n_outer : int
        Separations sampled inside and beyond 10 lambda/D.
    position_angles_deg : sequence of float
        Directions averaged over (deg).

    Returns
    -------
    ndarray, (2, n)
        Separations (px) and transmissions (0 to 1).
    """
    if not camera.coronagraph:
        raise ValueError("transmission_curve needs the coronagraph (science.coronagraph = true)")
    lod = camera.lambda_over_d_px
    r_max = np.ceil(np.sqrt(2) * camera.shape[0] / 2)
    r_alias = 0.9 * camera.grid.shape[0] / 2 * lod
    r_end = min(r_max, r_alias)
    r_mid = min(10 * lod, r_end)
    inner = np.linspace(0, r_mid, n_inner, endpoint=False)
    outer = np.linspace(r_mid, r_end, n_outer) if r_end > r_mid else np.array([r_mid])
    seps = np.concatenate([inner, outer])
    size = 2 * int(np.ceil(camera.fwhm_px)) + 1
    yy, xx = np.mgrid[:size, :size] - size // 2
    aperture = np.hypot(xx, yy) <= camera.fwhm_px / 2
    reference = cutout(camera, None, size, aberrated=False)[aperture].sum()
    trans = []
    for r in seps:
        values = []
        for pa in position_angles_deg:
            off = (r * camera.pixel_rad * np.cos(np.radians(pa)), r * camera.pixel_rad * np.sin(np.radians(pa)))
            values.append(cutout(camera, None, size, False, off, coronagraph=True)[aperture].sum())
        trans.append(np.mean(values) / reference)
    if r_max > seps[-1]:
        seps = np.append(seps, r_max)
        trans.append(trans[-1])
    return np.vstack([seps, np.clip(trans, 0, None)])
