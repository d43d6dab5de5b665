"""The boiling rate of POL telemetry from the roughness of its modes at a few milliseconds.

Translation is smooth in time, boiling is not. A frozen layer moves each spatial Fourier mode as
``exp(-2 pi i k.v t)``, so the structure function of a mode's coefficient,
``D_m(tau) = <|c_m(t + tau) - c_m(t)|^2>``, holds only even powers of tau (any stationary process
smooth in time does: its autocorrelation is even and smooth). The simulator's boiling (Srinath
et al. 2015: each mode an AR(1), ``exp(-tau / tau_k)``, ``tau_k = tau_c (|k| / k_c)^(-2/3)``,
``k_c = 1 / (2 pitch)``) adds ``2 S_m (1 - exp(-tau / tau_k))``: a term LINEAR in tau,
``2 S_m tau / tau_k``, that no translation, vibration or aliased frozen power makes. White noise
adds a constant. So, per mode, on lags of 1-8 ms (where ``k.v tau`` stays under half a cycle at
the DM's cutoff for a 58 m/s layer),

    D_m(tau) = n_m + b_m tau + a_m tau^2 + e_m tau^4,

and ``b_m = 2 S_m rate <(|k| / k_c)^(2/3)>_m`` (``rate = 1 / tau_c``, ``S_m`` the mode's power less
its noise, ``n_m / 2``, and the mean over the spatial frequencies the mode mixes, weighted as
:class:`pipelines.layer_model.LayerModel` weighs them). The rate is the least-squares fit of the
``b_m`` on ``2 S_m <(|k| / k_c)^(2/3)>_m`` over the modes: the strong, low-order modes, whose
rotation ``k.v tau`` is slowest and whose series is the most accurate, weigh most (choice; a
fit weighted by each mode's sampling variance gives the weak high orders, where the series is
least accurate, the weight, and fails: measured on the simulator's skies).

It needs no model of the layers: no wind, no share, no crossing of the taper. On the quickstart's
sky sampled at the actuators (tests/test_boiling.py) it reads 0.3, 1 and 3 s as 0.28, 1.02 and
3.5 s, and pure frozen flow as a rate of 1 / (200 s). Through a pyramid's closed loop the POL
shows half the roughness the sky has, likely because its optical gain below 1 passes the
turbulence's increments at that gain and the rest of the POL is the DM's own smooth past
(docs/SCIENCE.md, "What telemetry says"; ``pwfc sky-loop`` calibrates it).
"""
from __future__ import annotations

import numpy as np

ROUGHNESS_LAGS_S = (0.001, 0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.008)
"""Lags (s) of the structure functions: from one frame at 1 kHz to where a 58 m/s layer (the
fastest of KAON 303 with winds doubled) has turned 0.4 cycle at the DM's cutoff, 0.89 cycles/m
(choice; measured on the simulator's skies: 1-4, 1-5, 1-6 and 1-12 ms give the same rates to 7 %
at 0.3-1 s)."""

SERIES_POWERS = (0, 1, 2, 4)
"""The powers of tau in each mode's structure function: the noise, the boiling, and the
translation to fourth order."""

MIN_LAGS = 5
"""Fewest distinct lags (whole frames) the fit takes: one more than its terms."""

BLOCKS = 10
"""Blocks of the delete-a-block jackknife of the rate (sampling only; each block's structure
functions are its own, so no increment crosses a block's edge)."""


def k_moment(weights: np.ndarray, kx_fine: np.ndarray, ky_fine: np.ndarray, pitch_m: float) -> np.ndarray:
    """(modes,) ``<(|k| / k_c)^(2/3)>_m``: each mode's mean of the boiling law's scaling over the
    spatial frequencies it mixes, with the weights of :class:`pipelines.layer_model.LayerModel`."""
    cutoff = 0.5 / pitch_m
    return weights @ ((np.hypot(kx_fine, ky_fine) / cutoff) ** (2 / 3))


def structure_functions(coefficients: np.ndarray, lags_frames, blocks: int = BLOCKS) -> np.ndarray:
    """(blocks, 1 + lags, modes): each block's mode powers ``<|c_m|^2>`` and structure functions
    ``D_m(lag)`` of the mode coefficients (frames x modes, complex)."""
    c = np.asarray(coefficients, dtype=np.complex128)
    edges = np.linspace(0, len(c), blocks + 1).astype(int)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        b = c[lo:hi]
        rows = [np.mean(np.abs(b) ** 2, axis=0)]
        rows += [np.mean(np.abs(b[lag:] - b[:-lag]) ** 2, axis=0) for lag in lags_frames]
        out.append(rows)
    return np.array(out)


def rate_from(stats: np.ndarray, lags_s: np.ndarray, moment: np.ndarray) -> float:
    """The boiling rate (1/s) of one set of mode powers and structure functions (module docstring)."""
    power, d = stats[0], stats[1:]
    series = np.column_stack([np.asarray(lags_s, dtype=float) ** p for p in SERIES_POWERS])
    coef = np.linalg.lstsq(series, d, rcond=None)[0]
    noise, linear = coef[SERIES_POWERS.index(0)], coef[SERIES_POWERS.index(1)]
    scale = 2 * (power - noise / 2) * moment
    return float(np.sum(linear * scale) / np.sum(scale * scale))


def boiling_rate(coefficients: np.ndarray, frame_rate_hz: float, moment: np.ndarray,
                 blocks: int = BLOCKS) -> tuple[float, float]:
    """(rate 1/s, its jackknife sd) of the mode coefficients (frames x modes, complex) sampled
    at ``frame_rate_hz``: :func:`rate_from` on the pooled blocks, and on each block left out."""
    from .layer_model import lags_in_frames

    lags = lags_in_frames(ROUGHNESS_LAGS_S, frame_rate_hz)
    if len(lags) < MIN_LAGS:
        raise ValueError(f"{frame_rate_hz:g} Hz gives {len(lags)} lags within {ROUGHNESS_LAGS_S[-1] * 1e3:g} ms; "
                         f"the boiling fit needs {MIN_LAGS}")
    stats = structure_functions(coefficients, lags, blocks)
    seconds = lags / frame_rate_hz
    rate = rate_from(stats.mean(axis=0), seconds, moment)
    left_out = np.array([rate_from(np.delete(stats, b, axis=0).mean(axis=0), seconds, moment)
                         for b in range(blocks)])
    sd = float(np.sqrt((blocks - 1) / blocks * np.sum((left_out - left_out.mean()) ** 2)))
    return rate, sd
