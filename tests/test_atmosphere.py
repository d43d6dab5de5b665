"""Turbulence against its known answers: von Karman structure function, frozen flow, seeing."""
import numpy as np
import pytest

from e2e.atmosphere import (FADE_FRACTION, KAON303, Atmosphere, FrozenLayer, LayerSpec, SeeingSeries,
                            coherence_time_s, cubic_weights, layer_specs, make_phase_screen, von_karman_psd,
                            von_karman_structure_function)
from e2e.config import AtmosphereConfig
from e2e.config.system import KAON303_DIRECTIONS_DEG


def structure_function(screens: list[np.ndarray], lags_px: list[int]) -> np.ndarray:
    """Mean squared phase difference along x and y at the given lags."""
    out = []
    for s in lags_px:
        vals = [np.mean((p[:, s:] - p[:, :-s]) ** 2) for p in screens] + \
               [np.mean((p[s:] - p[:-s]) ** 2) for p in screens]
        out.append(np.mean(vals))
    return np.array(out)


def test_structure_function_theory_matches_kolmogorov_and_the_psd_integral():
    r = np.array([0.05, 0.2])
    d = von_karman_structure_function(r, 0.2, 1e5)
    np.testing.assert_allclose(d, 6.88 * (r / 0.2) ** (5 / 3), rtol=0.03)
    # the closed form is the integral of the PSD
    from scipy.integrate import quad
    from scipy.special import j0

    for r_m in (0.3, 3.0):
        integrand = lambda f: f * von_karman_psd(f, 0.2, 20.0) * (1 - j0(2 * np.pi * f * r_m))
        numeric = 4 * np.pi * sum(quad(integrand, a, b, limit=200)[0]
                                  for a, b in ((0, 1 / r_m), (1 / r_m, 50 / r_m)))
        tail = 4 * np.pi * quad(lambda f: f * von_karman_psd(f, 0.2, 20.0), 50 / r_m, np.inf)[0]
        assert von_karman_structure_function(r_m, 0.2, 20.0) == pytest.approx(numeric + tail, rel=2e-3)


def test_phase_screen_structure_function_matches_von_karman(rng):
    dx, r0, L0 = 10.95 / 80, 0.2, 20.0
    screens = [make_phase_screen((512, 512), dx, r0, L0, rng) for _ in range(12)]
    lags = [2, 4, 8, 16, 40, 80]
    measured = structure_function(screens, lags)
    theory = von_karman_structure_function(np.array(lags) * dx, r0, L0)
    np.testing.assert_allclose(measured, theory, rtol=0.10)


def test_moving_layer_keeps_the_structure_function():
    """The frozen-flow layer, sampled at sub-pixel offsets through the cubic kernel and across the
    cross-fades of its screen chain, still has the von Karman statistics at the separations the
    DM and WFS see (>= 2 px)."""
    n, dx, L0 = 64, 10.95 / 64, 20.0
    samples = []
    for seed in range(4):
        layer = FrozenLayer(LayerSpec(0.0, 1.0, 13.7, 33.0 + 20 * seed), n, dx, L0, None, (seed,))
        samples += [layer.opd_m(t) * 2 * np.pi / 500e-9 for t in np.linspace(0.0, 19.0, 30) + 0.00037]
    lags = [2, 4, 8]
    measured = structure_function(samples, lags)
    theory = von_karman_structure_function(np.array(lags) * dx, 1.0, L0)
    np.testing.assert_allclose(measured, theory, rtol=0.10)


def test_frozen_and_evolving_parts_keep_the_structure_function():
    """Frozen share f = 0.3 of the controllable band, the rest evolving: the sum keeps the von
    Karman structure function (the two parts partition the spectrum)."""
    cfg = AtmosphereConfig(profile="single", wind_speed_mps=20.0, wind_direction_deg=30.0, r0_m=1.0,
                           frozen_fraction=0.3)
    n, dx = 64, 10.95 / 64
    samples = []
    for seed in range(3):
        atm = Atmosphere(cfg, n, n * dx, np.random.default_rng(seed), control_limit_per_m=0.5 / 0.56)
        samples += [atm.opd_m(t) * 2 * np.pi / 500e-9 for t in np.arange(0.0, 30.0, 1.5)]
    lags = [2, 4, 8, 16]
    measured = structure_function(samples, lags)
    theory = von_karman_structure_function(np.array(lags) * dx, 1.0, 20.0)
    np.testing.assert_allclose(measured, theory, rtol=0.10)


def test_frozen_flow_translates_the_screen_by_the_wind():
    dx = 0.1
    layer = FrozenLayer(LayerSpec(0.0, 1.0, 10.0, 0.0), 32, dx, 20.0, None, (1,))  # +x
    a = layer.opd_m(0.0)
    b = layer.opd_m(0.03)  # 0.3 m = 3 px to +x
    np.testing.assert_allclose(b[:, 3:], a[:, :-3], rtol=0, atol=1e-6 * np.abs(a).max())
    layer_y = FrozenLayer(LayerSpec(0.0, 1.0, 10.0, 90.0), 32, dx, 20.0, None, (2,))  # +y = +row
    a, b = layer_y.opd_m(0.0), layer_y.opd_m(0.02)
    np.testing.assert_allclose(b[2:], a[:-2], atol=1e-6 * np.abs(a).max())


def test_screen_chain_cross_fades_with_unit_power_and_independent_screens():
    layer = FrozenLayer(LayerSpec(0.0, 1.0, 29.0, 52.5), 32, 0.137, 5.0, None, (3,))
    p = layer.period_s
    for t in np.linspace(0.0, 5 * p, 397):
        active = layer.active(t)
        assert sum(w * w for _, w, _ in active) == pytest.approx(1.0)
        assert len(active) == (2 if (t / p) % 1 >= 1 - FADE_FRACTION else 1)
    a, b = (np.diff(layer.screen(j), axis=1).ravel() for j in (0, 1))  # the differences: many independent samples
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.02
    # while a screen is seen, it moves less than its own size minus the pupil: never seen twice
    travel = np.abs(layer.velocity_px_per_s) * (1 + FADE_FRACTION) * p
    assert np.all(travel + 32 < np.array(layer.shape))


def test_turbulence_never_repeats():
    """Pure frozen flow (the worst case), KAON 303 with the winds doubled, 60 s: samples more than
    a pupil crossing apart are no more alike than two independent atmospheres (measured: |corr| of
    their x-differences at most 0.36, mean 0.065; two seeds give 0.38 and 0.065), where a periodic
    screen of the same size would repeat (corr 1) every few seconds."""
    cfg = AtmosphereConfig(frozen_fraction=1.0, wind_speed_scale=2.0, outer_scale_m=5.0)
    atm = Atmosphere(cfg, 32, 32 * 0.137, np.random.default_rng(4), control_limit_per_m=0.5 / 0.56)
    assert atm.repeats_after_s is None
    times = np.arange(0.0, 60.0, 0.1)
    x = np.array([np.diff(atm.opd_m(t), axis=1).ravel() for t in times])  # differences: many independent samples
    x = (x - x.mean(axis=1, keepdims=True)) / x.std(axis=1, keepdims=True)
    corr = x @ x.T / x.shape[1]
    apart = np.abs(times[:, None] - times[None, :]) > 2.0  # the slowest layer crosses 4.4 m in 0.33 s
    assert np.abs(corr[apart]).max() < 0.5
    assert np.abs(corr[apart]).mean() < 0.08


def test_frozen_fraction_is_measured_back_from_the_phase():
    """The share of the controllable phase power that moves as frozen flow, measured as
    Schoeck & Spillar (2000) and Poyneer et al. (2009) find frozen flow: the peak of the
    spatio-temporal cross-correlation of the (band-passed, 0.15-0.8 cycles/m) phase at the wind
    shift, relative to its zero-lag value, and calibrated on pure frozen flow (f = 1) measured
    the same way, matches the configured value within 0.05."""
    n, dx = 192, 10.95 / 80
    shift_px = 40
    dt = shift_px * dx / 10.0  # 10 m/s along +x: 40 px
    measured = {}
    for f in (1.0, 0.3, 0.7):
        cfg = AtmosphereConfig(profile="single", wind_speed_mps=10.0, wind_direction_deg=0.0, frozen_fraction=f)
        atm = Atmosphere(cfg, n, n * dx, np.random.default_rng(5), control_limit_per_m=0.5 / 0.56)
        num, den = 0.0, 0.0
        for t in np.arange(0.0, 120.0, 4.0):
            a, b = band_passed(atm.opd_m(t), dx), band_passed(atm.opd_m(t + dt), dx)
            a, b = a[:, :-shift_px], b[:, shift_px:]  # b(x + s) against a(x)
            num += np.sum(a * b)
            den += np.sqrt(np.sum(a * a) * np.sum(b * b))
        measured[f] = num / den
    for f in (0.3, 0.7):
        assert measured[f] / measured[1.0] == pytest.approx(f, abs=0.05)


def band_passed(opd: np.ndarray, dx: float, low: float = 0.15, high: float = 0.8) -> np.ndarray:
    """``opd`` under a Hann window, filtered to low-high cycles/m (raised-cosine edges)."""
    n = opd.shape[0]
    w = np.hanning(n)
    f = np.fft.fftfreq(n, dx)
    fr = np.hypot(f[:, None], f[None, :])
    edge = lambda x, a, b: np.clip((x - a) / (b - a), 0, 1)
    mask = np.sin(0.5 * np.pi * edge(fr, 0.7 * low, low)) ** 2 * np.cos(0.5 * np.pi * edge(fr, high, 1.1 * high)) ** 2
    return np.fft.ifft2(np.fft.fft2(opd * np.outer(w, w)) * mask).real


@pytest.mark.parametrize("evolution", ["slow", "wind_matched_ar1"])
def test_evolving_part_decorrelates_over_its_time_constants(evolution):
    """The evolving part alone (f = 0): its temporal autocorrelation at lag L follows
    sum_k var_k exp(-L / tau_k) / sum_k var_k, the AR(1) of each Fourier mode (the slow model at a
    short boiling time, so that 40 s hold enough independent samples)."""
    cfg = AtmosphereConfig(profile="single", wind_speed_mps=15.0, frozen_fraction=0.0, evolution=evolution,
                           boiling_time_s=0.05)
    atm = Atmosphere(cfg, 32, 10.95, np.random.default_rng(6), control_limit_per_m=0.5 / 0.56)
    ev = atm.evolving
    var = np.abs(ev.sigma[0]) ** 2
    series = np.array([ev.opd_m(t).ravel() for t in np.arange(0.0, 40.0, 0.01)])
    series -= series.mean(axis=0)
    expectations = []
    for lag_s in (0.05, 0.3):
        lag = int(round(lag_s / 0.01))
        measured = np.sum(series[lag:] * series[:-lag]) / np.sum(series * series)
        expected = np.sum(var * np.exp(-lag_s / ev.tau_s[0])) / np.sum(var)
        assert measured == pytest.approx(expected, abs=0.08)
        expectations.append(expected)
    if evolution == "slow":
        assert 0.1 < min(expectations) < 0.9  # the lags probe the decay, not its ends


def test_slow_evolution_boils_on_the_eddy_time_scale():
    """The slow model's decorrelation time is boiling_time_s at the DM's cutoff and grows as
    |k|^(-2/3) towards large scales (Kolmogorov's eddy turnover), the same for every layer: it does
    not follow the winds, which the frozen share carries."""
    cutoff = 0.5 / 0.56
    for scale in (1.0, 3.0):
        cfg = AtmosphereConfig(frozen_fraction=0.3, boiling_time_s=0.7, wind_speed_scale=scale)
        ev = Atmosphere(cfg, 32, 10.95, np.random.default_rng(1), control_limit_per_m=cutoff).evolving
        kr = np.hypot(ev.ky, ev.kx)
        assert ev.tau_s.shape == (1, kr.size)
        on_axis = np.isclose(kr, kr[np.argmin(np.abs(kr - cutoff))])
        np.testing.assert_allclose(ev.tau_s[0][on_axis], 0.7 * (kr[on_axis] / cutoff) ** (-2 / 3), rtol=1e-12)
        half = np.argmin(np.abs(kr - cutoff / 2))
        assert ev.tau_s[0, half] / 0.7 == pytest.approx((kr[half] / cutoff) ** (-2 / 3), rel=1e-12)
        assert ev.tau_s[0, half] > ev.tau_s[0][on_axis].max() * 1.5


def test_coherence_time_of_kaon303():
    """SOURCES: the KAON 303 table at r0 = 0.20 m gives v_eff = 18.1 m/s and tau0 = 3.48 ms."""
    specs = layer_specs(AtmosphereConfig())
    assert coherence_time_s(specs, 0.20) == pytest.approx(3.48e-3, rel=0.01)


def test_cubic_weights_interpolate_polynomials_exactly():
    for frac in (0.0, 0.25, 0.5, 0.9):
        w = cubic_weights(frac)
        x = np.array([-1.0, 0.0, 1.0, 2.0])
        assert w.sum() == pytest.approx(1.0)
        assert w @ x == pytest.approx(frac)  # linear functions are reproduced
        assert w @ x ** 2 == pytest.approx(frac ** 2)  # Catmull-Rom is exact for quadratics


def test_cubic_shift_keeps_power_at_the_dm_control_radius():
    """The docstring's claim: at 1/8 cycle per pixel the worst (half-pixel) shift keeps > 97 % of
    the power, where linear interpolation keeps 85 %."""
    f = 1 / 8
    w = cubic_weights(0.5)
    h = sum(wk * np.exp(-2j * np.pi * f * k) for wk, k in zip(w, (-1, 0, 1, 2)))
    assert abs(h) ** 2 > 0.97
    linear = abs(0.5 + 0.5 * np.exp(-2j * np.pi * f)) ** 2
    assert linear < 0.86


def test_kaon303_profile_and_wind_scaling():
    cfg = AtmosphereConfig(wind_speed_scale=2.0, wind_direction_deg=[float(i) for i in range(7)])
    specs = layer_specs(cfg)
    assert len(specs) == 7
    assert sum(s.cn2_fraction for s in specs) == pytest.approx(1.0)
    assert [s.speed_mps for s in specs] == pytest.approx([2 * row[2] for row in KAON303])
    assert specs[3].direction_deg == 3.0
    single = layer_specs(AtmosphereConfig(profile="single", wind_speed_mps=15.0))
    assert len(single) == 1 and single[0].speed_mps == 15.0
    default = [s.direction_deg for s in layer_specs(AtmosphereConfig())]
    assert default == KAON303_DIRECTIONS_DEG and len(set(default)) == 7
    assert layer_specs(AtmosphereConfig(profile="single"))[0].direction_deg == 0.0


def test_seeing_series_scales_the_phase_as_r0_to_the_minus_five_sixths(rng):
    cfg = AtmosphereConfig(profile="single", wind_speed_mps=0.0, r0_m=[[0.0, 0.2], [1.0, 0.1]], frozen_fraction=1.0)
    atm = Atmosphere(cfg, 32, 10.95, rng, control_limit_per_m=0.5 / 0.56)
    assert SeeingSeries(cfg.r0_m)(0.5) == pytest.approx(0.15)
    at_0 = np.std(atm.opd_m(0.0))  # no wind, all frozen: the turbulence is static, only r0 changes
    ratio = np.std(atm.opd_m(1.0)) / at_0
    assert ratio == pytest.approx((0.1 / 0.2) ** (-5 / 6), rel=1e-6)


def test_psd_normalisation():
    f = np.array([1.0])
    assert von_karman_psd(f, 1.0, np.inf) == pytest.approx(0.023)


def test_fused_atmosphere_equals_the_sum_of_its_layers(rng):
    cfg = AtmosphereConfig(wind_direction_deg=[10.0 * i for i in range(7)], frozen_fraction=1.0)
    atm = Atmosphere(cfg, 24, 10.95, rng, control_limit_per_m=0.5 / 0.56)
    for t in (0.0, 0.0137, 0.5, 3.3, 7.9):  # 3.3 s and 7.9 s: some layers cross-fade their screens
        direct = sum(np.sqrt(s.cn2_fraction) * layer.opd_m(t) for s, layer in zip(atm.specs, atm.layers))
        np.testing.assert_allclose(atm.opd_m(t), direct * 0.2 ** (-5 / 6), rtol=1e-5, atol=1e-12)
