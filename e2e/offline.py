"""A predictor evaluated offline on recorded POL telemetry, as the paper (Sec. 3.2) and the Keck
team's filter tool (``k2ao_compute_filter.py``) do: train on the first frames, predict the rest.

The errors (per frame and actuator, nm of OPD) at the prediction lag L (frames):

- hold: ``w(t + L) - w(t)``, what a loop that applies the last measured turbulence leaves (the
  integrator's view; the Keck tool's "error without prediction");
- predictor: ``w(t + L) - w_hat(t + L | h(t))``, EOF (Eq. 4, fitted once on the training
  frames) or RLMMSE (Eqs. 5-7, its recursion started on the training frames and run on, causally,
  over the test frames: each prediction uses only frames before it, as on sky).

Never on the training frames: the first prediction is made at the test frame whose history
``h(t)`` lies wholly after the training frames.

Each ratio ``gain = rms_hold / rms_pred`` has a 68 % interval from a delete-a-block jackknife of
``ln gain`` over ``BLOCKS`` contiguous blocks of the test frames, both errors left out together
(they share the sky); it covers the sampling noise of the test stretch, not the turbulence's
change from one night to the next. The same per band:

- spatial frequency: each error frame as a map on the DM grid, its 2-D FFT binned in
  ``|k| D`` (lambda/D: a speckle at theta lambda/D comes from the spatial frequency theta / D),
  one bin per lambda/D up to the grid's Nyquist frequency;
- temporal frequency: the Hann-windowed periodogram of each block, binned in ``TEMPORAL_BANDS_HZ``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pipelines.pol_input import KECK_VOLTS_TO_OPD_UM

from .control import regressors as reg
from .telescope import KECK_DIAMETER_M  # the spatial bands are in lambda/D of Keck's pupil

BLOCKS = 20
"""Contiguous blocks of the test frames for the jackknife (choice: at 1 kHz and 30 000 test
frames, 1.5 s each, longer than the turbulence's correlation over the lag, so nearly independent)."""

TEMPORAL_BANDS_HZ = (0.0, 1.0, 10.0, 30.0, 100.0, 300.0)
"""Edges of the temporal-frequency bands (Hz), the last to the Nyquist frequency (choice: the
servo's rejection crosses 1 near 30-60 Hz at Keck's 1 kHz; docs/SCIENCE.md)."""

MIN_TEST_FRAMES = 200
"""Fewer test frames are refused (choice: 10 per block of the jackknife at the least)."""


@dataclass
class OfflineResult:
    """``summary`` (predict.json's content) and the arrays of the PSD figure."""

    summary: dict
    frequency_hz: np.ndarray
    psd_pol: np.ndarray
    psd_hold: np.ndarray
    psd_pred: np.ndarray


def _fit_and_predict(ctrl, w_v: np.ndarray, n_train: int, actuator_ij: np.ndarray) -> tuple[np.ndarray, float]:
    """Predictions ``out[t]`` of ``w(t + lag)`` (V) for every frame, and the fit's seconds."""
    t0 = time.perf_counter()
    if ctrl.kind == "eof":
        from .control.eof import EOFPredictor

        model = EOFPredictor(ctrl.order, ctrl.alpha, ctrl.lag, ctrl.spatial_order, actuator_ij, relative_alpha=True)
        model.fit(w_v[:n_train])
        fit_s = time.perf_counter() - t0
        return model.predict_series(w_v), fit_s
    from .control.rlmmse import RLMMSEPredictor

    model = RLMMSEPredictor(ctrl.order, max(ctrl.spatial_order, 1), ctrl.lag, actuator_ij, ctrl.forgetting,
                            ctrl.delta)
    out = model.run_series(w_v)
    return out, time.perf_counter() - t0


def _spatial_bins(across: int, pitch_m: float, diameter_m: float):
    """(band index of each 2-D FFT cell of the DM grid (-1: k = 0), band edges in lambda/D)."""
    k = np.fft.fftfreq(across, pitch_m)
    kk = np.hypot(*np.meshgrid(k, k, indexing="ij")).ravel() * diameter_m  # lambda/D
    top = int(np.floor(diameter_m / (2 * pitch_m)))  # the grid's Nyquist frequency, whole lambda/D
    edges = np.arange(0, top + 1, dtype=float)
    band = np.where(kk > 0, np.minimum(np.floor(kk).astype(int), top - 1), -1)
    return band, edges


def _band_powers(err: np.ndarray, actuator_ij, across: int, band: np.ndarray, n_bands: int) -> np.ndarray:
    """Sum over the frames of ``err`` (frames, m) of the squared error in each spatial band
    (Parseval: the bands of one frame add up to its sum of squares over the actuators, less the
    mean over the grid, k = 0)."""
    maps = np.zeros((len(err), across, across), dtype=np.float32)
    maps[:, actuator_ij[:, 0], actuator_ij[:, 1]] = err
    power = np.abs(np.fft.fft2(maps, axes=(1, 2)).reshape(len(err), -1)) ** 2 / (across * across)
    return np.array([power[:, band == b].sum() for b in range(n_bands)])


def _temporal_powers(err: np.ndarray, rate_hz: float, edges_hz: np.ndarray) -> np.ndarray:
    """Power of one block's errors (frames, m) in each temporal band, summed over the actuators:
    the Hann-windowed one-sided periodogram, scaled by ``1 / sum(window^2)`` so that its bins add
    up to the block's sum of squares (Parseval, for a stationary error)."""
    n = len(err)
    window = np.hanning(n + 2)[1:-1, None]  # no zero end points: every frame counts
    spec = np.abs(np.fft.rfft(err * window, axis=0)) ** 2
    spec[1:(n + 1) // 2] *= 2  # one-sided: the negative frequencies folded in
    total = spec.sum(axis=1) / np.sum(window ** 2)
    freq = np.fft.rfftfreq(n, 1.0 / rate_hz)
    return np.array([total[(freq >= lo) & (freq < hi)].sum() for lo, hi in zip(edges_hz[:-1], edges_hz[1:])])


def _jackknife(hold: np.ndarray, pred: np.ndarray) -> tuple[float, float, float]:
    """(gain, lo, hi) of ``sqrt(sum hold / sum pred)`` from per-block sums (blocks on axis 0):
    the delete-a-block jackknife's standard error of ``ln gain``, 68 % (+-1 sigma)."""
    value = 0.5 * np.log(hold.sum(axis=0) / pred.sum(axis=0))
    k = len(hold)
    loo = 0.5 * np.log((hold.sum(axis=0) - hold) / (pred.sum(axis=0) - pred))
    sd = np.sqrt((k - 1) / k * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))
    return np.exp(value), np.exp(value - sd), np.exp(value + sd)


def evaluate(pol, ctrl, diameter_m: float = KECK_DIAMETER_M,
             volts_to_opd_um: float = KECK_VOLTS_TO_OPD_UM) -> OfflineResult:
    """Train ``ctrl`` (a predictor's ``ControllerConfig``: kind, order, lag, alpha or delta, ...) on the
    first ``ctrl.training_frames`` frames of ``pol`` (:class:`pipelines.pol_input.PolTelemetry`,
    every loop frame), predict the rest, and compare with holding the last value (module
    docstring). The POL is handed to the predictors in volts (``volts_to_opd_um``, Keck's 0.6)
    so that RLMMSE's absolute ``delta`` keeps its meaning."""
    from pipelines.errors import PipelineInputError

    if pol.decimation != 1:
        raise PipelineInputError(f"The POL of {pol.path} keeps one frame in {pol.decimation}: a prediction "
                                 f"{ctrl.lag:g} frames ahead needs every loop frame.")
    n = pol.n_frames
    lag_ceil = reg.lag_frames(ctrl.lag)
    n_train = int(ctrl.training_frames)
    n_test = n - n_train - (ctrl.order - 1) - lag_ceil
    if n_test < max(MIN_TEST_FRAMES, 2 * BLOCKS):
        raise PipelineInputError(
            f"The POL of {pol.path} has {n} frames: training on {n_train} (predictor.training_frames) leaves "
            f"{max(n_test, 0)} to test on, fewer than {max(MIN_TEST_FRAMES, 2 * BLOCKS)}; record longer or set a "
            "smaller predictor.training_frames.")
    w_v = pol.pol_m.astype(np.float64) / (volts_to_opd_um * 1e-6)
    pred_v, fit_s = _fit_and_predict(ctrl, w_v, n_train, pol.actuator_ij)
    target = reg.targets(w_v, ctrl.lag)
    first = n_train + ctrl.order - 1  # h(t) wholly after the training frames
    rows = slice(first, first + n_test)
    to_nm = volts_to_opd_um * 1e3
    err_hold = ((target[rows] - w_v[rows]) * to_nm).astype(np.float32)
    err_pred = ((target[rows] - pred_v[rows]) * to_nm).astype(np.float32)
    summary = {"predictor": ctrl.kind, "order": ctrl.order, "lag_frames": ctrl.lag,
               **({"delta": ctrl.delta} if ctrl.kind == "rlmmse" else {"alpha": ctrl.alpha}),
               "spatial_order": ctrl.spatial_order, "train_frames": n_train, "test_frames": n_test,
               "first_test_frame": first, "frame_rate_hz": pol.frame_rate_hz, "actuators": int(pol.pol_m.shape[1]),
               "fit_seconds": fit_s, "telemetry": pol.path, "telemetry_kind": pol.kind,
               "interval": f"68 %, delete-a-block jackknife over {BLOCKS} blocks of the test frames "
                           "(sampling noise of the test stretch)"}
    summary.update(_tables(err_hold, err_pred, pol, diameter_m))
    freq, psds = _psds(np.asarray(w_v[rows] * to_nm, dtype=np.float32), err_hold, err_pred, pol.frame_rate_hz)
    return OfflineResult(summary, freq, *psds)


def _tables(err_hold: np.ndarray, err_pred: np.ndarray, pol, diameter_m: float) -> dict:
    band, edges = _spatial_bins(pol.actuators_across, pol.pitch_m, diameter_m)
    t_edges = np.array([e for e in TEMPORAL_BANDS_HZ if e < pol.frame_rate_hz / 2] + [pol.frame_rate_hz / 2 + 1e-9])
    blocks = np.array_split(np.arange(len(err_hold)), BLOCKS)
    tot, spa, tem = ([], []), ([], []), ([], [])
    for blk in blocks:
        for i, err in enumerate((err_hold[blk], err_pred[blk])):
            tot[i].append(float(np.sum(err.astype(np.float64) ** 2)))
            spa[i].append(_band_powers(err, pol.actuator_ij, pol.actuators_across, band, len(edges) - 1))
            tem[i].append(_temporal_powers(err.astype(np.float64), pol.frame_rate_hz, t_edges))
    m, n_test = err_hold.shape[1], len(err_hold)
    hold_tot, pred_tot = np.array(tot[0]), np.array(tot[1])
    gain, lo, hi = _jackknife(hold_tot, pred_tot)
    out = {"rms_hold_nm": float(np.sqrt(hold_tot.sum() / (n_test * m))),
           "rms_pred_nm": float(np.sqrt(pred_tot.sum() / (n_test * m))),
           "gain": float(gain), "gain_lo": float(lo), "gain_hi": float(hi)}
    out["spatial_bands"] = _band_table(np.array(spa[0]), np.array(spa[1]), edges, "lod", n_test * m)
    out["temporal_bands"] = _band_table(np.array(tem[0]), np.array(tem[1]), t_edges, "hz", n_test * m)
    return out


def _band_table(hold: np.ndarray, pred: np.ndarray, edges: np.ndarray, unit: str, count: int) -> list[dict]:
    """One row per band: its edges, the RMS of each error in it (nm per actuator, its share of the
    total) and the gain with its interval (None where either error has no power)."""
    rows = []
    with np.errstate(divide="ignore", invalid="ignore"):
        gain, lo, hi = _jackknife(hold, pred)
    for b in range(hold.shape[1]):
        ok = hold[:, b].sum() > 0 and pred[:, b].sum() > 0
        rows.append({f"lo_{unit}": float(edges[b]), f"hi_{unit}": float(round(edges[b + 1], 6)),
                     "rms_hold_nm": float(np.sqrt(hold[:, b].sum() / count)),
                     "rms_pred_nm": float(np.sqrt(pred[:, b].sum() / count)),
                     "gain": float(gain[b]) if ok else None, "gain_lo": float(lo[b]) if ok else None,
                     "gain_hi": float(hi[b]) if ok else None})
    return rows


def _psds(pol_nm: np.ndarray, err_hold: np.ndarray, err_pred: np.ndarray, rate_hz: float):
    """Welch PSDs (nm^2/Hz, one-sided, mean over actuators) of the POL and of both errors
    (:func:`pipelines.telemetry.welch_psd`, as ``Run.psd``)."""
    from pipelines.telemetry import welch_psd

    curves = [welch_psd(x, rate_hz) for x in (pol_nm, err_hold, err_pred)]
    return curves[0][0], [p for _, p in curves]
