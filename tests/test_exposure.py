"""Frames with the AO-speckle statistics of their whole exposure (e2e/science/exposure.py),
against known answers: the lifetime of an AR(1) speckle process, the variance of a window's
mean, and composed frames against frames that really average a whole exposure."""
from __future__ import annotations

import numpy as np
import pytest

from e2e.science import exposure as ex

PHI = 0.9  # AR(1) coefficient of the complex field per AO frame: intensity rho(l) = PHI^(2 l)


def speckle_series(rng, n_t, n_pix, phi=PHI):
    """Intensities |a|^2 of ``n_pix`` independent speckles whose complex field is AR(1) with
    coefficient ``phi`` per frame (exponential statistics, mean 1): rho_I(l) = phi^(2 l)."""
    from scipy.signal import lfilter

    noise = (rng.standard_normal((n_t, n_pix)) + 1j * rng.standard_normal((n_t, n_pix))) * np.sqrt((1 - phi ** 2) / 2)
    noise[0] = (rng.standard_normal(n_pix) + 1j * rng.standard_normal(n_pix)) / np.sqrt(2)  # stationary start
    return np.abs(lfilter([1.0], [1.0, -phi], noise, axis=0)) ** 2


def exact_lifetime_frames(phi=PHI):
    """int_0^inf rho by the trapezoid rule for rho(l) = phi^(2l): 1 / (1 - phi^2) - 1/2 frames."""
    return 1.0 / (1.0 - phi ** 2) - 0.5


def test_the_lifetime_of_an_ar1_speckle_process():
    """4.76 frames for phi = 0.9; a probe of 4000 frames of 400 speckles measures it within 5 %
    (the probe-mean correction matters: without it rho is some 0.2 % low at every lag)."""
    rng = np.random.default_rng(1)
    x = speckle_series(rng, 4000, 400)
    corr = ex.annulus_autocorrelation(x, np.full(400, 3.0), 1000.0)
    assert corr.at_lod(corr.lifetime_s(), 3.0) * 1000.0 == pytest.approx(exact_lifetime_frames(), rel=0.05)
    assert corr.rho[0, 0] == 1.0 and corr.rho[0, 1] == pytest.approx(PHI ** 2, abs=0.02)


def test_the_mean_correction_restores_a_slow_process():
    """A probe only 20 lifetimes long: the mean it removes lowers rho by V_P at every lag, which
    :func:`_unbiased` puts back (the lifetime within 10 % with it, over 10 % low without)."""
    rng = np.random.default_rng(2)
    phi = 0.99  # 49.7 frames
    x = speckle_series(rng, 1000, 2000, phi)
    corr = ex.annulus_autocorrelation(x, np.full(2000, 3.0), 1000.0)
    tau = corr.lifetime_s()[corr.centres_lod == 3.0][0] * 1000.0
    assert tau == pytest.approx(exact_lifetime_frames(phi), rel=0.10)
    dx = x - x.mean(0)
    raw = np.array([(dx[:1000 - l] * dx[l:]).mean() for l in range(500)])
    raw = ex._truncated(raw / raw[0])
    assert raw.sum() - 0.5 < 0.9 * exact_lifetime_frames(phi)


def test_window_variances_have_their_closed_forms():
    """rho = phi^(2l): one window of N >> tau frames has V = (1 + 2 sum_l (1 - l/N) rho_l) / N;
    M snapshots further apart than rho's lags have V = 1/M; all in one frame, V = 1."""
    lags = np.arange(200)
    rho = (PHI ** (2 * lags))[None, :]
    n = 1000
    closed = (1 + 2 * np.sum((1 - lags[1:] / n) * rho[0, 1:])) / n
    assert ex.exposure_variance(rho, np.ones(n, bool))[0] == pytest.approx(closed, rel=1e-12)
    assert ex.snapshot_variance(rho, [0, 500, 1000, 1500])[0] == pytest.approx(0.25)
    assert ex.snapshot_variance(rho, [7, 7, 7])[0] == pytest.approx(1.0)
    windows = ex.exposure_windows(0.2, 10, 0.3, 1000.0)  # 10 coadds of 0.2 s every 0.3 s
    assert windows.sum() == 2000 and windows.size == 3000
    # the coadds are 100 frames apart, beyond rho: 10 independent windows of 200 frames
    one = ex.exposure_variance(rho, np.ones(200, bool))[0]
    assert ex.exposure_variance(rho, windows)[0] == pytest.approx(one / 10, rel=1e-9)


def test_composed_frames_have_the_variance_of_whole_exposures():
    """Synthetic speckles (1000 pixels, lifetime 4.8 frames): frames that really average 2000
    frames against frames made of 10 snapshots in 5 segments, composed about a pool of the
    other frames with s = sqrt(V_exp / V_own) from a 4000-frame probe. The per-pixel
    frame-to-frame variance agrees within 6 % (measured 1.0002; the sampling error of 40 frames x
    1000 pixels is about 2 %; the snapshots as they are hold 32 times the variance) and the mean
    within 1 %. A pool drawn anew for each frame gave 1.20 (its own noise in every frame)."""
    rng = np.random.default_rng(3)
    n_pix, n_frames, span = 1000, 40, 2000
    x = speckle_series(rng, n_frames * span, n_pix)
    exact = x.reshape(n_frames, span, n_pix).mean(axis=1)
    probe = speckle_series(rng, 4000, n_pix)
    radius = np.full(n_pix, 3.0)
    corr = ex.annulus_autocorrelation(probe, radius, 1000.0)
    v_exp = ex.exposure_variance(corr.rho, np.ones(span, bool))
    snaps = np.array([s * 400 + o for s in range(5) for o in (0, 3)])  # 2 snapshots 3 frames apart per segment
    held = ex.ExposureFrames(n_frames, snaps.size, pool_size=100)
    for f in range(n_frames):
        for k in snaps:
            i = f * span + k
            held.add(x[i], 0.0, (0.0, 0.0), np.array([i]), i)
        held.close_frame(np.zeros(1))
    frames = np.array([img for img, _ in held.compose(lambda res, static, tilt: x[int(res[0])], corr, v_exp,
                                                          radius)])
    raw = np.array([x[f * span + snaps].mean(axis=0) for f in range(n_frames)])
    ratio = frames.var(axis=0, ddof=1).mean() / exact.var(axis=0, ddof=1).mean()
    assert ratio == pytest.approx(1.0, abs=0.06)
    assert frames.mean() / exact.mean() == pytest.approx(1.0, abs=0.01)
    assert raw.var(axis=0, ddof=1).mean() / exact.var(axis=0, ddof=1).mean() > 20


def test_the_scale_never_exceeds_one_and_follows_the_annuli():
    assert np.all(ex.fluctuation_scale(np.array([0.5, 2.0]), np.array([1.0, 1.0])) == [np.sqrt(0.5), 1.0])
    s = ex.scale_map(np.array([0.1, 0.3]), np.array([2.0, 4.0]), np.array([1.0, 3.0, 9.0]))
    np.testing.assert_allclose(s, [0.1, 0.2, 0.3])
