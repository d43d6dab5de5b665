"""Classic angular differential imaging (ADI) with VIP, and the preparation of its inputs.

* :func:`crop_cube` keeps the region that matters (VIP's ``vip-fft`` rotation costs ~0.3 s per
  256 x 256 frame and ~10 s per 1024 x 1024 frame, so cropping first is what makes ADI fast);
* :func:`median_adi` is ``vip_hci.psfsub.median_sub``: subtract the median frame, derotate,
  median-combine;
* :func:`match_rotation` trims an integrator and a predictor sequence to the same total
  parallactic rotation, as the paper did before comparing them.

Angles are in degrees with VIP's sign convention (FORMATS.md): a companion at position angle
theta (counter-clockwise from +x) sits in frame i at ``theta - angles[i]``.
The star is on VIP's centre pixel: ``(n // 2, n // 2)`` for both odd and even frame sizes.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import PipelineInputError

#: VIP rotation libraries that work end to end here: ``skimage`` fails inside
#: ``contrast_curve`` and ``opencv`` is not installed; ``frame_rotate`` knows no ``ndimage-*``.
SUPPORTED_IMLIB = ("vip-fft",)


def check_cube_angles(cube: np.ndarray, angles: np.ndarray, name: str = "cube") -> None:
    """Raise unless ``cube`` is a finite 3-D cube with exactly one finite angle per frame."""
    if cube.ndim != 3:
        raise PipelineInputError(f"The {name} must be 3-D (frames, y, x), not shape {cube.shape}.")
    angles = np.asarray(angles)
    if angles.ndim != 1 or angles.shape[0] != cube.shape[0]:
        raise PipelineInputError(f"The {name} has {cube.shape[0]} frames but its angle list has "
                                 f"{angles.size} values; they must match one to one.")
    if cube.shape[0] < 2:
        raise PipelineInputError(f"The {name} has {cube.shape[0]} frame; ADI needs at least 2.")
    if not np.all(np.isfinite(angles)):
        raise PipelineInputError(f"The angle list of the {name} contains NaN or infinite values.")
    if not np.all(np.isfinite(cube)):
        raise PipelineInputError(f"The {name} contains NaN or infinite values; mask or "
                                 "interpolate them before processing.")


def centre(size: int) -> int:
    """VIP's centre pixel index of a frame ``size`` px wide (``size // 2``, odd or even)."""
    return size // 2


def max_crop_radius(shape: tuple[int, ...]) -> int:
    """Largest radius r (px) such that a (2r+1)-px crop around VIP's centre fits the frame."""
    ny, nx = shape[-2:]
    return min(min(centre(ny), ny - 1 - centre(ny)), min(centre(nx), nx - 1 - centre(nx)))


def analysis_radius_px(fwhm_px: float, outer_px: float) -> int:
    """Smallest crop radius (px) whose contrast curve reaches ``outer_px``.

    VIP samples separations k x FWHM (k = 1, 2, ...) and stops 2 FWHM inside the frame edge,
    so the frame radius must be at least (ceil(outer / FWHM) + 2) FWHM.
    """
    return int(math.ceil(fwhm_px * (math.ceil(outer_px / fwhm_px) + 2))) + 1


def crop_cube(cube: np.ndarray, radius_px: int | None) -> np.ndarray:
    """Crop a cube (or frame) to ``2 r + 1`` px around VIP's centre; ``None`` or too big: largest.

    The star stays on VIP's centre pixel of the cropped (odd-sized) frame. Returns float64.
    """
    rmax = max_crop_radius(cube.shape)
    r = rmax if radius_px is None else min(int(radius_px), rmax)
    if r < 1:
        raise PipelineInputError(f"The crop radius {radius_px} px leaves no frame to process.")
    cy, cx = centre(cube.shape[-2]), centre(cube.shape[-1])
    return np.array(cube[..., cy - r:cy + r + 1, cx - r:cx + r + 1], dtype=np.float64)


def median_adi(cube: np.ndarray, angles: np.ndarray, *, imlib: str = "vip-fft",
               interpolation: str = "lanczos4", nproc: int = 1) -> np.ndarray:
    """Classic median ADI (``vip_hci.psfsub.median_sub``, full frame): the final 2-D frame.

    Units are those of the cube (e.g. DN per frame).
    """
    import vip_hci as vip

    from .rotation import fast_vip_rotation

    check_cube_angles(cube, angles)
    check_imlib(imlib)
    with fast_vip_rotation():
        return vip.psfsub.median_sub(cube=cube, angle_list=np.asarray(angles, dtype=float),
                                     imlib=imlib, interpolation=interpolation, nproc=nproc,
                                     verbose=False)


def check_imlib(imlib: str) -> None:
    """Raise unless ``imlib`` is a rotation library that works inside VIP's contrast curve."""
    if imlib not in SUPPORTED_IMLIB:
        raise PipelineInputError(f"imlib {imlib!r} is not supported; use one of "
                                 f"{list(SUPPORTED_IMLIB)} (skimage fails inside VIP's "
                                 "contrast_curve, opencv is not installed).")


# --------------------------------------------------------------------------------------------
# parallactic rotation


def total_rotation(angles: np.ndarray) -> float:
    """Total parallactic rotation (deg) of a sequence: max - min of the unwrapped angles."""
    a = np.rad2deg(np.unwrap(np.deg2rad(np.asarray(angles, dtype=float))))
    return float(a.max() - a.min()) if a.size else 0.0


def trim_to_rotation(angles: np.ndarray, rotation_deg: float, keep: str = "first") -> slice:
    """Slice of the longest run of frames (from the start or the end) rotating <= ``rotation_deg``.

    ``keep='first'`` keeps frames 0..k-1, ``keep='last'`` keeps the last k frames. A 1e-6 deg
    tolerance absorbs rounding.
    """
    if keep not in ("first", "last"):
        raise ValueError("keep must be 'first' or 'last'")
    a = np.asarray(angles, dtype=float)
    n = a.size
    seq = a if keep == "first" else a[::-1]
    k = n
    while k > 1 and total_rotation(seq[:k]) > rotation_deg + 1e-6:
        k -= 1
    return slice(0, k) if keep == "first" else slice(n - k, n)


def closest_rotation_count(angles: np.ndarray, rotation_deg: float, keep: str = "first") -> slice:
    """Like :func:`trim_to_rotation` but keeps the run whose rotation is *closest* to the target.

    With discrete frames the rotation cannot match exactly; this picks k or k+1 frames, whichever
    rotates closer to ``rotation_deg``.
    """
    s = trim_to_rotation(angles, rotation_deg, keep)
    a = np.asarray(angles, dtype=float)
    k = s.stop - s.start
    if k == a.size:
        return s
    seq = a if keep == "first" else a[::-1]
    if abs(total_rotation(seq[:k + 1]) - rotation_deg) < abs(total_rotation(seq[:k]) - rotation_deg):
        k += 1
    return slice(0, k) if keep == "first" else slice(a.size - k, a.size)


def match_rotation(angles_int: np.ndarray, angles_pred: np.ndarray) -> tuple[slice, slice]:
    """Slices giving the integrator and predictor sequences the same total rotation.

    The sequence that rotates more is trimmed to the number of frames whose rotation is closest to
    that of the other (:func:`closest_rotation_count`). In a dataset the
    integrator half comes first and the predictor half follows it, so the frames kept are those
    nearest the controller switch: the *last* integrator frames and the *first* predictor frames
    (the paper compares the predictor with the integrator data taken just before it).
    """
    rot_int, rot_pred = total_rotation(angles_int), total_rotation(angles_pred)
    target = min(rot_int, rot_pred)
    s_int = closest_rotation_count(angles_int, target, keep="last")
    s_pred = closest_rotation_count(angles_pred, target, keep="first")
    for name, s in (("integrator", s_int), ("predictor", s_pred)):
        if s.stop - s.start < 2:
            raise PipelineInputError(f"After matching the parallactic rotation ({target:.3g} deg) "
                                     f"the {name} sequence keeps fewer than 2 frames.")
    return s_int, s_pred
