"""Recursive LMMSE (RLMMSE) predictor, per actuator (van Kooten et al. 2022, Eqs. 5-7).

Each actuator ``i`` has its own filter ``F^i = C_hh^+ c_hw_i`` (Eq. 5) on its ``s x s``
neighbourhood at ``t`` frames of history (``p = t s^2`` regressors, "s3t5": 45), updated every
frame from the newest POL vector: the inverse auto-covariance by a Sherman-Morrison rank-1 update
(Eq. 6) and the cross-covariance by ``c_hw_i += w_i h^T`` (Eq. 7). Regressor order and the edge
scheme are those of :mod:`e2e.control.regressors` (padded neighbours are zero regressors).

Eq. 6 as printed reads ``C h^T C`` in the numerator; the rank-1 term is ``C h h^T C``.

With a forgetting factor ``lambda`` in (0, 1] (standard exponentially weighted RLS)::

    k    = C^+(t-1) h                      (Eq. 6, gain direction)
    d    = lambda + h^T k
    C^+(t) = (C^+(t-1) - k k^T / d) / lambda
    c(t)   = lambda c(t-1) + w h           (Eq. 7)
    F(t)   = F(t-1) + (k / d) (w - F(t-1) h)   (= C^+(t) c(t), Eq. 5, by the matrix inversion lemma)

After ``N`` training pairs this is exactly the batch solution ``F = (lambda^N delta I + sum_s
lambda^(N-s) h_s h_s^T)^-1 sum_s lambda^(N-s) h_s w_s``.

Initialisation ``C^+(0) = I / delta``, ``c(0) = 0``: ``delta`` (V^2) is a ridge regulariser, the
``alpha`` of Eq. 4, that fades as data accumulate (it stays ``delta`` while ``C_hh`` grows like
the number of frames times the POL variance) and, with forgetting, is itself forgotten
(``lambda^N delta``). A smaller ``delta`` converges faster to the unregularised solution; a
larger one damps the first updates. The first update subtracts a term of size ``1 / delta``
from ``C^+(0)``, so rounding leaves a relative error of about ``eps |h|^2 / delta`` (eps =
2e-16): keep ``delta`` within a few decades below the per-frame regressor power ``|h|^2``.

Implementation (all actuators at once, float64, no loop over actuators): the rank-1 terms of
Eq. 6 are *deferred*: each actuator keeps its last ``_DEFERRED`` terms ``s s^T`` (``s = k /
sqrt(d)``) as vectors, ``C^+ = scale (base - S^T S)``, and they are folded into ``base`` with one
batched matrix product. This is algebraically identical and halves the memory traffic on the
``(m, p, p)`` stack. The folds are staggered, one group of ``m / _DEFERRED`` actuators per update,
so every update costs the same (no spike). Folds are exactly symmetric in floating point up to
the BLAS product, and each group is re-symmetrised every few hundred updates.
With forgetting, the diagonal entries of padded regressors (which would grow as
``lambda^-N / delta`` without affecting any filter) are held at ``1 / delta``.
"""
from __future__ import annotations

import numpy as np

from . import regressors as reg

_DEFERRED = 8  # rank-1 terms of Eq. 6 kept per actuator before they are folded in
_SYMMETRISE_EVERY = 32  # folds of a group between explicit symmetrisations of its C_hh^+


def check_forgetting(forgetting) -> float:
    """Forgetting factor ``lambda``: a float in (0, 1] (1: no forgetting)."""
    return reg.check_number(forgetting, "forgetting factor", 0.0, 1.0, low_open=True)


def check_delta(delta) -> float:
    """Initialisation ``delta`` of ``C_hh^+(0) = I / delta`` (V^2): a finite float > 0."""
    return reg.check_number(delta, "initialisation delta", 0.0, low_open=True)


class RLMMSEPredictor:
    """Per-actuator recursive LMMSE predictor of ``w(t + lag)`` (Eqs. 5-7).

    Parameters
    ----------
    order : int
        Temporal order ``t`` (frames of history), ``>= 1``.
    spatial_order : int
        Odd ``s >= 1``: ``s x s`` neighbourhood (1: the actuator alone; 3: with its 8 neighbours).
    lag : float
        Prediction horizon (frames), ``>= 0``. Each :meth:`update` pairs the regressors of
        ``ceil(lag)`` frames earlier with the target ``w(t - ceil(lag) + lag)``, interpolated
        linearly between the two newest frames when the lag is fractional.
    actuator_ij : int array, shape (m, 2)
        Grid coordinates of the ``m`` actuators.
    forgetting : float
        ``lambda`` in (0, 1]; the memory is about ``1 / (1 - lambda)`` frames.
    delta : float
        ``C_hh^+(0) = I / delta`` (V^2), see the module notes.

    Notes
    -----
    **s1t1 is the optimal integrator gain.** With one regressor the filter is the scalar
    ``a_i = <w_i(t + lag) w_i(t)> / <w_i(t)^2>`` (for ``delta -> 0``, ``lambda = 1``): the
    least-squares one-tap predictor ``w_i(t + lag) ~ a_i w_i(t)``. Applied to the pseudo-open
    loop ``w_i(t) = V_i(t - 1) - r_i(t)`` (``r = CM [S - S_ref]`` the residual in DM volts, one
    frame of delay; the sign convention of :mod:`e2e.control`), the command
    ``V_i(t) = a_i w_i(t) = a_i V_i(t - 1) - a_i r_i(t)`` is the leaky integrator of Eq. 1
    whose leak and gain both equal ``a_i``: the per-actuator optimal gain the paper refers to.

    Attributes
    ----------
    n_frames : int
        POL frames ingested.
    n_updates : int
        Training pairs ingested (``n_frames - order + 1 - ceil(lag)`` once positive).
    """

    def __init__(self, order: int, spatial_order: int, lag: float, actuator_ij,
                 forgetting: float = 1.0, delta: float = 1e-3):
        self.order = reg.check_order(order)
        self.spatial_order = reg.check_spatial_order(spatial_order, allow_all=False)
        self.lag = reg.check_lag(lag)
        self.forgetting = check_forgetting(forgetting)
        self.delta = check_delta(delta)
        self.neighbours = reg.neighbourhoods(actuator_ij, self.spatial_order)
        self.n_actuators, n_nb = self.neighbours.shape
        self.n_regressors = self.order * n_nb
        self._k0, self._frac = reg.split_lag(self.lag)
        self._lag_ceil = reg.lag_frames(self.lag)
        m = self.n_actuators
        # Flat indices into the frame buffer (rows: newest first; column m is the zero pad).
        cols = np.tile(reg.padded_index(self.neighbours, m), (1, self.order))
        rows = np.repeat(np.arange(self.order), n_nb)[None, :]
        self._idx_now = rows * (m + 1) + cols
        self._idx_train = (rows + self._lag_ceil) * (m + 1) + cols
        padded = np.tile(self.neighbours == reg.PADDED, (1, self.order))
        self._pad_act, self._pad_reg = np.nonzero(padded)
        bounds = np.linspace(0, m, _DEFERRED + 1).round().astype(int)
        self._groups = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]  # folded in turn
        self._group_pads = [np.nonzero(padded[g]) for g in self._groups]
        self.reset()

    def reset(self) -> None:
        """Back to the prior: ``C_hh^+ = I / delta``, ``c_hw = 0``, filters 0, no frames."""
        m, p = self.n_actuators, self.n_regressors
        self._base = np.zeros((m, p, p))
        diag = np.arange(p)
        self._base[:, diag, diag] = 1.0 / self.delta
        self._scale = np.ones(m)  # C_hh^+ = scale * (base - pending^T pending), per actuator
        self._pending = np.zeros((m, _DEFERRED, p))  # slot j: the term of the last update with steps % r == j
        self._n_steps = 0
        self._cross = np.zeros((m, p))
        self._filters = np.zeros((m, p))
        self._frames = np.zeros((self.order + self._lag_ceil, m + 1))
        self.n_frames = 0
        self.n_updates = 0

    # ------------------------------------------------------------------ recursion
    def update(self, w_t) -> None:
        """Ingest the newest POL vector ``w(t)`` (V, shape ``(m,)``) and update every filter (Eqs. 6-7)."""
        w_t = np.asarray(w_t, dtype=np.float64)
        if w_t.shape != (self.n_actuators,):
            raise ValueError(f"The POL vector must have shape ({self.n_actuators},), got {w_t.shape}.")
        if not np.all(np.isfinite(w_t)):
            raise ValueError("The POL vector contains NaN or infinite values.")
        frames = self._frames
        frames[1:] = frames[:-1]
        frames[0, :-1] = w_t
        self.n_frames += 1
        if self.n_frames < len(frames):
            return
        h = np.take(frames, self._idx_train)  # regressors h(t - ceil(lag)), (m, p)
        j = self._lag_ceil - self._k0  # row of frame t - ceil(lag) + floor(lag)
        target = reg.interpolate(frames[j, :-1], frames[j - 1, :-1] if self._frac else None, self._frac)
        self._step(h, target)
        self.n_updates += 1

    def _step(self, h: np.ndarray, target: np.ndarray) -> None:
        """One exponentially weighted RLS step for all actuators (see the module notes)."""
        lam = self.forgetting
        gain = np.matmul(self._base, h[:, :, None])[:, :, 0]
        proj = np.matmul(self._pending, h[:, :, None])  # (m, r, 1); empty slots are 0
        gain -= np.matmul(self._pending.transpose(0, 2, 1), proj)[:, :, 0]
        gain *= self._scale[:, None]  # k = C^+(t-1) h
        denom = lam + np.einsum("ip,ip->i", h, gain)
        innovation = target - np.einsum("ip,ip->i", self._filters, h)
        self._filters += gain * (innovation / denom)[:, None]
        if lam != 1.0:
            self._cross *= lam
        self._cross += target[:, None] * h  # Eq. 7
        slot = self._n_steps % _DEFERRED
        self._pending[:, slot] = gain / np.sqrt(self._scale * denom)[:, None]
        if lam != 1.0:
            self._scale /= lam
        self._n_steps += 1
        self._fold(slot)  # group `slot` now holds the terms of its last r updates

    def _fold(self, group: int) -> None:
        """Fold one group's deferred terms into its stored matrices: ``base <- scale (base - S^T S)``."""
        g = self._groups[group]
        base, pending = self._base[g], self._pending[g]
        if self.forgetting != 1.0:
            root = np.sqrt(self._scale[g])[:, None, None]
            pending *= root
            base *= root ** 2
            self._scale[g] = 1.0
            act, reg_idx = self._group_pads[group]
            base[act, reg_idx, reg_idx] = 1.0 / self.delta
        base -= np.matmul(pending.transpose(0, 2, 1), pending)
        pending[:] = 0.0
        if (self._n_steps // _DEFERRED) % _SYMMETRISE_EVERY == 0:
            base[:] = 0.5 * (base + base.transpose(0, 2, 1))

    # ------------------------------------------------------------------ outputs
    def predict(self) -> np.ndarray:
        """Prediction of ``w(t + lag)`` (V, shape ``(m,)``) from the latest regressors ``h(t)``.

        Frames before the first ingested one count as zeros; before any training pair the
        filters are 0 and so is the prediction.
        """
        return np.einsum("ip,ip->i", self._filters, np.take(self._frames, self._idx_now))

    def run_series(self, w) -> np.ndarray:
        """Ingest a series frame by frame; ``out[t]`` is the online prediction of ``w(t + lag)`` made at ``t``.

        ``w`` has shape ``(n_frames, m)`` (V, time on axis 0); returns the same shape.
        """
        w = np.asarray(w, dtype=np.float64)
        out = np.empty_like(w)
        for t, frame in enumerate(w):
            self.update(frame)
            out[t] = self.predict()
        return out

    @property
    def filters(self) -> np.ndarray:
        """``F^i`` (Eq. 5), shape ``(m, p)``, regressor order of :func:`e2e.control.regressors.local_histories`."""
        return self._filters.copy()

    @property
    def inverse_covariance(self) -> np.ndarray:
        """``C_hh^+`` per actuator (Eq. 6), shape ``(m, p, p)`` (1/V^2)."""
        pending = self._pending
        inverse = self._scale[:, None, None] * (self._base - np.matmul(pending.transpose(0, 2, 1), pending))
        inverse[self._pad_act, self._pad_reg, self._pad_reg] = 1.0 / self.delta
        return inverse

    @property
    def cross_covariance(self) -> np.ndarray:
        """``c_hw_i`` per actuator (Eq. 7), shape ``(m, p)`` (V^2)."""
        return self._cross.copy()

    def filters_from_covariances(self) -> np.ndarray:
        """Eq. 5 evaluated literally, ``C_hh^+ c_hw``, shape ``(m, p)``: equals :attr:`filters` to rounding."""
        return np.einsum("ipq,iq->ip", self.inverse_covariance, self._cross)
