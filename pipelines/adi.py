"""Classic angular differential imaging (ADI) with VIP, and the preparation of its inputs.

* :func:`crop_cube` keeps the region that matters (VIP's ``vip-fft`` rotation costs ~0.3 s per
  256 x 256 frame and ~10 s per 1024 x 1024 frame, so cropping first is what makes ADI fast);
* :func:`median_adi` is ``vip_hci.psfsub.median_sub``: subtract the median frame, derotate,
  median-combine;
* :func:`match_rotation` trims an integrator and a predictor sequence to the same number of
  frames and the same total parallactic rotation, as the paper did (for the rotation) before
  comparing them.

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

    from .rotation import fast_vip_rotation, fft_threads

    check_cube_angles(cube, angles)
    check_imlib(imlib)
    with fast_vip_rotation(fft_threads(nproc)):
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


def continuous_deg(angles_deg, previous_deg: float | None = None) -> np.ndarray:
    """Angles (deg) made continuous: each moved by whole turns to within 180 deg of the one before
    it (of ``previous_deg`` for the first, if given), so a sequence through the +-180 deg of a
    transit near the zenith has no jump. Whole turns only: an angle that needs none is returned
    as it is, to the bit. The one unwrapping of parallactic angles in pwfc (the simulator's
    frames, its sky, the pipelines' rotation)."""
    a = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    out = a.copy()
    last = previous_deg
    for i, angle in enumerate(a):
        if last is not None:
            out[i] = angle + 360.0 * np.round((last - angle) / 360.0)
        last = out[i]
    return out


def total_rotation(angles: np.ndarray) -> float:
    """Total parallactic rotation (deg) of a sequence: max - min of the continuous angles."""
    a = continuous_deg(angles)
    return float(a.max() - a.min()) if a.size else 0.0


ROTATION_TOLERANCE = 0.05
"""Two halves are matched when their rotations differ by at most this fraction of the smaller:
5 % of the arc a companion sweeps, i.e. 0.05 FWHM where the rotation spans one FWHM (choice)."""


class _WindowExtrema:
    """Range-extremum tables of a series (a sparse table: level k holds the max and min of every
    run of 2^k values), so that every run of n values has its rotation in O(1)."""

    def __init__(self, u: np.ndarray):
        self.size = u.size
        self.max, self.min = [u], [u]
        while 2 ** len(self.max) <= u.size:
            h = 2 ** (len(self.max) - 1)
            self.max.append(np.maximum(self.max[-1][:-h], self.max[-1][h:]))
            self.min.append(np.minimum(self.min[-1][:-h], self.min[-1][h:]))

    def rotations(self, n: int) -> np.ndarray:
        """max - min of every run of ``n`` values (start 0, 1, ...)."""
        k = int(n).bit_length() - 1
        m, off = self.size - n + 1, n - 2 ** k
        return (np.maximum(self.max[k][:m], self.max[k][off:off + m])
                - np.minimum(self.min[k][:m], self.min[k][off:off + m]))


def _any_match(r_int: np.ndarray, r_pred: np.ndarray) -> bool:
    """Whether some pair rotates alike, |a - b| <= tol x min(a, b) + 1e-9: for each a the
    predictor runs with b in [(a - 1e-9) / (1 + tol), a (1 + tol) + 1e-9], by a sorted search."""
    b = np.sort(r_pred)
    lo = np.searchsorted(b, (r_int - 1e-9) / (1 + ROTATION_TOLERANCE) - 1e-12, side="left")
    hi = np.searchsorted(b, r_int * (1 + ROTATION_TOLERANCE) + 1e-9 + 1e-12, side="right")
    return bool(np.any(hi > lo))


def _best_pair(r_int: np.ndarray, r_pred: np.ndarray) -> tuple[int, int] | None:
    """The runs (i, j) that rotate alike with the least mismatch (to 1e-6 deg), then the nearest
    the switch (the integrator's end, the predictor's start), then the first; None if none. In
    blocks of integrator runs, so that memory stays bounded."""
    m, best = r_pred.size, None
    step = max(1, 4_000_000 // m)
    for i0 in range(0, r_int.size, step):
        ri = r_int[i0:i0 + step]
        diff = np.abs(ri[:, None] - r_pred[None, :])
        ok = diff <= ROTATION_TOLERANCE * np.minimum(ri[:, None], r_pred[None, :]) + 1e-9
        if not ok.any():
            continue
        i, j = np.nonzero(ok)
        i = i + i0
        keys = np.round(diff[i - i0, j], 6), (r_int.size - 1 - i) + j, i * m + j
        k = np.lexsort(keys[::-1])[0]
        candidate = (keys[0][k], keys[1][k], keys[2][k])
        if best is None or candidate < best:
            best = candidate
    return None if best is None else divmod(int(best[2]), m)


def match_rotation(angles_int: np.ndarray, angles_pred: np.ndarray) -> tuple[slice, slice]:
    """Slices giving the integrator and predictor sequences the same number of frames and the same
    total rotation (within ``ROTATION_TOLERANCE``): a median of n frames against a median of n,
    over the same arc (issue 19: 7 against 10 frames biased ln G by -0.14).

    The common count is the largest n for which some run of n consecutive integrator frames and
    some run of n predictor frames rotate alike; among those runs, the pair whose rotations differ
    least, then the nearest the controller switch (the integrator half comes first: its *last*
    frames, the predictor's *first*, as the paper compares the predictor with the integrator data
    taken just before it). A pair that no two runs of 2 frames or more match is refused.
    """
    a_int, a_pred = np.asarray(angles_int, dtype=float), np.asarray(angles_pred, dtype=float)
    ext_int, ext_pred = _WindowExtrema(continuous_deg(a_int)), _WindowExtrema(continuous_deg(a_pred))
    for n in range(min(a_int.size, a_pred.size), 1, -1):
        r_int, r_pred = ext_int.rotations(n), ext_pred.rotations(n)
        if not _any_match(r_int, r_pred):  # a sorted search: O(N log N) per n, not O(N^2)
            continue
        pair = _best_pair(r_int, r_pred)
        if pair is not None:
            i, j = pair
            return slice(i, i + n), slice(j, j + n)
    raise PipelineInputError(
        f"The integrator ({a_int.size} frames, {total_rotation(a_int):.3g} deg) and predictor "
        f"({a_pred.size} frames, {total_rotation(a_pred):.3g} deg) sequences cannot be matched: no two "
        f"runs of the same number of frames (at least 2) rotate within {ROTATION_TOLERANCE:.0%} of each other.")
