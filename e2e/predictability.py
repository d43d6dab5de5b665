"""What the sky allows a predictor, before any controller runs: per spatial frequency, the
temporal error of holding the last value over a lag L against that of a perfect predictor.

For each layer l (Cn2 share w_l, wind v_l) and Fourier mode k of the controllable band (the DM's
Fourier square; phase PSD W(k), :func:`e2e.atmosphere.von_karman_psd`):

- the frozen share f translates, ``c(t + L) = c(t) exp(-2 pi i k.v_l L)``: holding the last value
  costs ``2 f w_l W (1 - cos 2 pi k.v_l L)``, a perfect predictor nothing (the cross-fades of the
  screen chain, over seconds, are neglected: they decorrelate a mode by < 1e-4 over 2 ms);
- the evolving share 1 - f is an AR(1), ``a = exp(-L / tau_k)`` (``tau_k`` of
  ``atmosphere.evolution``), in place or (``"translating"``, the default) turning with its
  layer's wind, ``a -> a exp(-2 pi i k.v_l L)``: holding costs ``2 (1 - f) W (1 - a cos 2 pi k.v_l L)``
  (``cos = 1`` in place), and the best predictor of an AR(1), ``a c(t)`` (turned), leaves
  ``(1 - f) W (1 - a^2)``.

The bound at theta lambda/D is ``sqrt(sum hold / sum perfect)`` over the modes with
``|k| D`` in [theta - 1/2, theta + 1/2): a speckle at theta lambda/D comes from the spatial
frequency theta / D at every wavelength. It bounds the ratio of temporal-error RMS a predictor
can reach at that separation; the contrast gain is smaller, since noise, aliasing and fitting
errors are common to both controllers. docs/SCIENCE.md ("What the sky allows") tabulates it.
"""
from __future__ import annotations

import numpy as np

from .atmosphere import (SeeingSeries, coherence_time_s, decorrelation_times, group_velocities_mps, layer_specs,
                         von_karman_psd)
from .config.system import AtmosphereConfig

GRID_STEP_PER_D = 0.25
"""Spacing of the Fourier modes summed over (cycles per pupil diameter): 4 modes per lambda/D."""


def ring_errors(cfg: AtmosphereConfig, diameter_m: float, cutoff_per_m: float, lag_s: float,
                separations_lod) -> dict[str, np.ndarray]:
    """Per separation (lambda/D): the phase variance ``variance`` of the ring's modes, the hold
    error ``hold`` and the perfect predictor's error ``perfect`` over ``lag_s`` (s), in rad^2 at
    r0 = 1 m (500 nm) per unit area of the frequency grid; NaN beyond the controllable band
    (``cutoff_per_m``, cycles per m)."""
    specs = layer_specs(cfg)
    r0 = float(SeeingSeries(cfg.r0_m).values_m[0])  # the r0 whose tau0 the Atmosphere's evolution uses
    step = GRID_STEP_PER_D / diameter_m
    k1 = np.arange(-np.floor(cutoff_per_m / step), np.floor(cutoff_per_m / step) + 1) * step
    ky, kx = (a.ravel() for a in np.meshgrid(k1, k1, indexing="ij"))
    kr = np.hypot(ky, kx)
    keep = kr > 0
    ky, kx, kr = ky[keep], kx[keep], kr[keep]
    psd = von_karman_psd(kr, 1.0, cfg.outer_scale_m)
    f = cfg.frozen_fraction
    hold = np.zeros_like(kr)
    for s in specs:
        vx, vy = s.velocity_mps
        hold += 2 * f * s.cn2_fraction * psd * (1 - np.cos(2 * np.pi * (kx * vx + ky * vy) * lag_s))
    perfect = np.zeros_like(kr)
    if f < 1:
        cn2, tau = decorrelation_times(cfg, specs, coherence_time_s(specs, r0), cutoff_per_m)(kr)
        a = np.exp(-lag_s / tau)  # (groups, modes)
        velocity = group_velocities_mps(cfg, specs)
        turn = 1.0 if velocity is None else np.cos(2 * np.pi * (np.outer(velocity[:, 0], kx)
                                                                + np.outer(velocity[:, 1], ky)) * lag_s)
        hold += 2 * (1 - f) * psd * np.sum(cn2 * (1 - a * turn), axis=0)  # c(t+L) = a e^(-i w L) c(t) + noise
        perfect += (1 - f) * psd * np.sum(cn2 * (1 - a * a), axis=0)
    theta = kr * diameter_m
    seps = np.asarray(separations_lod, dtype=float)
    out = {name: np.full(len(seps), np.nan) for name in ("variance", "hold", "perfect")}
    for i, sep in enumerate(seps):
        ring = (theta >= sep - 0.5) & (theta < sep + 0.5)
        if ring.any() and sep + 0.5 <= cutoff_per_m * diameter_m:
            for name, values in (("variance", psd), ("hold", hold), ("perfect", perfect)):
                out[name][i] = values[ring].sum()
    return out


def perfect_predictor_bound(cfg: AtmosphereConfig, diameter_m: float, cutoff_per_m: float, lag_s: float,
                            separations_lod) -> np.ndarray:
    """Hold-over-perfect temporal-error RMS ratio at each separation (lambda/D) for a lag
    ``lag_s`` (s): infinite where the sky is pure frozen flow, NaN beyond the controllable band."""
    e = ring_errors(cfg, diameter_m, cutoff_per_m, lag_s, separations_lod)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(e["perfect"] > 0, np.sqrt(e["hold"] / e["perfect"]), np.where(np.isnan(e["hold"]), np.nan, np.inf))


SUMMARY_SEPARATIONS_LOD = (2, 3, 4, 5, 7, 9)
"""Separations (lambda/D) at which summary.json reports the bound."""


def bound_summary(cfg, diameter_m: float) -> dict[str, float | None]:
    """summary.json's ``perfect_predictor_bound``: the bound at the predictor's lag (``[predictor]``,
    else ``[controller]``, frames at the loop rate) per separation, keyed by its lambda/D; null
    where it is infinite (pure frozen flow) or beyond the DM."""
    ctrl = cfg.predictor or cfg.controller
    bound = perfect_predictor_bound(cfg.atmosphere, diameter_m, 0.5 / cfg.dm.pitch_m,
                                    ctrl.lag / cfg.wfs.frame_rate_hz, SUMMARY_SEPARATIONS_LOD)
    return {str(s): (float(b) if np.isfinite(b) else None) for s, b in zip(SUMMARY_SEPARATIONS_LOD, bound)}
