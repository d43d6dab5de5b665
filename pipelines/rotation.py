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


def rotate_fft(array: np.ndarray, angle: float) -> np.ndarray:
    """``vip_hci.preproc.derotation.rotate_fft(array, angle)``, faster (module docstring)."""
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
    rows = np.flatnonzero(np.any(s != 0, axis=1))  # the first shear keeps a zero row zero (VIP pads 4x)
    s[rows] = scipy.fft.ifft(shear_x[rows] * scipy.fft.fft(s[rows], axis=1), axis=1)
    s = scipy.fft.ifft(shear_y * scipy.fft.fft(s, axis=0), axis=0)
    s = scipy.fft.ifft(shear_x * scipy.fft.fft(s, axis=1), axis=1)
    s = np.fft.fftshift(s).real
    if y_ori % 2 or x_ori % 2:
        out = np.zeros((s.shape[0] + 1, s.shape[1] + 1))
        out[:-1, :-1] = s
        return out
    return s


@contextlib.contextmanager
def fast_vip_rotation():
    """Within the block, VIP's ``vip-fft`` rotation is :func:`rotate_fft`."""
    from vip_hci.preproc import derotation

    original = derotation.rotate_fft
    derotation.rotate_fft = rotate_fft
    try:
        yield
    finally:
        derotation.rotate_fft = original
