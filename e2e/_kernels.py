"""Small fused loops (numba) for the hot paths of the fast PyWFS, the DM and the atmosphere; each
is checked in the tests against its plain numpy expression (the ``*_numpy`` functions here, the
dense influence product, the layer-by-layer atmosphere, ``add_tiles_numpy``)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def pupil_field(amplitude, opd, wavenumber, ramp, out):  # pragma: no cover - numba
    """out = amplitude * ramp * exp(i k opd) in complex64 (the pupil field, with the FFT ramp);
    the phase in float32 (its rounding, 1e-7 rad per rad, is below the complex64 field's)."""
    n0, n1 = opd.shape
    k = np.float32(wavenumber)
    for i in range(n0):
        for j in range(n1):
            phase = k * opd[i, j]
            out[i, j] = amplitude[i, j] * ramp[i, j] * (np.cos(phase) + np.complex64(1j) * np.sin(phase))


@njit(cache=True, fastmath=True)
def apply_mask(x, mask):  # pragma: no cover - numba
    """x *= mask, in place (a real mask on a complex array)."""
    for r in range(x.shape[0]):
        for c in range(x.shape[1]):
            x[r, c] = x[r, c] * mask[r, c]


@njit(cache=True, fastmath=True)
def multiply_rows(x, factor, out):  # pragma: no cover - numba
    """out[i, r] = x[i, r] * factor[r]: each row times the vector ``factor`` (a pass's input)."""
    ncols, n = out.shape
    for i in range(ncols):
        for r in range(n):
            out[i, r] = x[i, r] * factor[r]


@njit(cache=True, fastmath=True)
def add_power_runs(y, starts, length, binning, acc):  # pragma: no cover - numba
    """acc[i // b, (k * length + j) // b] += |y[i, starts[k] + j]|^2: one step's intensity on the
    column runs of y, binned b x b (b = 1: not binned); ``length`` is a multiple of b. ``y`` is
    the complex64 array viewed as float32 pairs (re, im), (rows, 2 n), so the sums vectorise.
    With b = 2 the rows are taken in pairs: each output pixel sums its 2 x 2 samples at once."""
    nrows = y.shape[0]
    per_run = length // binning
    if binning == 2:
        for i in range(0, nrows - 1, 2):
            l0, l1 = y[i], y[i + 1]
            target = acc[i // 2]
            for k in range(starts.size):
                s = 2 * starts[k]
                o = k * per_run
                for j in range(per_run):
                    a = s + 4 * j
                    target[o + j] += (l0[a] * l0[a] + l0[a + 1] * l0[a + 1] + l0[a + 2] * l0[a + 2]
                                      + l0[a + 3] * l0[a + 3] + l1[a] * l1[a] + l1[a + 1] * l1[a + 1]
                                      + l1[a + 2] * l1[a + 2] + l1[a + 3] * l1[a + 3])
        return
    for i in range(nrows):
        line = y[i]
        target = acc[i // binning]
        for k in range(starts.size):
            s = 2 * starts[k]
            o = k * per_run
            if binning == 1:
                for j in range(per_run):
                    a = s + 2 * j
                    target[o + j] += line[a] * line[a] + line[a + 1] * line[a + 1]
            else:
                w = 2 * binning
                for j in range(per_run):
                    a = s + w * j
                    total = np.float32(0.0)
                    for d in range(w):
                        total += line[a + d] * line[a + d]
                    target[o + j] += total


@njit(cache=True, fastmath=True)
def ell_matvec(volts, scale, index, value, out):  # pragma: no cover - numba
    """out[i] = scale * sum_k value[i, k] * volts[index[i, k]]: a sparse matrix-vector product
    with a fixed number of entries per row (ELLPACK; padding entries have value 0)."""
    for i in range(index.shape[0]):
        total = np.float32(0.0)
        for k in range(index.shape[1]):
            total += value[i, k] * volts[index[i, k]]
        out[i] = scale * total


@njit(cache=True, fastmath=True)
def cubic_shift_add(screen, row0, col0, wy, wx, weight, out):  # pragma: no cover - numba
    """out += weight * (screen sampled at (row0 + i + fy, col0 + j + fx)), periodic, with the
    4-tap weights wy, wx of the fractional offsets (separable cubic convolution)."""
    ny, nx = screen.shape
    n = out.shape[0]
    tmp = np.empty((n + 3, n), dtype=np.float64)
    c = col0 - 1
    contiguous = 0 <= c and c + n + 3 <= nx  # no wrap-around in x: plain slices, which vectorise
    cols = np.empty(n + 3, dtype=np.int64)
    for j in range(n + 3):
        cols[j] = (c + j) % nx
    for i in range(n + 3):
        row = screen[(row0 - 1 + i) % ny]
        if contiguous:
            for j in range(n):
                tmp[i, j] = (wx[0] * row[c + j] + wx[1] * row[c + j + 1] + wx[2] * row[c + j + 2]
                             + wx[3] * row[c + j + 3])
        else:
            for j in range(n):
                tmp[i, j] = (wx[0] * row[cols[j]] + wx[1] * row[cols[j + 1]] + wx[2] * row[cols[j + 2]]
                             + wx[3] * row[cols[j + 3]])
    w0, w1, w2, w3 = weight * wy[0], weight * wy[1], weight * wy[2], weight * wy[3]
    for i in range(n):
        for j in range(n):
            out[i, j] += w0 * tmp[i, j] + w1 * tmp[i + 1, j] + w2 * tmp[i + 2, j] + w3 * tmp[i + 3, j]


@njit(cache=True, fastmath=True)
def bspline_weights_into(frac, out):  # pragma: no cover - numba
    """Cubic B-spline weights of the samples at offsets -1, 0, 1, 2 for a point at ``frac`` in
    [0, 1) (``atmosphere.bspline_weights``; the samples are B-spline coefficients)."""
    g = 1.0 - frac
    f2, f3 = frac * frac, frac * frac * frac
    out[0] = g * g * g / 6.0
    out[1] = (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0
    out[2] = (-3.0 * f3 + 3.0 * f2 + 3.0 * frac + 1.0) / 6.0
    out[3] = f3 / 6.0


@njit(cache=True, fastmath=True)
def add_layers(screens, row0, col0, frac_row, frac_col, weight, out):  # pragma: no cover - numba
    """out += sum over screens of weight[l] x screen l shifted to (row0 + frac_row, col0 + frac_col)
    (``cubic_shift_add`` with the cubic B-spline weights, for every screen in one call: the
    screens hold B-spline coefficients; screens of weight 0 are skipped)."""
    wy, wx = np.empty(4), np.empty(4)
    for k in range(len(screens)):
        if weight[k] == 0.0:
            continue
        bspline_weights_into(frac_row[k], wy)
        bspline_weights_into(frac_col[k], wx)
        cubic_shift_add(screens[k], row0[k], col0[k], wy, wx, weight[k], out)


@njit(cache=True, fastmath=True)
def _phase_ramp(shift, n, count, signed, out_re, out_im, scale):  # pragma: no cover - numba
    """out[r] = scale exp(2 pi i f_r shift) for r < count, f_r = r / n (``rfftfreq``), minus 1 for
    2 r >= n if ``signed`` (``fftfreq``), by the recurrence z^r (float64: its rounding, ~r 1e-16,
    stays far below float32's)."""
    a = 2.0 * np.pi * shift / n
    z_re, z_im = np.cos(a), np.sin(a)
    w_re, w_im = np.cos(2.0 * np.pi * shift), -np.sin(2.0 * np.pi * shift)  # exp(-2 pi i shift)
    p_re, p_im = scale, 0.0
    for r in range(count):
        if 2 * r < n or not signed:
            out_re[r], out_im[r] = p_re, p_im
        else:
            out_re[r], out_im[r] = p_re * w_re - p_im * w_im, p_re * w_im + p_im * w_re
        p_re, p_im = p_re * z_re - p_im * z_im, p_re * z_im + p_im * z_re


@njit(cache=True, fastmath=True)
def add_tiles(re, im, row0, col0, frac_row, frac_col, weight, acc_re, acc_im):  # pragma: no cover - numba
    """acc += sum over tiles k of weight[k] C_k(f) exp(2 pi i (f_y s_y + f_x s_x)): the half
    spectra C_k (``numpy.fft.rfft2`` layout, (N, N // 2 + 1), real and imaginary parts apart so
    the loops vectorise) of periodic N x N tiles, each translated exactly to the offset
    s = (row0 + frac_row, col0 + frac_col) px (its inverse transform sampled at (s_y + i, s_x + j));
    f_y = fftfreq(N), f_x = rfftfreq(N) (cycles per px). Tiles of weight 0 are skipped."""
    n0, n1 = acc_re.shape
    ey_re, ey_im = np.empty(n0), np.empty(n0)
    ex_re64, ex_im64 = np.empty(n1), np.empty(n1)
    ex_re, ex_im = np.empty(n1, np.float32), np.empty(n1, np.float32)
    for k in range(len(re)):
        w = weight[k]
        if w == 0.0:
            continue
        _phase_ramp(row0[k] + frac_row[k], n0, n0, True, ey_re, ey_im, w)
        _phase_ramp(col0[k] + frac_col[k], n0, n1, False, ex_re64, ex_im64, 1.0)
        for c in range(n1):
            ex_re[c], ex_im[c] = ex_re64[c], ex_im64[c]
        tile_re, tile_im = re[k], im[k]
        for r in range(n0):
            a, b = np.float32(ey_re[r]), np.float32(ey_im[r])
            t_re, t_im, o_re, o_im = tile_re[r], tile_im[r], acc_re[r], acc_im[r]
            for c in range(n1):
                ramp_re = a * ex_re[c] - b * ex_im[c]
                ramp_im = a * ex_im[c] + b * ex_re[c]
                o_re[c] += ramp_re * t_re[c] - ramp_im * t_im[c]
                o_im[c] += ramp_re * t_im[c] + ramp_im * t_re[c]


@njit(cache=True, fastmath=True)
def pack_complex(re, im, scale, out):  # pragma: no cover - numba
    """out = scale (re + i im) (complex64), the input of an inverse FFT."""
    for r in range(re.shape[0]):
        for c in range(re.shape[1]):
            out[r, c] = np.complex64(scale * re[r, c] + 1j * (scale * im[r, c]))


@njit(cache=True)
def frozen_geometry(t, period, velocity, layer_weight, shapes, fade_fraction, row0, col0, frac_row, frac_col,
                    weight, index):  # pragma: no cover - numba
    """Where each frozen screen is sampled at time t, for ``add_layers``: layer i's slots 2i and
    2i + 1 hold its screens j = floor(t / period) and j + 1 (``index[i] = j``); the second fades
    in over the last ``fade_fraction`` of the period, with weights cos and sin of pi u / 2. A
    screen born at (j - fade_fraction) period is sampled at the offset -velocity x its age.
    A layer of infinite period (no wind) keeps screen 0 at the origin."""
    for i in range(period.size):
        p = period[i]
        if not np.isfinite(p):
            index[i] = 0
            for s in range(2):
                k = 2 * i + s
                row0[k], col0[k], frac_row[k], frac_col[k] = 0, 0, 0.0, 0.0
                weight[k] = layer_weight[i] if s == 0 else 0.0
            continue
        j = np.floor(t / p)
        index[i] = np.int64(j)
        u = (t - (j + 1 - fade_fraction) * p) / (fade_fraction * p)
        w1 = 0.0
        w0 = 1.0
        if u >= 0:
            a = 0.5 * np.pi * min(u, 1.0)
            w0, w1 = np.cos(a), np.sin(a)
        for s in range(2):
            k = 2 * i + s
            age = t - (j + s - fade_fraction) * p
            for axis in range(2):
                offset = -velocity[i, axis] * age
                start = np.floor(offset)
                if axis == 0:
                    row0[k] = np.int64(start) % shapes[k, 0]
                    frac_row[k] = offset - start
                else:
                    col0[k] = np.int64(start) % shapes[k, 1]
                    frac_col[k] = offset - start
            weight[k] = layer_weight[i] * (w0 if s == 0 else w1)


# -- references -------------------------------------------------------------------------------
def runs_index(starts, length):
    return (np.asarray(starts)[:, None] + np.arange(length)[None, :]).ravel()


def add_power_runs_numpy(y, starts, length, binning):
    """The reference of add_power_runs, for the complex array y."""
    p = np.abs(y[:, runs_index(starts, length)]) ** 2  # (rows, kept columns)
    m0, m1 = p.shape[0] // binning, p.shape[1] // binning
    return p.reshape(m0, binning, m1, binning).sum(axis=(1, 3))


def add_tiles_numpy(re, im, row0, col0, frac_row, frac_col, weight):
    """The reference of add_tiles: the sum of the translated half spectra (complex128)."""
    n0, n1 = re[0].shape
    fy, fx = np.fft.fftfreq(n0)[:, None], (np.arange(n1) / n0)[None, :]
    total = np.zeros((n0, n1), dtype=complex)
    for k in range(len(re)):
        s = (row0[k] + frac_row[k], col0[k] + frac_col[k])
        total += weight[k] * (re[k] + 1j * im[k].astype(float)) * np.exp(2j * np.pi * (fy * s[0] + fx * s[1]))
    return total
