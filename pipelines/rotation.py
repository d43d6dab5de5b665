"""VIP's FFT rotation (``imlib='vip-fft'``, Larkin et al. 1997: three shears by 1-D Fourier
phase ramps), computed faster, for the many median-ADI reductions of a contrast curve.

``vip_hci.preproc.derotation.rotate_fft`` recomputes its three phase ramps and shifts every
array four times per shear; a contrast curve rotates the same frame sizes by the same angles
hundreds of times (VIP pads each frame 4x first). :func:`rotate_fft` is the same arithmetic with
the ramps cached per (shape, angle) and the shifts folded into them (``fftshift(P x
fftshift(X)) = fftshift(P) x X`` for even sizes, and consecutive shifts cancel), and the first
shear skipped on the rows that are zero (three quarters of them in VIP's padded frames: a row
shear keeps a zero row zero). It agrees with
VIP's to ~1e-13 of the frame's peak (``tests/test_pipelines_adi.py``). :func:`fast_vip_rotation`
puts it in VIP's place for the duration of a ``with`` block, so that VIP's own frame handling
(padding, masks, derotation, median ADI) is unchanged.
"""
from __future__ import annotations

import contextlib
from functools import lru_cache

import numpy as np
import scipy.fft


def _vip_phase(shape: tuple[int, int], arr_ori: np.ndarray, c: float, ax: int) -> np.ndarray:
    """The phase factor of VIP's ``_fft_shear(arr, arr_ori, c, ax)``, exactly as VIP builds it."""
    ax2 = 1 - ax % 2
    sh_freqs = np.fft.fftshift(np.fft.fftfreq(shape[ax2]))
    arr_u = np.tile(sh_freqs, (shape[ax], 1))
    if ax == 1:
        arr_u = arr_u.T
    return np.exp(-2j * np.pi * c * arr_u * arr_ori)


@lru_cache(maxsize=256)
def _ramps(shape: tuple[int, int], orig_shape: tuple[int, int], dangle: float) -> tuple[np.ndarray, np.ndarray]:
    """VIP's x and y shear factors for an even ``shape``, fftshifted on both axes (so that
    ``fftshift(P x fftshift(X)) = P' x X``)."""
    ny, nx = shape
    from vip_hci.var import frame_center

    cy, cx = frame_center(np.empty(orig_shape))
    a = np.tan(np.deg2rad(dangle) / 2)
    b = -np.sin(np.deg2rad(dangle))
    arr_y = np.broadcast_to((np.arange(ny) - cy)[:, None], shape)
    arr_x = np.broadcast_to((np.arange(nx) - cx)[None, :], shape)
    return (np.fft.fftshift(_vip_phase(shape, arr_x, a, 1)), np.fft.fftshift(_vip_phase(shape, arr_y, b, 0)))


def rotate_fft(array: np.ndarray, angle: float, rows: slice | None = None) -> np.ndarray:
    """``vip_hci.preproc.derotation.rotate_fft(array, angle)``, faster (module docstring).

    ``rows``: only these rows of the result are wanted (the others come back as zeros), so the
    last shear, a row-wise transform, runs on them alone (:func:`frame_rotate` keeps the
    original frame's quarter of VIP's 4x padding)."""
    y_ori, x_ori = array.shape
    angle = float(angle)
    while angle < 0:
        angle += 360
    while angle > 360:
        angle -= 360
    if y_ori % 2 == 0 or x_ori % 2 == 0:
        array_in = np.zeros((y_ori + 1, x_ori + 1))
        array_in[:-1, :-1] = array
    else:
        array_in = np.array(array, dtype=float)
    if angle > 45:
        dangle = angle % 90
        if dangle > 45:
            dangle = -(90 - dangle)
        array_in = np.rot90(array_in, int(np.rint(angle / 90)))
    else:
        dangle = angle
    array_in = np.ascontiguousarray(array_in[:-1, :-1])
    shear_x, shear_y = _ramps(array_in.shape, (y_ori, x_ori), float(dangle))
    s = np.fft.fftshift(array_in).astype(complex)
    nonzero = np.flatnonzero(np.any(s != 0, axis=1))  # the first shear keeps a zero row zero (VIP pads 4x)
    s[nonzero] = scipy.fft.ifft(shear_x[nonzero] * scipy.fft.fft(s[nonzero], axis=1), axis=1)
    s = scipy.fft.ifft(shear_y * scipy.fft.fft(s, axis=0), axis=0)
    if rows is None:
        s = np.fft.fftshift(scipy.fft.ifft(shear_x * scipy.fft.fft(s, axis=1), axis=1)).real
    else:  # output row r is row (r + n/2) mod n before the final fftshift (n even)
        ny = s.shape[0]
        out_rows = np.arange(ny)[rows]
        src = (out_rows + ny // 2) % ny
        last = scipy.fft.ifft(shear_x[src] * scipy.fft.fft(s[src], axis=1), axis=1)
        s = np.zeros(s.shape)
        s[out_rows] = np.fft.fftshift(last, axes=1).real
    if y_ori % 2 or x_ori % 2:
        out = np.zeros((s.shape[0] + 1, s.shape[1] + 1))
        out[:-1, :-1] = s
        return out
    return s


def frame_rotate(array, angle, imlib="vip-fft", interpolation="lanczos4", cxy=None, border_mode="constant",
                 mask_val=np.nan, edge_blend=None, interp_zeros=False, ker=1):
    """``vip_hci.preproc.derotation.frame_rotate`` with VIP's arguments; for ``imlib = 'vip-fft'``
    with median ADI's defaults (no custom centre, no edge blending, NaN masks, no zero
    interpolation) VIP's own padding (1.5x with NaN, then 4x with zeros), :func:`rotate_fft` on
    the rows VIP keeps, VIP's crop and mask: the same numbers as VIP's (tests/test_pipelines_adi.py).
    Any other case is VIP's function."""
    from vip_hci.preproc.derotation import frame_pad
    from vip_hci.var import frame_center

    args = (array, angle, imlib, interpolation, cxy, border_mode, mask_val, edge_blend, interp_zeros, ker)
    if (imlib != "vip-fft" or cxy is not None or edge_blend not in (None, "") or interp_zeros
            or not np.isnan(mask_val) or np.ndim(array) != 2):
        return _VIP_FRAME_ROTATE[0](*args)
    array = np.asarray(array)
    cy_ori, cx_ori = frame_center(array)
    y_ori, x_ori = array.shape
    mask_ori = np.where(np.isnan(array))
    new_y, new_x = int(y_ori * 1.5), int(x_ori * 1.5)
    new_y += (y_ori % 2 != new_y % 2)
    new_x += (x_ori % 2 != new_x % 2)
    prep = np.full((new_y, new_x), np.nan)
    cy, cx = frame_center(prep)
    y0_p, y1_p = int(cy - cy_ori), int(cy + cy_ori) + new_y % 2
    x0_p, x1_p = int(cx - cx_ori), int(cx + cx_ori) + new_x % 2
    prep[y0_p:y1_p, x0_p:x1_p] = array
    prep, idx = frame_pad(prep, fac=4 / 1.5, fillwith=0, full_output=True)
    y0, y1, x0, x1 = idx[0] + y0_p, idx[0] + y1_p, idx[2] + x0_p, idx[2] + x1_p
    prep[np.isnan(prep)] = 0
    out = rotate_fft(prep, angle, rows=slice(y0, y1))[y0:y1, x0:x1]
    out[mask_ori] = mask_val
    return out


_VIP_FRAME_ROTATE: list = []  # VIP's frame_rotate while fast_vip_rotation holds its place


@contextlib.contextmanager
def fast_vip_rotation():
    """Within the block, VIP's ``vip-fft`` rotation is :func:`rotate_fft` and its frame rotation
    :func:`frame_rotate` (median ADI derotates through it)."""
    from vip_hci.preproc import derotation

    original = derotation.rotate_fft, derotation.frame_rotate
    if not _VIP_FRAME_ROTATE:
        _VIP_FRAME_ROTATE.append(derotation.frame_rotate)
    derotation.rotate_fft, derotation.frame_rotate = rotate_fft, frame_rotate
    try:
        yield
    finally:
        derotation.rotate_fft, derotation.frame_rotate = original
