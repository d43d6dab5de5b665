"""What a translating layer puts in the POL's tapered Fourier modes: the forward model behind
``pwfc sky``'s refined winds and the layers' Cn2 shares (and the weights of the boiling's
scaling, :mod:`pipelines.boiling`).

A mode of :func:`pipelines.frozen_flow.mode_series` is the POL map weighted by
``h_m(x) = W(x) exp(-2 pi i k_m.x)`` (``W`` the radial taper, x on the actuators), less its
projection on piston, tip and tilt over the pupil (:func:`remove_tilt`: no DM command holds
piston, and a telescope's tip and tilt are its vibrations' and its wind shake's more than the
sky's). Its coefficient is ``c_m = sum_x h_m(x) phi(x) = integral Phi(k) H_m(k) dk``, with ``H_m``
the transform of ``h_m`` (so the mode mixes the spatial frequencies within the taper's main
lobe, weighted by the phase's spectrum). A layer of velocity v moves each ``Phi(k)`` as
``exp(-2 pi i k.v t)``; so, with ``w_m(k) = P(k) |H_m(k)|^2`` (von Karman's ``P``, the band of
the actuator grid; the weights normalised to sum 1 in each mode):

- its share of mode m's power at temporal frequency f is the sum of ``w_m(k)`` over the ``k``
  with ``-k.v = f`` (:meth:`LayerModel.spectrum`, the bins of Welch's Hann segments);
- its correlation at lag tau is ``R_m(tau) / R_m(0) = sum_k w_m(k) exp(-2 pi i k.v tau)``
  (:meth:`LayerModel.correlation`): it turns at ``-k_m.v`` and falls as the layer crosses the
  taper, with no boiling at all.

Every layer has the same spatial spectrum (one outer scale), so layer j holds the same share
``g_j`` of every mode's power; the model is linear in the ``g_j``. It is exact for the phase
sampled at the actuators (tests/test_layer_model.py: one frozen layer's counted power, 0.85 of
its modes' power, is predicted within 1 %).
"""
from __future__ import annotations

import numpy as np

from .frozen_flow import apodizer, clear_peaks, mirror_excess, peak_window

FINE = 4
"""Spatial frequencies per mode step in the model's grid (a step of 1 / (4 W), W the grid's
width): the taper's main lobe (2 / W to its first zero) is 8 steps across. Measured: 8 gives
the same layer powers to 0.001."""


def tilt_basis(actuator_ij: np.ndarray) -> np.ndarray:
    """(actuators, 3) orthonormal piston, tip and tilt over the actuators."""
    ij = np.asarray(actuator_ij, dtype=float)
    q, _ = np.linalg.qr(np.column_stack([np.ones(len(ij)), ij - ij.mean(axis=0)]))
    return q


def remove_tilt(pol: np.ndarray, actuator_ij: np.ndarray) -> np.ndarray:
    """``pol`` (frames x actuators) less each frame's piston, tip and tilt, float64."""
    q = tilt_basis(actuator_ij)
    x = np.asarray(pol, dtype=np.float64)
    return x - (x @ q) @ q.T


class LayerModel:
    """The modes' weights ``w_m(k)`` (module docstring) of one actuator layout.

    Parameters
    ----------
    actuator_ij : (actuators, 2) int
        Grid row and column of each actuator whose POL is used.
    actuators_across : int
    pitch_m : float
    outer_scale_m : float
        von Karman's L0 (m).
    """

    def __init__(self, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float, outer_scale_m: float):
        n, nf = actuators_across, FINE * actuators_across
        ij = np.asarray(actuator_ij)
        kf = np.fft.fftfreq(nf, pitch_m)
        self.ky_fine, self.kx_fine = (g.ravel() for g in np.meshgrid(kf, kf, indexing="ij"))
        psd = (self.kx_fine ** 2 + self.ky_fine ** 2 + outer_scale_m ** -2) ** (-11 / 6)
        k = np.fft.fftfreq(n, pitch_m)
        ii, jj = (g.ravel() for g in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
        keep = (ii != 0) | (jj != 0)  # the modes of mode_series, in its order
        self.ky, self.kx = k[ii[keep]], k[jj[keep]]
        taper, q = apodizer(ij), tilt_basis(ij)
        response = np.empty((int(keep.sum()), nf * nf))  # |H_m(k)|^2
        for row, (i, j) in enumerate(zip(ii[keep], jj[keep])):
            h = taper * np.exp(-2j * np.pi * (i * ij[:, 0] + j * ij[:, 1]) / n)
            h -= q @ (q.T @ h)
            grid = np.zeros((nf, nf), complex)
            grid[ij[:, 0], ij[:, 1]] = h
            response[row] = np.abs(np.fft.ifft2(grid).ravel()) ** 2  # sum_x h(x) e^(+2 pi i k.x)
        weights = response * psd
        self.weights = weights / weights.sum(axis=1, keepdims=True)

    def spectrum(self, v_mps, f_step_hz: float, n_bins: int) -> np.ndarray:
        """(bins, modes): a unit layer's share of each mode's power in each two-sided bin (numpy's
        FFT order) of a Hann-windowed periodogram, the bins ``f_step_hz`` apart."""
        f = -(self.kx_fine * v_mps[0] + self.ky_fine * v_mps[1]) / f_step_hz
        lo = np.floor(f).astype(int)
        frac = f - lo
        out = np.empty((n_bins, len(self.kx)))
        for m, w in enumerate(self.weights):
            out[:, m] = (np.bincount(lo % n_bins, w * (1 - frac), n_bins)
                         + np.bincount((lo + 1) % n_bins, w * frac, n_bins))
        # a Hann segment's periodogram spreads a line over its neighbours as 1/4, 1/2, 1/4
        return 0.25 * np.roll(out, 1, axis=0) + 0.5 * out + 0.25 * np.roll(out, -1, axis=0)

    def correlation(self, v_mps, lags_s) -> np.ndarray:
        """(lags, modes) complex: a unit frozen layer's ``R_m(tau) / R_m(0)``."""
        phase = -2j * np.pi * (self.kx_fine * v_mps[0] + self.ky_fine * v_mps[1])
        return np.array([self.weights @ np.exp(phase * tau) for tau in np.atleast_1d(lags_s)])


def counted_matrix(model: LayerModel, velocities, f_step_hz: float, n_bins: int, width_m: float) -> np.ndarray:
    """``C[i, j]``: the share of the modes' power that a unit layer j puts in layer i's counted
    peaks, the peaks counted and cleared in the order found (as ``find_frozen_flow`` does)."""
    mirror = (-np.arange(n_bins)) % n_bins
    out = np.zeros((len(velocities), len(velocities)))
    for j, vj in enumerate(velocities):
        excess = mirror_excess(model.spectrum(vj, f_step_hz, n_bins))
        for i, vi in enumerate(velocities):
            out[i, j] = np.mean(clear_peaks(excess, mirror, *peak_window(vi, model.kx, model.ky, f_step_hz,
                                                                          width_m)))
    return out


REFINE_LAGS_S = (0.1, 0.2, 0.3)
"""Lags (s) at which the winds are refined: long enough that the layers have turned apart in
most modes (``k.(v_i - v_j) tau`` of a cycle or more at 15 m/s between them), short enough that a
10-60 m/s layer has not crossed the 12 m taper (choice)."""

REFINE_REACH_MPS = 5.0
"""Farthest a refined wind may move from where the search found it (m/s): beyond the largest
offset measured on known skies (3.5 m/s: the quickstart's 41.6 m/s layer, found 4.5 deg off in the
loop's POL); a false detection's wind moves farther (one at 112 m/s was refined to 162), and
stays as found (choice)."""

FRACTION_LAGS_S = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
"""Lags (s) at which the layers' shares of the power are fitted: from the loop's lag (2 frames at
1 kHz), where their decorrelation is the integrator's error, to where they have turned apart
(choice; docs/SCIENCE.md, "What telemetry says", gives what the shares fitted otherwise do to
the copy's gain)."""


def lags_in_frames(lags_s, frame_rate_hz: float) -> np.ndarray:
    """``lags_s`` as whole frames at ``frame_rate_hz`` (rounded, at least 1, each once, sorted)."""
    return np.unique(np.maximum(1, np.rint(np.asarray(lags_s) * frame_rate_hz).astype(int)))


def mode_coefficients(pol: np.ndarray, actuator_ij: np.ndarray, actuators_across: int, pitch_m: float) -> np.ndarray:
    """(frames, modes) complex128: the tapered Fourier modes of ``pol`` (frames x actuators), piston,
    tip and tilt removed first (:func:`remove_tilt`), in the order of the model's modes."""
    from .frozen_flow import mode_series

    return mode_series(remove_tilt(pol, actuator_ij), actuator_ij, actuators_across, pitch_m)[2].astype(np.complex128)


def mode_correlations(coefficients: np.ndarray, lags_frames) -> np.ndarray:
    """(lags, modes) complex: ``R_m(tau) / R_m(0)`` of the mode coefficients
    (:func:`mode_coefficients`) over the record."""
    c = coefficients
    power = np.mean(np.abs(c) ** 2, axis=0)
    return np.array([np.mean(c[lag:] * np.conj(c[:-lag]), axis=0) / power for lag in lags_frames])


def _stacked(columns, data):
    """Real least-squares form of ``data ~ sum_j a_j columns[j]`` (complex, a real)."""
    a = np.array([np.ravel(c) for c in columns]).T
    return np.concatenate([a.real, a.imag]), np.concatenate([np.ravel(data).real, np.ravel(data).imag])


def unexplained(columns, data) -> float:
    """The share of ``data``'s power that no real combination of ``columns`` explains."""
    a, y = _stacked(columns, data)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(np.sum((y - a @ coef) ** 2) / np.sum(y ** 2))


def refine_winds(model: LayerModel, correlations: np.ndarray, lags_s, velocities, sweeps: int = 2,
                 movable_from: int = 0) -> list:
    """The velocities (m/s) that best explain the modes' correlations (lags, modes) at ``lags_s``
    as a sum of frozen layers (each moved in turn, by Nelder-Mead from where it was found). The
    wind-peak search finds a layer 0.3-3.5 m/s off (the ground layer too slow): the taper mixes the
    lower spatial frequencies, which turn more slowly, into each mode's peak; the model holds that
    mixing. A wind
    that would move more than ``REFINE_REACH_MPS`` from where it was found stays as found."""
    from scipy.optimize import minimize

    found = [np.asarray(v, dtype=float) for v in velocities]
    vs = list(found)
    columns = [model.correlation(v, lags_s) for v in vs]
    for _ in range(sweeps):
        for j in range(movable_from, len(vs)):
            def cost(v):
                return unexplained(columns[:j] + [model.correlation(v, lags_s)] + columns[j + 1:], correlations)

            res = minimize(cost, vs[j], method="Nelder-Mead",
                           options={"xatol": 0.02, "fatol": 1e-7, "initial_simplex": vs[j] + [[0, 0], [0.5, 0], [0, 0.5]]})
            if np.hypot(*(res.x - found[j])) <= REFINE_REACH_MPS:  # else no better wind nearby: as found
                vs[j] = res.x
                columns[j] = model.correlation(vs[j], lags_s)
    return vs


def layer_shares(model: LayerModel, correlations: np.ndarray, lags_s, velocities) -> np.ndarray:
    """Each layer's share of the modes' power (>= 0): non-negative least squares of the modes'
    correlations at ``lags_s`` on the frozen layers' (module docstring)."""
    from scipy.optimize import nnls

    a, y = _stacked([model.correlation(v, lags_s) for v in velocities], correlations)
    return nnls(a, y)[0]
