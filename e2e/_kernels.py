"""Small fused loops (numba) for the hot paths of the fast PyWFS, the DM and the atmosphere; each
is checked in the tests against its plain numpy expression (the ``*_numpy`` functions here, the
dense influence product, the layer-by-layer atmosphere)."""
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
def cubic_weights_into(frac, out):  # pragma: no cover - numba
    """Catmull-Rom weights of the samples at offsets -1, 0, 1, 2 (``atmosphere.cubic_weights``)."""
    f2, f3 = frac * frac, frac * frac * frac
    out[0] = 0.5 * (-f3 + 2 * f2 - frac)
    out[1] = 0.5 * (3 * f3 - 5 * f2 + 2)
    out[2] = 0.5 * (-3 * f3 + 4 * f2 + frac)
    out[3] = 0.5 * (f3 - f2)


@njit(cache=True, fastmath=True)
def add_layers(screens, row0, col0, frac_row, frac_col, weight, out):  # pragma: no cover - numba
    """out += sum over screens of weight[l] x screen l shifted to (row0 + frac_row, col0 + frac_col)
    (``cubic_shift_add`` for every screen in one call; screens of weight 0 are skipped)."""
    wy, wx = np.empty(4), np.empty(4)
    for k in range(len(screens)):
        if weight[k] == 0.0:
            continue
        cubic_weights_into(frac_row[k], wy)
        cubic_weights_into(frac_col[k], wx)
        cubic_shift_add(screens[k], row0[k], col0[k], wy, wx, weight[k], out)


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
