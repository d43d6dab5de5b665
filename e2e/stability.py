"""The AO loop as a linear system, to prove (or refute) its stability for a command matrix.

The loop as it runs (``e2e.loop``): the WFS of frame t sees the DM commands interpolated at
t - d, d = n + f the delay in frames (``loop.delay_frames``), and the leaky integrator (Eq. 1)
updates ``V(t) = k V(t-1) - g CM D [(1 - f) V(t-n) + f V(t-n-1)]``, with ``D`` the zonal
interaction matrix (slopes per volt of each actuator, noise-free and linear) and ``CM`` the
controller's command matrix. In the state ``x(t) = [V(t-1), ..., V(t-n-1)]`` this is
``x(t+1) = A x(t)`` with the companion matrix ``A``; the loop is stable when the spectral radius
of ``A`` is below 1 (the turbulence only drives it; it does not change ``A``). Only the leaky
integrator is analysed: a predictor's filter is learnt from data and changes the loop.
"""
from __future__ import annotations

import numpy as np

from .dm import DeformableMirror
from .pywfs import PyramidWFS


def zonal_interaction_matrix(wfs: PyramidWFS, dm: DeformableMirror, poke_nm: float = 10.0) -> np.ndarray:
    """D (n_slopes, m): slopes per volt of each actuator, push-pull of +-``poke_nm`` of OPD at the
    actuator's peak, noise-free (as the modal interaction matrix of ``e2e.calibration``)."""
    n = int(round(np.sqrt(dm.influence.shape[0])))
    volts = poke_nm * 1e-9 / dm.volts_to_opd_m
    d = np.empty((wfs.num_slopes, dm.num_actuators))
    one = np.zeros(dm.num_actuators)
    for i in range(dm.num_actuators):
        one[i] = volts
        opd = dm.opd_m(one).reshape(n, n)
        d[:, i] = (wfs.measure(opd) - wfs.measure(-opd)) / (2 * volts)
        one[i] = 0.0
    return d


def loop_matrix(cm: np.ndarray, d: np.ndarray, gain: float, leak: float, delay_frames: float) -> np.ndarray:
    """The companion matrix A of the leaky integrator (Eq. 1) with command matrix ``cm`` (m,
    n_slopes), zonal interaction matrix ``d`` (n_slopes, m) and a fractional delay (frames >= 1)."""
    n = int(np.floor(delay_frames))
    f = delay_frames - n
    if n < 1:
        raise ValueError("the loop delay must be at least one frame")
    m = cm.shape[0]
    g_cm_d = gain * (np.asarray(cm, dtype=float) @ np.asarray(d, dtype=float))
    lags = n + 1  # V(t-1) ... V(t-n-1)
    a = np.zeros((lags * m, lags * m))
    a[:m, :m] = leak * np.eye(m)
    a[:m, (n - 1) * m:n * m] -= (1 - f) * g_cm_d
    a[:m, n * m:(n + 1) * m] -= f * g_cm_d
    a[m:, :-m] = np.eye((lags - 1) * m)
    return a


def spectral_radius(a: np.ndarray) -> float:
    """Largest eigenvalue modulus of ``a``."""
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def loop_spectral_radius(cm: np.ndarray, d: np.ndarray, gain: float, leak: float, delay_frames: float) -> float:
    """Spectral radius of the integrator loop (below 1: stable)."""
    return spectral_radius(loop_matrix(cm, d, gain, leak, delay_frames))
