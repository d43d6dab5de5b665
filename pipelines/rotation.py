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
import os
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
        array_in = np.asarray(array, dtype=float)
    if angle > 45:
        dangle = angle % 90
        if dangle > 45:
            dangle = -(90 - dangle)
        array_in = np.rot90(array_in, int(np.rint(angle / 90)))
    else:
        dangle = angle
    a = array_in[:-1, :-1]
    ny = a.shape[0]
    shear_x, shear_y = _ramps(a.shape, (y_ori, x_ori), float(dangle))
    w = _FFT_WORKERS[0]
    # the first shear keeps a zero row zero (VIP pads 4x): only the input's nonzero rows, which
    # VIP's fftshift of the whole frame puts at rows (r + n/2) mod n
    nonzero_in = np.flatnonzero(np.any(a != 0, axis=1))
    nonzero = (nonzero_in + ny // 2) % ny
    spec = scipy.fft.fft(np.fft.fftshift(a[nonzero_in], axes=1).astype(complex), axis=1, workers=w, overwrite_x=True)
    spec *= shear_x[nonzero]
    s = np.zeros(a.shape, complex)
    s[nonzero] = scipy.fft.ifft(spec, axis=1, workers=w, overwrite_x=True)
    spec = scipy.fft.fft(s, axis=0, workers=w, overwrite_x=True)
    spec *= shear_y
    s = scipy.fft.ifft(spec, axis=0, workers=w, overwrite_x=True)
    if rows is None:
        s = np.fft.fftshift(scipy.fft.ifft(shear_x * scipy.fft.fft(s, axis=1, workers=w), axis=1, workers=w)).real
    else:  # output row r is row (r + n/2) mod n before the final fftshift (n even)
        ny = s.shape[0]
        out_rows = np.arange(ny)[rows]
        src = (out_rows + ny // 2) % ny
        last = scipy.fft.ifft(shear_x[src] * scipy.fft.fft(s[src], axis=1, workers=w), axis=1, workers=w)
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
    args = (array, angle, imlib, interpolation, cxy, border_mode, mask_val, edge_blend, interp_zeros, ker)
    if (imlib != "vip-fft" or cxy is not None or edge_blend not in (None, "") or interp_zeros
            or not np.isnan(mask_val) or np.ndim(array) != 2):
        return _VIP_FRAME_ROTATE[0](*args)
    array = np.asarray(array)
    mask_ori = np.where(np.isnan(array))
    padded_shape, (y0, y1, x0, x1) = _vip_padding(array.shape)
    prep = np.zeros(padded_shape)  # VIP's NaN margin and zero padding, its NaNs then set to 0
    prep[y0:y1, x0:x1] = np.nan_to_num(array, nan=0.0, posinf=np.inf, neginf=-np.inf)
    out = rotate_fft(prep, angle, rows=slice(y0, y1))[y0:y1, x0:x1]
    out[mask_ori] = mask_val
    return out


@lru_cache(maxsize=64)
def _vip_padding(shape: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int, int, int]]:
    """Where VIP's ``frame_rotate`` (vip-fft) puts a frame of ``shape``: the shape of its padded
    array (1.5x, then 4x with ``frame_pad``) and the frame's rows and columns in it, by VIP's own
    arithmetic on a frame of that shape."""
    from vip_hci.preproc.derotation import frame_pad
    from vip_hci.var import frame_center

    y_ori, x_ori = shape
    cy_ori, cx_ori = frame_center(np.empty(shape))
    new_y, new_x = int(y_ori * 1.5), int(x_ori * 1.5)
    new_y += (y_ori % 2 != new_y % 2)
    new_x += (x_ori % 2 != new_x % 2)
    cy, cx = frame_center(np.empty((new_y, new_x)))
    y0_p, y1_p = int(cy - cy_ori), int(cy + cy_ori) + new_y % 2
    x0_p, x1_p = int(cx - cx_ori), int(cx + cx_ori) + new_x % 2
    padded, idx = frame_pad(np.zeros((new_y, new_x)), fac=4 / 1.5, fillwith=0, full_output=True)
    return padded.shape, (idx[0] + y0_p, idx[0] + y1_p, idx[2] + x0_p, idx[2] + x1_p)


_VIP_FRAME_ROTATE: list = []  # VIP's frame_rotate while fast_vip_rotation holds its place
_FFT_WORKERS = [1]  # threads of each batch of 1-D transforms (pocketfft: the same numbers for any count)


def fft_threads(nproc: int) -> int:
    """FFT threads for a reduction run with VIP's ``nproc`` processes: the cores this process may
    use when VIP runs in one process, else 1 (VIP's own processes then share the cores)."""
    if nproc != 1:
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def fast_vip_rotation(fft_workers: int = 1):
    """Within the block, VIP's ``vip-fft`` rotation is :func:`rotate_fft` and its frame rotation
    :func:`frame_rotate` (median ADI derotates through it), their transforms on ``fft_workers``
    threads (:func:`fft_threads`)."""
    from vip_hci.preproc import derotation

    original = derotation.rotate_fft, derotation.frame_rotate, _FFT_WORKERS[0]
    if not _VIP_FRAME_ROTATE:
        _VIP_FRAME_ROTATE.append(derotation.frame_rotate)
    derotation.rotate_fft, derotation.frame_rotate = rotate_fft, frame_rotate
    _FFT_WORKERS[0] = max(1, int(fft_workers))
    try:
        yield
    finally:
        derotation.rotate_fft, derotation.frame_rotate, _FFT_WORKERS[0] = original
