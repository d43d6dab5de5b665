"""Intervals on contrast gains: what the finite number of apertures, the fake-companion
throughput and (with replicas) the spread between independent skies allow us to claim.

A contrast gain at a separation is G = C_int / C_pred = (s_int T_pred) / (s_pred T_int): the
threshold and ``starphot`` cancel (identical settings), leaving the two ring noises s (std of
n aperture sums) and the two ADI throughputs T. We work with ln G.

* **Noise.** For n independent Gaussian aperture sums, var(ln s) = psi'((n - 1) / 2) / 4 (the
  chi-square law of a sample variance; 1 / (2 (n - 1)) at large n, written below for short). Two things correlate them. Neighbouring apertures of a
  ring (a FWHM apart) share speckles: for Gaussian sums of correlation R(d) at distance d,
  var(ln s) = S(0) / (2 (n - 1)) with S(d) = sum_j R(sqrt(d^2 + (j a)^2))^2 over the ring's
  apertures j (spacing a); and the two halves share speckles (static and quasi-static ones
  always, the turbulence too in the paired protocol): cov(ln s_int, ln s_pred) = S_ip(0) /
  (2 (n - 1)) with the cross-correlation R_ip. So var(ln s_int - ln s_pred) = (S_ii + S_pp -
  2 S_ip) / (2 (n - 1)). The R are measured on the two final frames themselves (their maps of
  aperture sums, each divided by its radial profile of standard deviation), so nothing is
  assumed about the speckles, and locally, in an annulus of +-1.5 FWHM about each separation
  (the halves share static speckles inside and less further out); each R^2 is the product of
  the estimates from the two halves of the annulus, since the square of one estimate is biased
  up by its noise. Samples at radial distance d covary by the same formula at d.
* **Throughput.** Each branch of fake companions measures T independently, and puts its
  companions at the same positions in both halves: var(ln T_int - ln T_pred) =
  var_branches(ln T_int,b - ln T_pred,b) / n_branch (ddof 1) at each throughput sample,
  interpolated linearly onto the noise samples (the halves' errors correlate, 0.87-0.99 in the
  paired protocol, so adding each half's variance was about twice too wide; issue 19). With one
  branch it cannot be measured and counts as 0 (the summary says so).
* **A separation range** (the mean of ln G over 3-7 lambda/D): the variance of the mean of the
  samples, with the noise covariance between samples above and the throughput errors of the
  fake-companion separations (independent) carried through the linear interpolation.
* **Replicas** (independent skies): the mean of the replicas' ln G, with the within-replica
  variance / R, unless Cochran's Q test (20 %) finds the replicas spread more than their own
  errors allow (the sky itself varies between them): then the between-replica variance / R
  (ddof 1), with Student-t quantiles (R - 1 degrees of freedom).

``tests/test_uncertainty.py`` checks the coverage: on synthetic cubes with a known true gain,
the 68 % interval holds it in 68 +- 8 % of 200 draws. Intervals are central, in ln G.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special, stats

#: coverage of the two intervals reported
LEVELS = (0.68, 0.95)
#: throughputs are floored here before the logarithm (a branch fully subtracted)
MIN_THROUGHPUT = 0.01


def quantile(level: float, dof: float | None = None) -> float:
    """Half-width, in standard errors, of a central interval at ``level`` coverage (normal, or
    Student-t with ``dof`` degrees of freedom)."""
    p = 0.5 + level / 2
    return float(stats.norm.ppf(p) if dof is None else stats.t.ppf(p, dof))


@dataclass(frozen=True)
class Estimate:
    """A natural-log quantity ``log`` with its standard error ``sd`` and the degrees of freedom
    of its quantiles (``None``: normal)."""

    log: float
    sd: float
    dof: float | None = None

    def interval(self, level: float = 0.68) -> tuple[float, float]:
        """Central interval of ln-value at ``level`` coverage."""
        if not (np.isfinite(self.log) and np.isfinite(self.sd)):
            return float("nan"), float("nan")
        q = quantile(level, self.dof)
        return self.log - q * self.sd, self.log + q * self.sd

    @classmethod
    def from_interval(cls, log: float, lo: float, hi: float, level: float = 0.68) -> "Estimate":
        """The Estimate whose normal ``level`` interval is [lo, hi] (all natural logs)."""
        return cls(float(log), float((hi - lo) / (2 * quantile(level))))

    def as_gain(self) -> dict:
        """The gain exp(log) with its 68 % and 95 % intervals (``gain_lo68``...)."""
        out = {"gain": float(np.exp(self.log))}
        for level in LEVELS:
            lo, hi = self.interval(level)
            tag = int(round(100 * level))
            out[f"gain_lo{tag}"], out[f"gain_hi{tag}"] = float(np.exp(lo)), float(np.exp(hi))
        return out

    def as_log(self) -> dict:
        """ln-value with its 68 % and 95 % intervals (``log_lo68``...)."""
        out = {"log": float(self.log), "sd": float(self.sd)}
        for level in LEVELS:
            lo, hi = self.interval(level)
            tag = int(round(100 * level))
            out[f"log_lo{tag}"], out[f"log_hi{tag}"] = float(lo), float(hi)
        return out


#: correlations are measured out to this many FWHM (beyond, the speckles are independent)
CORRELATION_FWHM = 3.0
#: and over annuli of this half-width (FWHM) about each separation (issue 19: local, not one
#: value over the whole curve; 1.5 FWHM holds enough apertures for R at 3 lambda/D)
LOCAL_FWHM = 1.5


def aperture_sum_map(frame: np.ndarray, fwhm_px: float) -> np.ndarray:
    """The sum over a FWHM-diameter disk around every pixel (frame units)."""
    from scipy.signal import fftconvolve

    h = int(np.ceil(fwhm_px / 2))
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1]
    disk = (np.hypot(yy, xx) <= fwhm_px / 2).astype(float)
    return fftconvolve(np.nan_to_num(np.asarray(frame, dtype=float)), disk, mode="same")


def _rings(n: int) -> np.ndarray:
    """Each pixel's 1-px ring (its distance from the star at (n/2, n/2), rounded)."""
    yy, xx = np.mgrid[:n, :n] - n // 2
    return np.rint(np.hypot(yy, xx)).astype(int)


def _standardised(frame: np.ndarray, fwhm_px: float, r_min: float, r_max: float):
    """Aperture-sum map minus its ring mean, over its ring std (1-px rings), 0 outside
    [r_min, r_max]; and the mask."""
    amap = aperture_sum_map(frame, fwhm_px)
    ring = _rings(frame.shape[0])
    mask = (ring >= r_min) & (ring <= r_max)
    z = np.zeros_like(amap)
    for r in np.unique(ring[mask]):
        sel = ring == r
        sd = amap[sel].std()
        if sd > 0:
            z[sel] = (amap[sel] - amap[sel].mean()) / sd
    return np.where(mask, z, 0.0), mask.astype(float)


def _correlation_profiles(za: np.ndarray, zb: np.ndarray, mask: np.ndarray, fwhm_px: float):
    """R_aa(d), R_bb(d), R_ab(d) for d = 0, 1, ... px of two standardised aperture-sum maps over
    ``mask``: their correlation at a shift of d (isotropic average, 1-px bins), out to
    :data:`CORRELATION_FWHM` FWHM."""
    n = za.shape[0]
    fa, fb, fm = (np.fft.rfft2(x, s=(2 * n, 2 * n)) for x in (za, zb, mask))
    counts = np.fft.irfft2(fm * np.conj(fm), s=(2 * n, 2 * n))
    shift = np.hypot(*np.meshgrid(np.fft.fftfreq(2 * n, 1 / (2 * n)), np.fft.fftfreq(2 * n, 1 / (2 * n)),
                                  indexing="ij"))
    d_max = int(np.ceil(CORRELATION_FWHM * fwhm_px))
    bins = np.rint(shift).astype(int)
    good = (counts > 0.05 * counts.max()) & (bins <= d_max)
    out = []
    for x, y in ((fa, fa), (fb, fb), (fa, fb)):
        corr = np.fft.irfft2(x * np.conj(y), s=(2 * n, 2 * n)) / np.maximum(counts, 1.0)
        prof = np.bincount(bins[good], corr[good], minlength=d_max + 1)
        num = np.bincount(bins[good], minlength=d_max + 1)
        out.append(prof[:d_max + 1] / np.maximum(num[:d_max + 1], 1))
    return tuple(out)


def _s(corr: np.ndarray, d: float, spacing: float, n_ap: int, auto: bool, corr2: np.ndarray | None = None) -> float:
    """S(d) = sum_j R(sqrt(d^2 + (j a)^2))^2 over the ring's apertures (R = 0 beyond the
    measured range; R(0) = 1 for an autocorrelation); with ``corr2``, a second, independent
    estimate of R, the sum of the products R R2 instead (unbiased)."""
    j = np.arange(-(n_ap // 2), n_ap - n_ap // 2)
    dist = np.hypot(d, j * spacing)
    r = np.interp(dist, np.arange(len(corr)), corr, right=0.0)
    r2 = r if corr2 is None else np.interp(dist, np.arange(len(corr2)), corr2, right=0.0)
    if auto:
        r[dist == 0] = 1.0
        r2[dist == 0] = 1.0
    return float(np.sum(r * r2))


def local_correlations(curve_int, curve_pred) -> tuple[np.ndarray, list]:
    """The correlations measured locally: in annuli of +-:data:`LOCAL_FWHM` FWHM about centres one
    FWHM apart over the curve's separations; returns the centres (px) and, per centre, two
    independent (R_aa, R_bb, R_ab), one from each half of the annulus (rows above and below the
    star), whose product is an unbiased estimate of R^2 where the square of one estimate is biased
    up by its noise (by ~1 / the speckles in the annulus: a narrow annulus gave intervals 20 % too
    wide, issue 19). How much the halves share varies with the separation (static speckles inside,
    the turbulence's own further out), so one value over the whole curve misstates both ends. The
    frames are standardised once (per 1-px ring, so an annulus's values do not depend on the
    others)."""
    sep = np.asarray(curve_int.sep_px, dtype=float)
    fwhm = curve_int.fwhm_px
    centres = np.arange(sep.min(), sep.max() + fwhm, fwhm)
    r_min, r_max = np.maximum(centres - LOCAL_FWHM * fwhm, 0), centres + LOCAL_FWHM * fwhm
    za, _ = _standardised(curve_int.final_frame, fwhm, r_min.min(), r_max.max())
    zb, _ = _standardised(curve_pred.final_frame, fwhm, r_min.min(), r_max.max())
    ring = _rings(za.shape[0])
    upper = (np.arange(za.shape[0]) - za.shape[0] // 2)[:, None] >= 0
    local = []
    for lo, hi in zip(r_min, r_max):
        annulus = (ring >= lo) & (ring <= hi)
        local.append(tuple(_correlation_profiles(za * m, zb * m, m, fwhm)
                           for m in ((annulus & upper).astype(float), (annulus & ~upper).astype(float))))
    return centres, local


def noise_covariance(curve_int, curve_pred) -> np.ndarray:
    """Covariance matrix of ln s_int - ln s_pred between the noise samples (module docstring),
    the correlations of the annulus centred nearest to the samples' mean separation."""
    sep = np.asarray(curve_int.sep_px, dtype=float)
    fwhm = curve_int.fwhm_px
    centres, local = local_correlations(curve_int, curve_pred)
    n_ap = np.array([min(len(a), len(b)) for a, b in zip(curve_int.ring_sums, curve_pred.ring_sums)])
    spacing = 2 * np.pi * sep / np.maximum(n_ap, 1)
    m = len(sep)
    cov = np.zeros((m, m))
    for k in range(m):
        for l in range(k, m):
            d = abs(sep[k] - sep[l])
            if d > CORRELATION_FWHM * fwhm:
                continue
            n_kl, a = 0.5 * (n_ap[k] + n_ap[l]), 0.5 * (spacing[k] + spacing[l])
            n_j = int(round(n_kl))
            (aa, bb, ab), (aa2, bb2, ab2) = local[int(np.argmin(np.abs(centres - 0.5 * (sep[k] + sep[l]))))]
            s = (_s(aa, d, a, n_j, True, aa2) + _s(bb, d, a, n_j, True, bb2) - 2 * _s(ab, d, a, n_j, False, ab2))
            cov[k, l] = cov[l, k] = max(s, 0.0) * log_std_variance(n_kl) if n_kl > 2 else np.nan
    return cov


def log_std_variance(n: float) -> float:
    """var(ln s) of the standard deviation s of n independent Gaussian values, exactly:
    (n - 1) s^2 / sigma^2 is chi-square with n - 1 degrees of freedom, whose log has variance
    psi'((n - 1) / 2), so var(ln s) = psi'((n - 1) / 2) / 4 (1 / (2 (n - 1)) is its large-n
    limit, 7 % low at n = 15)."""
    return float(special.polygamma(1, (n - 1) / 2.0) / 4.0)


def throughput_log_variance(curve) -> np.ndarray:
    """var(ln T_b mean) at each fake-companion separation of a curve (0 with a single branch)."""
    branches = curve.throughput_branches
    if branches is None or branches.shape[0] < 2:
        return np.zeros(0 if branches is None else branches.shape[1])
    logs = np.log(np.maximum(branches, MIN_THROUGHPUT))
    return logs.var(axis=0, ddof=1) / branches.shape[0]


def _interp_weights(x: np.ndarray, xp: np.ndarray) -> np.ndarray:
    """Matrix W with W @ f(xp) = np.interp(x, xp, f(xp)) (linear interpolation, held at the ends)."""
    eye = np.eye(len(xp))
    return np.array([np.interp(x, xp, eye[i]) for i in range(len(xp))]).T


def paired_throughput_log_variance(curve_int, curve_pred) -> np.ndarray | None:
    """var of the mean over branches of ln T_int,b - ln T_pred,b at each fake-companion separation,
    from the branch-wise differences (ddof 1): each branch puts its companions at the same
    positions in both halves, so the halves' throughput errors correlate (0.87-0.99 measured in
    the paired protocol) and their difference scatters less than either. None when the halves'
    branches do not match one to one (then each half's variance adds)."""
    a, b = curve_int.throughput_branches, curve_pred.throughput_branches
    if a is None or b is None or a.shape != b.shape or a.shape[0] < 2 or not np.allclose(
            curve_int.throughput_sep_px, curve_pred.throughput_sep_px):
        return None
    diff = np.log(np.maximum(a, MIN_THROUGHPUT)) - np.log(np.maximum(b, MIN_THROUGHPUT))
    return diff.var(axis=0, ddof=1) / a.shape[0]


def log_gain_covariance(curve_int, curve_pred) -> np.ndarray:
    """Covariance of ln G between the separation samples of a pair of curves with identical
    settings: the noise part plus the throughputs' (module docstring), from the branch-wise
    differences of the halves where their branches match."""
    cov = noise_covariance(curve_int, curve_pred)
    paired = paired_throughput_log_variance(curve_int, curve_pred)
    terms = [(curve_int, paired)] if paired is not None else [(c, throughput_log_variance(c))
                                                               for c in (curve_int, curve_pred)]
    for curve, var_t in terms:
        if var_t.size:
            w = _interp_weights(np.asarray(curve.sep_px, float), np.asarray(curve.throughput_sep_px, float))
            cov = cov + (w * var_t) @ w.T
    return cov


def at_separation(sep: np.ndarray, log_gain: np.ndarray, cov: np.ndarray, at: float) -> Estimate:
    """ln G and its error at ``at`` (same unit as ``sep``): linear interpolation between the
    neighbouring samples; NaN outside the sampled range."""
    sep, log_gain = np.asarray(sep, dtype=float), np.asarray(log_gain, dtype=float)
    ok = np.isfinite(log_gain) & np.isfinite(np.diag(cov))
    if not np.any(ok) or not sep[ok].min() <= at <= sep[ok].max():
        return Estimate(float("nan"), float("nan"))
    w = np.zeros(len(sep))
    w[ok] = _interp_weights(np.array([at]), sep[ok])[0]
    return _linear(w, log_gain, cov)


def over_range(sep: np.ndarray, log_gain: np.ndarray, cov: np.ndarray, lo: float, hi: float) -> Estimate:
    """Mean ln G over the samples in [lo, hi] (same unit as ``sep``), with the variance of the
    mean from the covariance between samples; NaN unless the samples reach both ends."""
    sep, log_gain = np.asarray(sep, dtype=float), np.asarray(log_gain, dtype=float)
    inside = (sep >= lo) & (sep <= hi)
    ok = np.isfinite(log_gain) & np.isfinite(np.diag(cov))
    if not np.any(inside) or sep.max() < hi or sep.min() > lo or not np.all(ok[inside]):
        return Estimate(float("nan"), float("nan"))
    return _linear(inside / inside.sum(), log_gain, cov)


def _linear(w: np.ndarray, values: np.ndarray, cov: np.ndarray) -> Estimate:
    keep = w != 0
    w, values, cov = w[keep], values[keep], cov[np.ix_(keep, keep)]
    return Estimate(float(w @ values), float(np.sqrt(max(w @ cov @ w, 0.0))))


#: significance of Cochran's Q test for a spread between replicas beyond their own errors (20 %:
#: with 4 replicas, 5 % misses too many real spreads; 20 % covers 68-72 % whatever the spread)
HETEROGENEITY_P = 0.2


def combine(estimates: list[Estimate]) -> Estimate:
    """Replicas (independent skies) combined: the mean ln, with the within-replica error
    sqrt(mean sd^2 / R) unless Cochran's Q (sum of squared deviations over the claimed
    variances, chi-square with R - 1 dof when the replicas agree) says at the 20 % level that they
    spread more than their errors allow; then the between-replica error sqrt(var / R) (ddof 1)
    with Student-t quantiles of R - 1 dof. One replica is returned as it is."""
    good = [e for e in estimates if np.isfinite(e.log) and np.isfinite(e.sd)]
    if not good:
        return Estimate(float("nan"), float("nan"))
    if len(good) == 1:
        return good[0]
    logs, sds = np.array([e.log for e in good]), np.array([e.sd for e in good])
    r, mean = len(good), float(logs.mean())
    within = float(np.mean(sds ** 2)) / r
    q = float(np.sum((logs - mean) ** 2 / np.maximum(sds ** 2, 1e-300)))
    if q > stats.chi2.ppf(1 - HETEROGENEITY_P, r - 1):
        return Estimate(mean, float(np.sqrt(logs.var(ddof=1) / r)), dof=r - 1)
    return Estimate(mean, float(np.sqrt(within)))


def log_ratio_of_medians(series_a: np.ndarray, series_b: np.ndarray, n_blocks: int,
                         paired: bool = False) -> Estimate:
    """ln(median a / median b) of two telemetry streams, with an error from ``n_blocks``
    contiguous blocks of each (e.g. one per science frame, whose AO segments are far apart in
    time): the variance of ln(block median) across blocks / n_blocks, a and b added.

    ``paired``: the streams are sample for sample the same stretch of sky (the paired protocol;
    equal lengths), so their block medians share the turbulence's fluctuation: the variance is
    the jackknife's, each block left out of both streams at once, which leaves it out."""
    a, b = np.asarray(series_a, dtype=float), np.asarray(series_b, dtype=float)
    if paired and len(a) != len(b):
        raise ValueError(f"paired streams must have the same length, not {len(a)} and {len(b)}")
    if paired:
        keep = np.isfinite(a) & (a > 0) & np.isfinite(b) & (b > 0)
        a, b = a[keep], b[keep]
    else:
        a, b = a[np.isfinite(a) & (a > 0)], b[np.isfinite(b) & (b > 0)]
    value = float(np.log(np.median(a) / np.median(b))) if len(a) and len(b) else float("nan")
    if n_blocks < 2 or len(a) < 2 * n_blocks or len(b) < 2 * n_blocks:
        return Estimate(value, float("nan"))
    if paired:  # the same block left out of both: a delete-a-block jackknife of the statistic itself
        blocks = np.array_split(np.arange(len(a)), n_blocks)
        loo = np.array([np.log(np.median(np.delete(a, blk)) / np.median(np.delete(b, blk))) for blk in blocks])
        var = (n_blocks - 1) / n_blocks * np.sum((loo - loo.mean()) ** 2)
    else:
        var = sum(np.var([np.log(np.median(blk)) for blk in np.array_split(x, n_blocks)], ddof=1) / n_blocks
                  for x in (a, b))
    return Estimate(value, float(np.sqrt(var)))
