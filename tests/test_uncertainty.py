"""Intervals with a known answer: on synthetic frames and cubes whose true contrast gain is
known, the 68 % interval must hold it in 68 +- 8 % of 200 draws (binomial sd 3.3 %: 2.4 sd).

The final frames are speckle-like Gaussian fields (white noise smoothed to the FWHM, so that
neighbouring apertures share speckles, with a bright inner halo), the predictor's equal to the
integrator's divided by the true gain in distribution; the two halves share a part rho of their
speckles (0: independent halves; 0.7: the paired protocol's common turbulence and statics).
"""
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from pipelines import contrast, process, uncertainty

SIZE, FWHM, TRUE_GAIN, DRAWS = 61, 3.0, 1.5, 200
_r = np.hypot(*(np.mgrid[:SIZE, :SIZE] - SIZE // 2))
HALO = 1 + 3 * np.exp(-_r / 8)


def speckles(rng, shape=(SIZE, SIZE)):
    """A unit-RMS Gaussian field smoothed to the FWHM, times the halo profile."""
    f = gaussian_filter(rng.standard_normal(shape), FWHM / 2.3548, axes=(-2, -1))
    return f / f.std() * HALO


def frame_pair(rng, rho):
    common = speckles(rng)
    a = TRUE_GAIN * (np.sqrt(rho) * common + np.sqrt(1 - rho) * speckles(rng))
    b = np.sqrt(rho) * common + np.sqrt(1 - rho) * speckles(rng)
    return a, b


def curve_of(frame, rng, throughput_sd=0.1):
    """A contrast curve of a final frame, with four throughput branches scattered log-normally
    around the same true throughput (0.6) for both halves."""
    sep, sums = contrast.ring_apertures(frame, FWHM, 1.0)
    fc_sep, _ = contrast.ring_apertures(frame, FWHM, FWHM)
    branches = 0.6 * np.exp(throughput_sd * rng.standard_normal((4, len(fc_sep))))
    noise = np.array([s.std() for s in sums])
    thr = np.interp(sep, fc_sep, branches.mean(axis=0))
    c = noise / thr
    return contrast.ContrastCurve(sep, noise, thr, c, c, np.ones_like(c), frame, FWHM, 0.01, 1.0, 5.0,
                                  lod_px=FWHM, ring_sums=sums, throughput_sep_px=fc_sep,
                                  throughput_branches=branches)


def estimates(ci, cp):
    log_gain = np.log(ci.contrast_student / cp.contrast_student)
    cov = uncertainty.log_gain_covariance(ci, cp)
    sep = ci.sep_px / FWHM
    return (uncertainty.at_separation(sep, log_gain, cov, 3.0),
            uncertainty.over_range(sep, log_gain, cov, 3.0, 7.0))


def coverage(ests, level=0.68):
    truth = np.log(TRUE_GAIN)
    return np.mean([lo <= truth <= hi for lo, hi in (e.interval(level) for e in ests)])


@pytest.mark.parametrize("rho", [0.0, 0.7])
def test_gain_intervals_cover_the_true_gain(rho):
    """At 3 FWHM (18 apertures: ln-gain sd ~0.27 independent, ~0.2 at rho 0.7) and over 3-7
    FWHM. Breakages measured: ignoring the correlation between the halves (S_ip = 0) covers
    0.77 and 0.78 at rho 0.7 (fails); ignoring that neighbouring apertures share speckles
    (only j = 0 in S) covers 0.61-0.67, a weak effect for FWHM-sized speckles that 200 draws
    cannot tell from right."""
    rng = np.random.default_rng(11 + int(10 * rho))
    at3, band = zip(*(estimates(*(curve_of(f, rng) for f in frame_pair(rng, rho))) for _ in range(DRAWS)))
    assert coverage(at3) == pytest.approx(0.68, abs=0.08)
    assert coverage(band) == pytest.approx(0.68, abs=0.08)
    assert coverage(at3, 0.95) == pytest.approx(0.95, abs=0.05)


@pytest.mark.slow
def test_pair_pipeline_intervals_cover_the_true_gain_through_adi():
    """The same through the whole pipeline (median ADI, fake companions on 2 branches, the
    contrast curves and process_pair's estimates) on tiny cubes; fewer draws (30: binomial sd
    8.5 %), so 68 +- 20 %."""
    rng = np.random.default_rng(5)
    n_frames, size = 8, 41
    angles = np.linspace(0.0, 120.0, n_frames)
    yy, xx = np.mgrid[-7:8, -7:8]
    psf = np.exp(-(xx ** 2 + yy ** 2) / (2 * (FWHM / 2.3548) ** 2))
    settings = process.ContrastSettings(fwhm_px=FWHM, pxscale_arcsec=0.01, starphot=1e3, lod_px=FWHM / 1.029,
                                        nbranch=2, fc_iterations=1, outer_lod=6.0)
    at3 = []
    for _ in range(30):
        halo = np.hypot(*(np.mgrid[:size, :size] - size // 2))
        prof = 1 + 3 * np.exp(-halo / 8)
        cube = lambda: gaussian_filter(rng.standard_normal((n_frames, size, size)), (0, 1.27, 1.27)) * prof
        pair = process.process_pair(TRUE_GAIN * cube(), angles, cube(), angles, psf, settings)
        at3.append(pair.gain_3lod_estimate)
    assert coverage(at3) == pytest.approx(0.68, abs=0.2)


def test_replicas_combine_to_an_interval_that_covers():
    """R = 4 replicas whose claimed errors are right (Cochran's Q keeps the within-replica error)
    or too small by 2x (Q finds the spread; the between-replica error with Student-t of 3 dof
    takes over): both cover 68 +- 5 % (2000 draws; measured 0.72 and 0.675). Always taking the
    larger of the two errors covers 75 % (too wide); Q at 5 % covers 0.63 with errors too small."""
    rng = np.random.default_rng(2)
    for claimed in (1.0, 0.5):
        hits = []
        for _ in range(2000):
            logs = rng.normal(0.3, 1.0, 4)
            est = uncertainty.combine([uncertainty.Estimate(v, claimed) for v in logs])
            lo, hi = est.interval(0.68)
            hits.append(lo <= 0.3 <= hi)
        assert np.mean(hits) == pytest.approx(0.68, abs=0.05), claimed
    one = uncertainty.Estimate(0.2, 0.1)
    assert uncertainty.combine([one]) == one
    same = uncertainty.combine([one] * 4)
    assert same.log == pytest.approx(0.2) and same.sd == pytest.approx(0.05) and same.dof is None


def test_ratio_of_medians_interval_covers_on_blocked_series():
    """Two telemetry-like streams of 10 blocks (one per science frame) with a slow per-block
    level (the seeing of that stretch) and fast AR(1) noise: the ln ratio of medians' 68 %
    interval covers the true ratio (1.2) in 68 +- 8 % of 300 draws."""
    rng = np.random.default_rng(4)

    def stream():
        level = np.repeat(rng.normal(0, 0.1, 10), 250)
        noise = np.zeros(2500)
        for i in range(1, 2500):
            noise[i] = 0.9 * noise[i - 1] + 0.05 * rng.standard_normal()
        return np.exp(level + noise)

    hits = []
    for _ in range(300):
        est = uncertainty.log_ratio_of_medians(1.2 * stream(), stream(), 10)
        lo, hi = est.interval(0.68)
        hits.append(lo <= np.log(1.2) <= hi)
    assert np.mean(hits) == pytest.approx(0.68, abs=0.08)


def test_paired_ratio_of_medians_leaves_the_shared_sky_out():
    """Paired streams: both halves see the same per-block level (the same sky), each its own fast
    noise. The paired interval covers the true ratio (1.2) in 68 +- 8 % of 300 draws and is less
    than half as wide as the unpaired one, which, adding the shared level twice, over-covers
    (asserted above 85 %)."""
    rng = np.random.default_rng(6)

    def noise():
        out = np.zeros(2500)
        for i in range(1, 2500):
            out[i] = 0.9 * out[i - 1] + 0.05 * rng.standard_normal()
        return out

    hits, wide, widths = [], [], []
    for _ in range(300):
        level = np.repeat(rng.normal(0, 0.1, 10), 250)
        a, b = 1.2 * np.exp(level + noise()), np.exp(level + noise())
        paired = uncertainty.log_ratio_of_medians(a, b, 10, paired=True)
        unpaired = uncertainty.log_ratio_of_medians(a, b, 10)
        lo, hi = paired.interval(0.68)
        hits.append(lo <= np.log(1.2) <= hi)
        lo, hi = unpaired.interval(0.68)
        wide.append(lo <= np.log(1.2) <= hi)
        widths.append(paired.sd / unpaired.sd)
    assert np.mean(hits) == pytest.approx(0.68, abs=0.08)
    assert np.mean(wide) > 0.85 and np.median(widths) < 0.5
    with pytest.raises(ValueError):
        uncertainty.log_ratio_of_medians(np.ones(30), np.ones(20), 2, paired=True)


@pytest.mark.parametrize("n", [3, 5, 15])
def test_the_log_of_a_sample_std_has_the_exact_variance(n):
    """var(ln s) of n Gaussian values against 40000 draws: psi'((n - 1) / 2) / 4 within 3 %; the
    large-n 1 / (2 (n - 1)) is 39 %, 22 % and 7 % low at n = 3, 5 and 15."""
    from pipelines.uncertainty import log_std_variance

    s = np.random.default_rng(n).standard_normal((40000, n)).std(axis=1, ddof=1)
    measured = np.log(s).var()
    assert log_std_variance(n) == pytest.approx(measured, rel=0.03)
    if n <= 5:
        assert 1 / (2 * (n - 1)) < 0.8 * measured


def test_the_throughput_term_uses_the_halves_branch_wise_differences():
    """Branches at the same positions in both halves, their throughput errors correlated at 0.95:
    the term is the variance of the differences over branches / n_branch, about a tenth of what
    the two halves' variances add to; halves whose branches do not match fall back to the sum."""
    from types import SimpleNamespace

    from pipelines.uncertainty import paired_throughput_log_variance, throughput_log_variance

    rng = np.random.default_rng(2)
    common = rng.normal(0, 0.1, (8, 5))
    own = rng.normal(0, 0.1 * np.sqrt(1 / 0.95 - 1), (2, 8, 5))
    seps = np.linspace(5, 25, 5)
    a = SimpleNamespace(throughput_branches=0.6 * np.exp(common + own[0]), throughput_sep_px=seps)
    b = SimpleNamespace(throughput_branches=0.5 * np.exp(common + own[1]), throughput_sep_px=seps)
    paired = paired_throughput_log_variance(a, b)
    diff = np.log(a.throughput_branches) - np.log(b.throughput_branches)
    np.testing.assert_allclose(paired, diff.var(axis=0, ddof=1) / 8)
    assert np.all(paired < 0.3 * (throughput_log_variance(a) + throughput_log_variance(b)))
    b.throughput_branches = b.throughput_branches[:6]
    assert paired_throughput_log_variance(a, b) is None


def test_the_halves_correlation_is_measured_locally(monkeypatch):
    """Halves that share every speckle inside 4 FWHM and none beyond (static speckles inside, the
    turbulence's own outside): the variance of ln G is ~0 at 2.5 FWHM and that of independent
    halves at 7 FWHM, as the local correlations (+-1.5 FWHM) find. One correlation over the whole
    curve (the earlier estimate) misstates both ends."""
    rng = np.random.default_rng(5)
    inner = np.clip((4.5 * FWHM - _r) / FWHM, 0.0, 1.0)  # 1 inside 3.5 FWHM, 0 beyond 4.5

    def ratios():
        out = []
        for _ in range(6):
            common, a_own, b_own = speckles(rng), speckles(rng), speckles(rng)
            a = TRUE_GAIN * (inner * common + (1 - inner) * a_own)
            b = inner * common + (1 - inner) * b_own
            ci, cp = curve_of(a, rng), curve_of(b, rng)
            shared = np.diag(uncertainty.noise_covariance(ci, cp))
            ind = np.diag(uncertainty.noise_covariance(ci, curve_of(speckles(rng), rng)))
            sep = ci.sep_px / FWHM
            at = [int(np.argmin(np.abs(sep - x))) for x in (2.5, 7.0)]
            out.append(shared[at] / ind[at])
        return np.mean(out, axis=0)

    at_inner, at_outer = ratios()
    assert at_inner < 0.25 and 0.7 < at_outer < 1.3, (at_inner, at_outer)
    monkeypatch.setattr(uncertainty, "LOCAL_FWHM", 100.0)  # one annulus over the whole curve
    at_inner, at_outer = ratios()
    assert at_inner > 0.25 or at_outer < 0.7, (at_inner, at_outer)
