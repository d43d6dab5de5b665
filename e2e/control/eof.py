"""Empirical orthogonal functions (EOF): the batch LMMSE predictor of Eq. 4 (van Kooten et al. 2022).

The filter minimises the cost of Eq. 2 over ``l`` training pairs,
``F = P D^T (D D^T + alpha I)^-1`` (Eq. 4), with ``D`` the history vectors ``h(t)`` (Eq. 3) and
``P`` the targets ``w(t + lag)``; see :mod:`e2e.control.regressors` for the conventions (time on
axis 0, order of ``h(t)``, fractional lags, training range).

Fast path (the lever). Both ``D D^T`` and ``P D^T`` are sums over one time series, so every
``m x m`` block is a lagged covariance ``sum_u w(u) w(u-k)^T`` over a window of ``u``. We compute
the ``n + ceil(lag)`` full-series lagged covariances ``G_k`` once (:func:`lagged_covariances`:
a block DFT with a Hermitian cross-spectrum, about ``3.5 N m^2`` flops for all lags instead of
``2 N m^2`` per lag, and ``(n m)^2 N`` for ``D D^T`` itself), then obtain each block exactly by
subtracting the few frames that fall outside its window at the two ends
(:func:`normal_equations`). The regularised system is solved by Cholesky (LAPACK, in place).
The result equals the direct product of the explicit ``D`` (:func:`direct_filter`) to rounding.
Memory: about 1.2 times the series for the spectra, plus ``(n m)^2`` for ``D D^T``.

Per-actuator filters (spatial order ``s >= 1``): actuator ``i`` regresses only on its ``s x s``
neighbourhood, ``n s^2`` regressors; its normal equations are gathered from the same blocks and
all actuators are solved at once (batched).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.lib.stride_tricks import as_strided

from . import regressors as reg

_FREQ_CHUNK = 16  # frequencies per DFT matmul in lagged_covariances


class FitError(ValueError):
    """Eq. 4 cannot be solved on these data with this alpha (the regressor covariance is singular)."""


# --------------------------------------------------------------------------- lagged covariances
def _fft_cost(length: int, n_lags: int, m: int) -> float:
    """Flops per frame per ``m^2`` of the block-FFT scheme with segments of FFT length ``length``."""
    block = length - 2 * (n_lags - 1)
    return (2 * length + 4 * n_lags + 2 * length * (block + n_lags) / m) / block


def _choose_fft_length(n_lags: int, m: int) -> int:
    """Even FFT length minimising :func:`_fft_cost` (segments must be longer than the lags)."""
    candidates = range(max(16, 4 * n_lags), max(64, 24 * n_lags) + 1, 2)
    return min(candidates, key=lambda length: _fft_cost(length, n_lags, m))


def _segments(w: np.ndarray, start: int, step: int, length: int, count: int) -> list[np.ndarray]:
    """Segments ``w[start + j step : start + j step + length]``, ``j < count``, zero beyond the series.

    Returned as a list of ``(count_i, length, m)`` arrays: a strided view of ``w`` for the
    segments inside the series, then a small zero-padded copy for the rest.
    """
    n_frames, m = w.shape
    inside = min(count, max(0, (n_frames - start - length) // step + 1))
    pieces = []
    if inside:
        base = w[start:]
        pieces.append(as_strided(base, shape=(inside, length, m),
                                 strides=(step * base.strides[0], base.strides[0], base.strides[1]),
                                 writeable=False))
    if count > inside:
        first = start + inside * step
        tail = np.zeros(((count - inside - 1) * step + length, m))
        avail = w[first:first + len(tail)]
        tail[:len(avail)] = avail
        pieces.append(_segments(tail, 0, step, length, count - inside)[0])
    return pieces


def _segment_autocorrelations(pieces: list[np.ndarray], length: int, n_lags: int) -> np.ndarray:
    """``sum_j sum_tau x_j(tau) x_j(tau - k)^T`` over zero-padded segments ``x_j``, lags ``k < n_lags``.

    ``pieces`` are ``(count_i, E, m)`` arrays of segments of ``E`` frames, with
    ``E + n_lags - 1 <= length`` (no circular wrap at FFT length ``length``). Per DFT frequency f
    the Hermitian cross-spectrum ``X(f) X(f)^H`` has a real symmetric part ``C^T C + S^T S`` (one
    SYRK) and an antisymmetric part ``C^T S - S^T C`` (one GEMM), with ``X = C - iS`` summed over
    segments; the inverse DFT at the wanted lags folds them into the result.
    """
    seg_len, m = pieces[0].shape[1:]
    n_seg = sum(len(p) for p in pieces)
    n_freq = length // 2 + 1
    freq = np.arange(n_freq)
    phase = 2 * np.pi * ((freq[:, None] * np.arange(seg_len)[None, :]) % length) / length
    dft = np.stack([np.cos(phase), np.sin(phase)], axis=1).reshape(2 * n_freq, seg_len)
    spectra = np.empty((2 * n_freq, n_seg, m))  # rows (f, cos/sin); per f: [C; S] stacked
    j = 0
    for piece in pieces:
        np.matmul(dft, piece, out=spectra[:, j:j + len(piece)].transpose(1, 0, 2))
        j += len(piece)
    weight = np.where((freq == 0) | (2 * freq == length), 1.0, 2.0) / length
    lag_phase = 2 * np.pi * ((freq[:, None] * np.arange(n_lags)[None, :]) % length) / length
    alpha = weight[:, None] * np.cos(lag_phase)  # (n_freq, n_lags), weight of Re X X^H
    beta = -weight[:, None] * np.sin(lag_phase)  # weight of Im X X^H
    sym = np.zeros((n_lags, m * m))
    anti = np.zeros((n_lags, m * m))
    re_part = np.empty((_FREQ_CHUNK, m, m))
    cs_part = np.empty((_FREQ_CHUNK, m, m))
    for f0 in range(0, n_freq, _FREQ_CHUNK):
        nf = min(_FREQ_CHUNK, n_freq - f0)
        for i in range(nf):
            cs = spectra[2 * (f0 + i):2 * (f0 + i) + 2].reshape(2 * n_seg, m)
            np.matmul(cs.T, cs, out=re_part[i])  # C^T C + S^T S (BLAS SYRK)
            np.matmul(cs[:n_seg].T, cs[n_seg:], out=cs_part[i])  # C^T S
        sym += alpha[f0:f0 + nf].T @ re_part[:nf].reshape(nf, -1)
        anti += beta[f0:f0 + nf].T @ cs_part[:nf].reshape(nf, -1)
    sym = sym.reshape(n_lags, m, m)
    anti = anti.reshape(n_lags, m, m)
    return sym + anti - anti.transpose(0, 2, 1)


def lagged_covariances(w: np.ndarray, n_lags: int, fft_length: int | None = None) -> np.ndarray:
    """Full-series lagged covariances ``G_k = sum_{u=k}^{N-1} w(u) w(u-k)^T`` for ``k < n_lags``.

    Parameters
    ----------
    w : array, shape (N, m)
        Time series (V), time on axis 0.
    n_lags : int
        Number of lags (``>= 1``).
    fft_length : int, optional
        Segment FFT length (for tests); chosen by a flop model when omitted. The direct product
        is used when it is cheaper (one or two lags, short series).

    Returns
    -------
    array, shape (n_lags, m, m), V^2
        ``G[k][a, b]`` pairs actuator ``a`` at the later time with actuator ``b`` ``k`` frames earlier.

    Notes
    -----
    The series is cut into blocks of ``B`` frames; segment ``j`` is block ``j`` extended by the
    first ``n_lags - 1`` frames of the next block, zero padded to the FFT length ``L >= B + 2
    (n_lags - 1)``. Every pair ``(u, u - k)`` lies in the segment of the block holding ``u - k``;
    pairs lying entirely in an extension are counted twice and are removed by the same
    computation on the extensions alone. Cost about ``(2L / B) N m^2`` flops instead of
    ``2 n_lags N m^2`` for one product per lag.
    """
    w = np.ascontiguousarray(w, dtype=np.float64)
    n_frames, m = w.shape
    n_lags = int(n_lags)
    if n_lags < 1:
        raise ValueError(f"The number of lags must be >= 1, got {n_lags}.")
    if fft_length is None:
        length = _choose_fft_length(n_lags, m)
        if _fft_cost(length, n_lags, m) >= 2 * n_lags - 1 or n_frames < length:
            return _lagged_covariances_direct(w, n_lags)
    else:
        length = int(fft_length)
    ext = n_lags - 1
    block = length - 2 * ext
    if block < 1:
        raise ValueError(f"The FFT length {length} is too short for {n_lags} lags.")
    n_blocks = -(-n_frames // block)
    cov = _segment_autocorrelations(_segments(w, 0, block, block + ext, n_blocks), length, n_lags)
    if ext and n_blocks > 1:
        overlaps = _segments(w, block, block, ext, n_blocks - 1)
        cov -= _segment_autocorrelations(overlaps, 2 * ext, n_lags)
    return cov


def _lagged_covariances_direct(w: np.ndarray, n_lags: int) -> np.ndarray:
    """Reference: one product per lag, ``G_k = w[k:]^T w[:N-k]``."""
    n_frames, m = w.shape
    cov = np.zeros((n_lags, m, m))
    for k in range(min(n_lags, n_frames)):
        cov[k] = w[k:].T @ w[:n_frames - k]
    return cov


# --------------------------------------------------------------------------- normal equations
def _window_sum(w: np.ndarray, cov: np.ndarray, k: int, u_lo: int, u_hi: int) -> np.ndarray:
    """``sum_{u=u_lo}^{u_hi} w(u) w(u-k)^T`` from ``G_k`` minus the frames outside the window."""
    n_frames = len(w)
    out = cov[k].copy()
    if u_lo > k:
        out -= w[k:u_lo].T @ w[:u_lo - k]
    if u_hi < n_frames - 1:
        out -= w[u_hi + 1:].T @ w[u_hi + 1 - k:n_frames - k]
    return out


def normal_equations(w: np.ndarray, order: int, lag: float, fft_length: int | None = None):
    """Blocks of ``D D^T`` and ``P D^T`` (Eq. 4) from lagged covariances, exactly.

    Parameters
    ----------
    w : array, shape (N, m)
        POL series (V), validated by :func:`e2e.control.regressors.check_series`.
    order, lag : int, float
        Temporal order ``n`` and horizon (frames).

    Returns
    -------
    auto : dict ``{(a, b): array (m, m)}`` for ``0 <= a <= b < n``
        ``sum_t w(t-a) w(t-b)^T`` over the training times: block ``(a, b)`` of ``D D^T``; block
        ``(b, a)`` is its transpose.
    cross : array, shape (n, m, m)
        ``cross[b] = sum_t w(t + lag) w(t-b)^T``: block ``b`` of ``P D^T``.
    """
    n_frames = len(w)
    k0, frac = reg.split_lag(lag)
    lag_ceil = reg.lag_frames(lag)
    t0, t1 = order - 1, n_frames - 1 - lag_ceil  # training times t0..t1
    cov = lagged_covariances(w, order + lag_ceil, fft_length)
    auto = {}
    for a in range(order):
        for b in range(a, order):
            auto[a, b] = _window_sum(w, cov, b - a, t0 - a, t1 - a)
    cross = np.empty((order, w.shape[1], w.shape[1]))
    for b in range(order):
        cross[b] = _window_sum(w, cov, k0 + b, t0 + k0, t1 + k0)
        if frac:
            cross[b] *= 1.0 - frac
            cross[b] += frac * _window_sum(w, cov, k0 + 1 + b, t0 + k0 + 1, t1 + k0 + 1)
    return auto, cross


def _solve_spd(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``matrix x = rhs`` by Cholesky (overwrites both); ValueError if not positive definite."""
    try:
        factor = scipy.linalg.cho_factor(matrix, lower=True, overwrite_a=True, check_finite=False)
    except np.linalg.LinAlgError:
        raise FitError(
            "The regressor covariance D D^T + alpha I is not positive definite: increase alpha or the training length."
        ) from None
    return scipy.linalg.cho_solve(factor, rhs, overwrite_b=True, check_finite=False)


def _global_filter(auto: dict, cross: np.ndarray, order: int, alpha: float) -> np.ndarray:
    """Eq. 4 with all ``m`` actuators as regressors: ``F`` of shape ``(m, n m)``.

    Only the lower triangle of ``D D^T + alpha I`` is written, in Fortran order, so LAPACK
    factorises it in place.
    """
    m = cross.shape[1]
    gram = np.empty((order * m, order * m), order="F")
    for (a, b), block in auto.items():  # a <= b: block row b, column a is block^T
        gram[b * m:(b + 1) * m, a * m:(a + 1) * m] = block.T
    gram.flat[::order * m + 1] += alpha  # the diagonal (same flat stride in either order)
    rhs = np.asfortranarray(cross.transpose(1, 0, 2).reshape(m, order * m).T)  # (P D^T)^T
    return _solve_spd(gram, rhs).T


def _local_filters(auto: dict, cross: np.ndarray, order: int, alpha: float, neighbours: np.ndarray) -> np.ndarray:
    """Eq. 4 per actuator on its neighbourhood: filters of shape ``(m, n s^2)``, padded coefficients 0."""
    m, n_nb = neighbours.shape
    idx = reg.padded_index(neighbours, m)
    gram = np.zeros((m, order, n_nb, order, n_nb))
    ext = np.zeros((m + 1, m + 1))
    for (a, b), block in auto.items():
        ext[:m, :m] = block
        local = ext[idx[:, :, None], idx[:, None, :]]  # (m, s^2, s^2)
        gram[:, a, :, b, :] = local
        gram[:, b, :, a, :] = local.transpose(0, 2, 1)
    rhs = np.zeros((m, order, n_nb))
    ext_cross = np.zeros((m, m + 1))
    for b in range(order):
        ext_cross[:, :m] = cross[b]
        rhs[:, b, :] = ext_cross[np.arange(m)[:, None], idx]
    n_reg = order * n_nb
    gram = gram.reshape(m, n_reg, n_reg)
    r = np.arange(n_reg)
    gram[:, r, r] += alpha
    act, pad = np.nonzero(np.tile(neighbours == reg.PADDED, (1, order)))
    gram[act, pad, pad] = 1.0  # padded regressors: empty row/column, unit diagonal, coefficient 0
    try:
        np.linalg.cholesky(gram)
    except np.linalg.LinAlgError:
        raise FitError(
            "A per-actuator regressor covariance is not positive definite: increase alpha or the training length."
        ) from None
    return np.linalg.solve(gram, rhs.reshape(m, n_reg, 1))[..., 0]


def direct_filter(w: np.ndarray, order: int, lag: float, alpha: float) -> np.ndarray:
    """Reference Eq. 4 from the explicit ``D`` and ``P``: ``F = P D^T (D D^T + alpha I)^-1``, shape ``(m, n m)``.

    Memory ``l x n m`` and cost ``~ l (n m)^2`` flops: the slow path the fast one is checked against.
    """
    w = reg.check_series(w, reg.check_order(order), reg.check_lag(lag))
    d_t = reg.history_matrix(w, order, lag)  # D^T, (l, n m)
    p_t = reg.target_matrix(w, order, lag)  # P^T, (l, m)
    gram = d_t.T @ d_t
    gram.flat[::gram.shape[0] + 1] += reg.check_alpha(alpha)
    return _solve_spd(gram, d_t.T @ p_t).T


# --------------------------------------------------------------------------- predictor
class EOFPredictor:
    """Batch LMMSE (EOF) predictor of ``w(t + lag)`` from the last ``order`` POL frames (Eqs. 2-4).

    Parameters
    ----------
    order : int
        Temporal order ``n`` (frames in ``h(t)``, Eq. 3), ``>= 1``.
    alpha : float
        Regulariser of Eq. 4, ``>= 0``, added to the diagonal of ``D D^T``: in V^2, or, with
        ``relative_alpha``, in units of the training series' mean square (one frame's mean
        regressor power), so ``alpha = 1`` weighs like one frame against the ``l`` frames of data
        whatever the turbulence strength. ``D D^T`` is a sum over the ``l`` training frames, so the
        ridge weighs like ``alpha / (l var(w))`` (absolute) or ``alpha / l`` (relative).
    lag : float
        Prediction horizon (frames), ``>= 0``; fractional lags interpolate the target.
    spatial_order : int
        0: all ``m`` actuators are regressors (one ``(m, n m)`` filter, as EOF at Keck);
        odd ``s >= 1``: per-actuator filters on the ``s x s`` neighbourhood.
    actuator_ij : int array (m, 2), optional
        Grid coordinates of the actuators; required when ``spatial_order >= 1``.

    Attributes
    ----------
    filters : array
        After :meth:`fit`: ``(m, n m)`` for ``spatial_order = 0`` (the ``F`` of Eq. 4, columns in
        the order of ``h(t)``), else ``(m, n s^2)`` per-actuator filters (regressor order of
        :func:`e2e.control.regressors.local_histories`).
    neighbours : int array (m, s^2) or None
    n_training_pairs : int
        ``l`` of the last fit.
    """

    def __init__(self, order: int, alpha: float, lag: float, spatial_order: int = 0, actuator_ij=None,
                 relative_alpha: bool = False):
        self.order = reg.check_order(order)
        self.alpha = reg.check_alpha(alpha)
        self.relative_alpha = bool(relative_alpha)
        self.lag = reg.check_lag(lag)
        self.spatial_order = reg.check_spatial_order(spatial_order, allow_all=True)
        self.neighbours = None
        if self.spatial_order:
            if actuator_ij is None:
                raise ValueError("Per-actuator EOF filters (spatial_order >= 1) need actuator_ij.")
            self.neighbours = reg.neighbourhoods(actuator_ij, self.spatial_order)
        self.filters = None
        self.n_training_pairs = 0

    def fit(self, w, fft_length: int | None = None) -> "EOFPredictor":
        """Train on a POL series ``w`` of shape ``(n_frames, m)`` (V, time on axis 0), Eq. 4.

        ``fft_length`` is passed to :func:`lagged_covariances` (tests only).
        """
        w = reg.check_series(w, self.order, self.lag)
        if self.neighbours is not None and len(self.neighbours) != w.shape[1]:
            raise ValueError(f"actuator_ij lists {len(self.neighbours)} actuators but the data have {w.shape[1]}.")
        auto, cross = normal_equations(w, self.order, self.lag, fft_length)
        ridge = self.alpha * float(np.mean(w * w)) if self.relative_alpha else self.alpha
        if self.neighbours is None:
            self.filters = _global_filter(auto, cross, self.order, ridge)
        else:
            self.filters = _local_filters(auto, cross, self.order, ridge, self.neighbours)
        self.n_training_pairs = reg.n_training_pairs(len(w), self.order, self.lag)
        return self

    def _check_fitted(self, m: int) -> None:
        if self.filters is None:
            raise ValueError("The EOF predictor must be fitted before it predicts.")
        if m != self.filters.shape[0]:
            raise ValueError(f"The predictor was fitted on {self.filters.shape[0]} actuators, got {m}.")

    def predict(self, history) -> np.ndarray:
        """Prediction of ``w(t + lag)`` (V), shape ``(m,)``.

        Parameters
        ----------
        history : array, shape (order, m)
            The latest ``order`` POL frames in time order, most recent LAST.
        """
        history = np.asarray(history, dtype=np.float64)
        if history.ndim != 2 or history.shape[0] != self.order:
            raise ValueError(f"The history must have shape (order={self.order}, m), got {history.shape}.")
        self._check_fitted(history.shape[1])
        if self.neighbours is None:
            # numpy's own single-threaded loop, not BLAS: a two-thread OpenBLAS gemv stalls for
            # milliseconds when the other core is busy; this stays ~0.4 ms for m = 349, n = 10.
            return np.einsum("ij,j->i", self.filters, reg.history_vector(history))
        local = reg.local_histories(history[::-1], self.neighbours)
        return np.einsum("ip,ip->i", self.filters, local)

    def predict_series(self, w) -> np.ndarray:
        """Offline predictions aligned on the prediction time: ``out[t]`` predicts ``w(t + lag)`` from ``h(t)``.

        Returns an array of shape ``(n_frames, m)`` (V), NaN for ``t < order - 1``; compare it
        with :func:`e2e.control.regressors.targets`.
        """
        w = np.asarray(w, dtype=np.float64)
        if w.ndim != 2:
            raise ValueError(f"The POL series must have shape (n_frames, m), got {w.shape}.")
        self._check_fitted(w.shape[1])
        n_frames, m = w.shape
        n = self.order
        out = np.full((n_frames, m), np.nan)
        if n_frames < n:
            return out
        acc = np.zeros((n_frames - n + 1, m))
        if self.neighbours is None:
            for k in range(n):
                acc += w[n - 1 - k:n_frames - k] @ self.filters[:, k * m:(k + 1) * m].T
        else:
            idx = reg.padded_index(self.neighbours, m)
            padded = np.concatenate([w, np.zeros((n_frames, 1))], axis=1)
            local = self.filters.reshape(m, n, -1)
            for k in range(n):
                frames = padded[n - 1 - k:n_frames - k]
                for q in range(idx.shape[1]):
                    acc += frames[:, idx[:, q]] * local[:, k, q]
        out[n - 1:] = acc
        return out
