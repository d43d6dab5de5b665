"""The AO loop as a linear system, to prove (or refute) its stability for a command matrix.

The loop as it runs (``e2e.loop``): the WFS of frame t sees the DM commands interpolated at
t - d, d = n + f the delay in frames (``loop.delay_frames``), and the leaky integrator (Eq. 1)
updates ``V(t) = k V(t-1) - g CM D [(1 - f) V(t-n) + f V(t-n-1)]``, with ``D`` the zonal
interaction matrix (slopes per volt of each actuator, noise-free and linear) and ``CM`` the
controller's command matrix. In the state ``x(t) = [V(t-1), ..., V(t-n-1)]`` this is
``x(t+1) = A x(t)`` with the companion matrix ``A``; the loop is stable when the spectral radius
of ``A`` is below 1 (the turbulence only drives it; it does not change ``A``).

With a predictor, the loop also feeds back through the POL commands it predicts from
(:func:`predictive_loop_operator`): its stability depends on the filter learnt from the data, so
it is evaluated for each fitted filter (a matrix-free operator, its largest eigenvalues by ARPACK).

Restricted to the controlled modes the integrator's loop decouples: with ``CM = M2C_N G_N R_N``
and ``D M2C = IM``, the loop gain of the controlled subspace is ``G_C^(1/2) [R IM]_CC G_C^(1/2)``
(C the modes of nonzero modal gain among the first N), symmetric, and each of its eigenvalues mu
is a scalar loop ``x(t) = k x(t-1) - g mu [(1 - f) x(t-n) + f x(t-n-1)]``
(:func:`scalar_loop_radius`). :func:`integrator_stability` gives the spectral radius of the
loop on the controlled subspace (the slowest controlled direction; the uncontrolled ones decay
at the leak, which says nothing) and the gain margin: the factor by which the integrator gain g
can be multiplied before the loop goes unstable, ``g_c(k, d) / (g max mu)`` with ``g_c`` the
critical gain of the scalar loop (:func:`critical_gain`; for a whole-frame delay d and k = 1,
``2 sin(pi / (2 (2d - 1)))``: 2 for d = 1, 1 for d = 2).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.linalg import LinearOperator, eigs

from .control.law import at_lag, predictive_command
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


def scalar_loop_radius(loop_gain: complex, leak: float, delay_frames: float) -> float:
    """Spectral radius of one mode's loop ``x(t) = k x(t-1) - G [(1 - f) x(t-n) + f x(t-n-1)]``
    (``G = loop_gain``, d = n + f ``delay_frames``): the largest root of
    ``z^(n+1) - k z^n + G (1 - f) z + G f``, the companion matrix of :func:`loop_matrix` for one
    mode."""
    n = int(np.floor(delay_frames))
    f = delay_frames - n
    if n < 1:
        raise ValueError("the loop delay must be at least one frame")
    coeffs = np.zeros(n + 2, dtype=complex)
    coeffs[0], coeffs[1] = 1.0, -leak
    coeffs[n] += loop_gain * (1 - f)
    coeffs[n + 1] += loop_gain * f
    return float(np.max(np.abs(np.roots(coeffs))))


def critical_gain(leak: float, delay_frames: float, tol: float = 1e-10) -> float:
    """Smallest loop gain G > 0 at which the scalar loop of :func:`scalar_loop_radius` reaches a
    spectral radius of 1 (a log-spaced scan, then bisection). For leak 1 and a whole-frame delay
    d: ``2 sin(pi / (2 (2d - 1)))``; for d = 1, ``1 + leak``."""
    grid = np.geomspace(1e-3, 1e3, 241)
    unstable = [scalar_loop_radius(g, leak, delay_frames) >= 1.0 for g in grid]
    if not any(unstable):
        return float("inf")
    first = int(np.argmax(unstable))
    if first == 0:
        return 0.0
    lo, hi = grid[first - 1], grid[first]
    while hi - lo > tol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if scalar_loop_radius(mid, leak, delay_frames) < 1.0 else (lo, mid)
    return float(0.5 * (lo + hi))


def modal_loop_gains(calibration, ctrl) -> np.ndarray:
    """Eigenvalues (ascending) of the controlled subspace's loop gain at unit integrator gain,
    ``G_C^(1/2) [R IM]_CC G_C^(1/2)`` (C: :meth:`e2e.calibration.Calibration.controlled_modes`,
    R the first N rows of pinv(IM), G_C their modal gains): the loop gain of each controlled
    direction is g times one of them."""
    c = calibration.controlled_modes(ctrl)
    root = np.sqrt(np.abs(calibration.modal_gains(ctrl)[c]))
    block = calibration.reconstructor[c] @ calibration.im[:, c]
    block = root[:, None] * (0.5 * (block + block.T)) * root[None, :]
    return np.sort(np.linalg.eigvalsh(block))


def integrator_stability(calibration, ctrl, delay_frames: float) -> dict:
    """The integrator ``ctrl`` (gain, leak, modes and modal gains) on ``calibration`` with the
    loop delay, for the summaries: the basis, the calibrated and controlled modes, the extreme
    eigenvalues of the controlled block of pinv(IM) IM at unit modal gain
    (``controlled_mode_gain_min/max``), the spectral radius of the loop restricted to the
    controlled subspace and the gain margin (module docstring). None where no mode is
    controlled."""
    unit = calibration.controlled_mode_gains(ctrl)
    out = {"calibration_basis": calibration.basis, "calibrated_modes": calibration.num_modes,
           "controlled_modes": int(unit.size), "controlled_mode_gain_min": None, "controlled_mode_gain_max": None,
           "controlled_loop_spectral_radius": None, "gain_margin": None}
    if unit.size == 0:
        return out
    mu = modal_loop_gains(calibration, ctrl)
    radius = max(scalar_loop_radius(ctrl.gain * m, ctrl.leak, delay_frames) for m in np.unique(np.round(mu, 12)))
    margin = critical_gain(ctrl.leak, delay_frames) / (ctrl.gain * mu[-1]) if ctrl.gain * mu[-1] > 0 else None
    out.update(controlled_mode_gain_min=float(unit[0]), controlled_mode_gain_max=float(unit[-1]),
               controlled_loop_spectral_radius=radius, gain_margin=None if margin is None else float(margin))
    return out


def predictive_loop_operator(predict, order: int, lag_frames: float, law: str, mixing: float, gain: float,
                             leak: float, cm: np.ndarray, cm_pol: np.ndarray, d: np.ndarray,
                             delay_frames: float) -> LinearOperator:
    """The loop with a linear predictor as an operator ``x(t) -> x(t+1)``.

    The state is ``x(t) = [V(t-1), ..., V(t-p), w(t-1), ..., w(t-order+1)]`` (DM commands, then
    POL commands). Each frame, as ``e2e.loop`` runs it (no turbulence, no noise): the WFS sees
    ``V(t - delay)``, ``r = CM D V(t - delay)``, the POL is ``w(t) = V(t - lag) - CM_pol D V(t -
    delay)``, ``V_pred = predict(h)`` (``h`` the latest ``order`` POL frames, most recent last:
    :meth:`e2e.control.eof.EOFPredictor.predict`, a linear map), and the law: ``mix`` (Eq. 8)
    ``m V_pred + (1 - m)(k V(t-1) - g r)``, ``integral`` ``(k - g) V(t-1) + g V_pred``, ``open``
    ``V_pred``.
    """
    m = cm.shape[0]
    depth = int(np.ceil(max(delay_frames, lag_frames))) + 1
    order = int(order)
    loop_gain, pol_gain = np.asarray(cm, float) @ d, np.asarray(cm_pol, float) @ d
    size = m * (depth + order - 1)

    def step(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float).ravel()
        v_hist = x[:depth * m].reshape(depth, m)
        w_hist = x[depth * m:].reshape(order - 1, m)
        ago = lambda n: v_hist[n - 1]  # v_hist[i] = V(t - 1 - i)
        seen = at_lag(ago, delay_frames)
        r = loop_gain @ seen
        w = at_lag(ago, lag_frames) - pol_gain @ seen
        v_pred = predict(np.vstack([w_hist[::-1], w[None, :]]))
        v = predictive_command(law, v_pred, v_hist[0], r, gain, leak, mixing)
        return np.concatenate([v, v_hist[:-1].ravel(), w, w_hist[:-1].ravel()])

    return LinearOperator((size, size), matvec=step, dtype=float)


def operator_spectral_radius(operator: LinearOperator, tol: float = 1e-6) -> float:
    """Largest eigenvalue modulus of a linear operator (ARPACK, a few eigenvalues), from a fixed
    start vector so that the same operator gives the same value, to the last bit, on every run
    (ARPACK's own start is random: two runs differed by 3e-7)."""
    start = np.random.default_rng(0).standard_normal(operator.shape[0])
    values = eigs(operator, k=4, which="LM", return_eigenvectors=False, tol=tol, maxiter=20000, v0=start)
    return float(np.max(np.abs(values)))


def predictor_loop_radius(controller, loop, cm: np.ndarray) -> float | None:
    """Spectral radius of ``loop`` driven by the fitted predictive ``controller`` (an
    :class:`e2e.control.predictive.PredictiveController`) with its command matrix ``cm``: below 1,
    the loop with this filter is stable. None where the model does not apply (RLMMSE, whose
    filter keeps changing; training on closed-loop residuals)."""
    cfg = controller.cfg
    model = controller.strategy.model
    if cfg.kind != "eof" or cfg.train_on != "pol" or getattr(model, "filters", None) is None:
        return None
    system = loop.system
    op = predictive_loop_operator(model.predict, cfg.order, cfg.lag, cfg.law, cfg.mixing, cfg.gain,
                                  cfg.leak, cm, loop.pol_cm, system.zonal_im, loop.delay_frames)
    return operator_spectral_radius(op)
