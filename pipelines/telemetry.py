"""Analysis of AO telemetry (the paper's Sec. 5 and Table 1), on plain arrays.

* RMS time series of the filtered and full closed-loop residuals ``CL_filt``, ``CL_full`` (nm);
* normalised histograms (counts / total, so the bins sum to 1, as in the paper's figures);
* Table 1: ratios integrator / predictor of the medians and of the standard deviations;
* Welch power spectral densities of vector streams (``CL_FILT``, ``POL``), in nm^2/Hz of OPD,
  averaged over actuators;
* seeing against ``CL_filt`` in 10-s bins (the paper's summary figure);
* the Strehl ratio of non-coronagraphic frames against a perfect PSF.

Ratios are defined so that a value above 1 means the predictor does better (as in Table 1).
"""
from __future__ import annotations

import numpy as np
from scipy import signal

from .errors import PipelineInputError


# --------------------------------------------------------------------------------------------
# time series and histograms


def true_intervals(time_s: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    """``[(t_start, t_end), ...]`` (s) of the runs where ``flag`` is true (e.g. predictor on)."""
    time_s, flag = np.asarray(time_s, dtype=float), np.asarray(flag, dtype=bool)
    if flag.size == 0:
        return []
    edges = np.flatnonzero(np.diff(flag.astype(int)))
    starts = [0] + list(edges + 1)
    out = []
    for i, s in enumerate(starts):
        e = starts[i + 1] - 1 if i + 1 < len(starts) else flag.size - 1
        if flag[s]:
            out.append((float(time_s[s]), float(time_s[e])))
    return out


def shared_bins(*samples: np.ndarray, n_bins: int = 40) -> np.ndarray:
    """Bin edges spanning all ``samples`` (so histograms of both controllers are comparable)."""
    values = np.concatenate([np.asarray(s, dtype=float).ravel() for s in samples])
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise PipelineInputError("Cannot histogram empty or all-NaN telemetry.")
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        hi = lo + 1.0
    return np.linspace(lo, hi, n_bins + 1)


def normalized_histogram(values: np.ndarray, bins: np.ndarray | int = 40
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``(probability, edges)``: counts per bin divided by the total count (sums to 1)."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise PipelineInputError("Cannot histogram empty or all-NaN telemetry.")
    counts, edges = np.histogram(values, bins=bins)
    total = counts.sum()
    if total == 0:
        raise PipelineInputError("No telemetry value falls inside the histogram bins.")
    return counts / total, edges


# --------------------------------------------------------------------------------------------
# Table 1


def ratio_of_medians(integrator: np.ndarray, predictor: np.ndarray) -> float:
    """median(integrator) / median(predictor) (> 1: the predictor's residual is smaller)."""
    return float(np.nanmedian(integrator) / np.nanmedian(predictor))


def ratio_of_stds(integrator: np.ndarray, predictor: np.ndarray) -> float:
    """std(integrator) / std(predictor), ddof=1 (> 1: the predictor is steadier)."""
    return float(np.nanstd(integrator, ddof=1) / np.nanstd(predictor, ddof=1))


def table1_ratios(filt_int: np.ndarray, filt_pred: np.ndarray, full_int: np.ndarray,
                  full_pred: np.ndarray, ref_int: np.ndarray | None = None,
                  ref_pred: np.ndarray | None = None) -> dict[str, float]:
    """The measured-performance columns of the paper's Table 1 (CL_filt and CL_full RMS, nm),
    and, when given, the same of CL_ref (both controllers through one reference CM).

    Keys: ``filt_median_ratio``, ``filt_std_ratio``, ``full_median_ratio``, ``full_std_ratio``
    (and ``ref_median_ratio``, ``ref_std_ratio``).
    """
    out = {"filt_median_ratio": ratio_of_medians(filt_int, filt_pred),
           "filt_std_ratio": ratio_of_stds(filt_int, filt_pred),
           "full_median_ratio": ratio_of_medians(full_int, full_pred),
           "full_std_ratio": ratio_of_stds(full_int, full_pred)}
    if ref_int is not None and ref_pred is not None:
        out.update(ref_median_ratio=ratio_of_medians(ref_int, ref_pred), ref_std_ratio=ratio_of_stds(ref_int, ref_pred))
    return out


def table1_from_streams(streams: dict[str, np.ndarray]) -> dict[str, float]:
    """Table-1 ratios of one telemetry holding both controllers, split by ``predictor_on``
    (e.g. a ``pwfc simulate`` run that switches the predictor on half way)."""
    on = np.asarray(streams.get("predictor_on", []), dtype=bool)
    if on.size == 0 or on.all() or not on.any():
        raise PipelineInputError("The telemetry needs frames with and without predictor_on "
                                 "to compare the two controllers.")
    f, g = np.asarray(streams["cl_filt_nm"]), np.asarray(streams["cl_full_nm"])
    return table1_ratios(f[~on], f[on], g[~on], g[on])


# --------------------------------------------------------------------------------------------
# power spectral densities


def welch_psd(series: np.ndarray, sample_rate_hz: float, nperseg: int | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD along axis 0, averaged over the other axis (e.g. actuators).

    ``series`` is ``(n_samples,)`` or ``(n_samples, n_channels)`` in unit U; returns
    ``(frequency_hz, psd)`` with psd in U^2/Hz. Its integral over frequency is the mean square
    per channel. Hann window, 50 % overlap, ``nperseg`` = min(n_samples, 1024) by default.
    """
    x = np.asarray(series, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.shape[0] < 8:
        raise PipelineInputError(f"A PSD needs at least 8 samples, not {x.shape[0]}.")
    if not np.all(np.isfinite(x)):
        raise PipelineInputError("The telemetry vectors contain NaN or infinite values.")
    nperseg = min(x.shape[0], nperseg or 1024)
    freq, psd = signal.welch(x, fs=sample_rate_hz, nperseg=nperseg, axis=0,
                             detrend="constant", scaling="density")
    return freq, psd.mean(axis=1)


def vector_psd_nm(vectors_volts: np.ndarray, frame_rate_hz: float,
                  v2opd_um_per_volt: float = 0.6, decimate: int = 1,
                  nperseg: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD (nm^2/Hz of OPD, mean over actuators) of a ``(n_samples, n_act)`` volt stream.

    Volts become nm of OPD with ``v2opd_um_per_volt`` (0.6 um/V at Keck); a stream saved every
    ``decimate`` AO frames is sampled at ``frame_rate_hz / decimate``.
    """
    nm = np.asarray(vectors_volts, dtype=float) * (v2opd_um_per_volt * 1e3)
    return welch_psd(nm, frame_rate_hz / max(int(decimate), 1), nperseg)


# --------------------------------------------------------------------------------------------
# seeing against residual (summary figure)


def binned_means(time_s: np.ndarray, values: np.ndarray, bin_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Means of ``values`` in consecutive ``bin_s``-second bins: ``(bin centre time, mean)``."""
    time_s, values = np.asarray(time_s, dtype=float), np.asarray(values, dtype=float)
    if time_s.size == 0:
        return np.empty(0), np.empty(0)
    idx = np.floor((time_s - time_s[0]) / bin_s).astype(int)
    counts = np.bincount(idx)
    sums = np.bincount(idx, weights=values)
    keep = counts > 0
    centres = time_s[0] + (np.arange(counts.size) + 0.5) * bin_s
    return centres[keep], sums[keep] / counts[keep]


def seeing_vs_rms(time_s: np.ndarray, seeing_arcsec: np.ndarray, rms_nm: np.ndarray,
                  bin_s: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Seeing (arcsec) and ``CL_filt`` RMS (nm), both averaged in ``bin_s``-second bins.

    The paper resampled the RMS every 10 s and matched it to the CFHT seeing; here the seeing
    is a per-frame stream, so both are averaged over the same bins.
    """
    _, seeing = binned_means(time_s, seeing_arcsec, bin_s)
    _, rms = binned_means(time_s, rms_nm, bin_s)
    return seeing, rms


# --------------------------------------------------------------------------------------------
# Strehl ratio


def peak_to_total(frame: np.ndarray, background: float = 0.0) -> float:
    """Peak pixel over the total flux of a frame (after subtracting a uniform ``background``)."""
    f = np.asarray(frame, dtype=float) - background
    total = f.sum()
    if not np.isfinite(total) or total <= 0:
        raise PipelineInputError("A Strehl frame has no positive total flux.")
    return float(f.max() / total)


def strehl_ratio(frame: np.ndarray, perfect_psf: np.ndarray, background: float = 0.0) -> float:
    """Strehl ratio: (peak/total of the frame) / (peak/total of the perfect PSF).

    The perfect PSF must have the same pupil, Lyot stop and pixel scale (FORMATS.md
    ``psf_perfect.fits``), and both must contain (nearly) all the flux.
    """
    return peak_to_total(frame, background) / peak_to_total(perfect_psf)


def strehl_series(cube: np.ndarray, perfect_psf: np.ndarray, background: float = 0.0
                  ) -> np.ndarray:
    """Strehl ratio of every frame of a non-coronagraphic cube ``(n, ny, nx)``."""
    ref = peak_to_total(perfect_psf)
    return np.array([peak_to_total(f, background) / ref for f in np.asarray(cube)])
