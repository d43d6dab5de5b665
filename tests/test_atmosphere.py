"""Turbulence against its known answers: von Karman structure function, frozen flow, seeing."""
import copy

import numpy as np
import pytest
import scipy.fft
from numba.typed import List

from e2e._kernels import add_tiles, add_tiles_numpy
from e2e.atmosphere import (FADE_FRACTION, KAON303, Atmosphere, ControllableBand, FrozenLayer, LayerSpec,
                            SeeingSeries, bspline_prefilter, bspline_weights, coherence_time_s, cubic_weights,
                            fourier_shifted, layer_specs, make_phase_screen, phase_screen_amplitude,
                            phase_screen_half_spectrum, shifted, von_karman_psd, von_karman_structure_function)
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
    """The frozen-flow layer, its low orders sampled at sub-pixel offsets through the B-spline
    kernel and its high orders translated exactly in Fourier space, across the cross-fades of its
    screen and tile chains, still has the von Karman statistics at the separations the DM and
    WFS see (>= 2 px): the two parts partition the spectrum."""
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


def whitened_correlation(a: np.ndarray, b: np.ndarray, sigma: np.ndarray) -> tuple[float, int]:
    """Correlation of two spectra divided by their standard deviation ``sigma`` (where it is not
    0): independent draws give ~N(0, 1 / cells); the number of cells."""
    keep = sigma > 0
    za, zb = a[keep] / sigma[keep], b[keep] / sigma[keep]
    return float(np.real(np.vdot(za, zb)) / np.sqrt(np.vdot(za, za).real * np.vdot(zb, zb).real)), int(keep.sum())


def test_screen_chain_cross_fades_with_unit_power_and_independent_screens():
    layer = FrozenLayer(LayerSpec(0.0, 1.0, 29.0, 52.5), 32, 0.137, 5.0, None, (3,))
    for p, chain in ((layer.period_s, layer.active), (layer.tile_period_s, layer.active_tiles)):
        for t in np.linspace(0.0, 5 * p, 397):
            active = chain(t)
            assert sum(w * w for _, w, _ in active) == pytest.approx(1.0)
            assert len(active) == (2 if (t / p) % 1 >= 1 - FADE_FRACTION else 1)
    # screens 0 and 1, tiles 0 and 1: independent draws (their Fourier coefficients, whitened;
    # half of the cells are the other half's conjugates)
    screens = [scipy.fft.fft2(layer.screen(j)) for j in (0, 1)]
    corr, cells = whitened_correlation(*screens, layer._screen_amplitude)
    assert abs(corr) < 4 / np.sqrt(cells / 2)
    tiles = [re + 1j * im for re, im in (layer.tile(0), layer.tile(1))]
    half = layer._tile_amplitude[:, :layer.tile_size // 2 + 1]
    corr, cells = whitened_correlation(*tiles, half)
    assert abs(corr) < 4 / np.sqrt(cells / 2)
    assert whitened_correlation(*(re + 1j * im for re, im in (layer.tile(0), layer.tile(0))), half)[0] == 1.0
    # while a screen is seen, it moves less than its own size minus the pupil: never seen twice;
    # a tile moves its side minus the pupil along the faster axis
    travel = np.abs(layer.velocity_px_per_s) * (1 + FADE_FRACTION) * layer.period_s
    assert np.all(travel + 32 < np.array(layer.shape))
    tile_travel = np.abs(layer.velocity_px_per_s).max() * (1 + FADE_FRACTION) * layer.tile_period_s
    assert tile_travel + 32 == pytest.approx(layer.tile_size)


def test_screens_and_tiles_are_pure_functions_of_the_seed_and_their_index():
    """Screen j and tile k of a layer do not depend on what was drawn before (any order, any
    copy); a tile is the rfft2 of the screen make_phase_screen draws from the same seed."""
    spec = LayerSpec(0.0, 1.0, 20.0, 30.0)
    a, b = (FrozenLayer(spec, 24, 0.3, 10.0, None, (7, 2)) for _ in range(2))
    for k in (5, 0, 3):
        b.tile(k), b.screen(k)
    for k in (0, 3, 5):
        np.testing.assert_array_equal(a.tile(k)[0], b.tile(k)[0])
        np.testing.assert_array_equal(a.screen(k), b.screen(k))
    assert not np.array_equal(a.tile(0)[0], a.tile(1)[0])
    power = lambda fy, fx: np.where(np.abs(fx) > 1.0, 1.0, 0.3)
    amplitude = phase_screen_amplitude((48, 40), 0.1, 1.0, 20.0, power)
    direct = scipy.fft.rfft2(make_phase_screen((48, 40), 0.1, 1.0, 20.0, np.random.default_rng(3), power))
    np.testing.assert_allclose(phase_screen_half_spectrum(amplitude, np.random.default_rng(3)), direct,
                               rtol=0, atol=1e-12 * np.abs(direct).max())


def test_screens_and_tiles_partition_the_spectrum():
    """Every frequency is in the big screens or in the tiles, not both (the tiles' Nyquist row
    and column excepted), the frozen share applied to both; on the reference 80-px pupil the
    square the big screens hold is the DM's controllable band (and its centre)."""
    n, dx = 80, 10.95 / 80
    band = ControllableBand(0.5 / 0.56, 1.0 / (2 * n * dx))
    share = lambda fy, fx: np.where(band.contains(fy, fx), 0.3, 1.0)
    layer = FrozenLayer(LayerSpec(0.0, 1.0, 10.0, 0.0), n, dx, 20.0, share, (1,))
    assert layer.split_per_px == pytest.approx((len(band.frequencies) // 2 + 0.5) * band.step * dx)
    for size in (layer.tile_size, 997):
        fy, fx = scipy.fft.fftfreq(size, dx)[:, None], scipy.fft.fftfreq(size, dx)[None, :]
        screens = layer._screen_power(fy, fx) / bspline_prefilter(fy * dx, fx * dx) ** 2
        tiles = layer._tile_power(fy, fx)
        nyquist = np.isclose(np.abs(fy) * dx, 0.5) | np.isclose(np.abs(fx) * dx, 0.5)
        np.testing.assert_allclose((screens + tiles)[~nyquist], np.broadcast_to(share(fy, fx), screens.shape)[~nyquist])
        assert np.all((screens == 0) | (tiles == 0))
        assert np.all(tiles[nyquist] == 0)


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
    the same way, matches the configured value within 0.05 when the rest boils in place ("slow";
    under the default "translating" the rest moves too, and the peak holds more)."""
    n, dx = 192, 10.95 / 80
    shift_px = 40
    dt = shift_px * dx / 10.0  # 10 m/s along +x: 40 px
    measured = {}
    for f in (1.0, 0.3, 0.7):
        cfg = AtmosphereConfig(profile="single", wind_speed_mps=10.0, wind_direction_deg=0.0, frozen_fraction=f,
                               evolution="slow")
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
        cfg = AtmosphereConfig(frozen_fraction=0.3, evolution="slow", boiling_time_s=0.7, wind_speed_scale=scale)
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


def kernel_power(weights, f: float, frac: float, prefilter: bool) -> float:
    """|H|^2 of a 4-tap kernel at f cycles per pixel along one axis, for the fractional offset
    ``frac`` (the B-spline with its prefilter: cardinal spline interpolation)."""
    h = sum(wk * np.exp(2j * np.pi * f * k) for wk, k in zip(weights(frac), (-1, 0, 1, 2)))
    return float(abs(h / (bspline_prefilter(f, 0.0) ** -1 if prefilter else 1.0)) ** 2)


def test_bspline_weights_interpolate_and_are_exact_at_integer_offsets(rng):
    for frac in (0.0, 0.25, 0.5, 0.9):
        w = bspline_weights(frac)
        x = np.array([-1.0, 0.0, 1.0, 2.0])
        assert w.sum() == pytest.approx(1.0)
        assert w @ x == pytest.approx(frac)  # linear functions are reproduced
        assert np.all(w >= 0)
    # a periodic screen prefiltered in Fourier space, sampled at integer offsets, is the screen
    screen = rng.standard_normal((40, 36))
    fy, fx = scipy.fft.fftfreq(40)[:, None], scipy.fft.fftfreq(36)[None, :]
    coefficients = scipy.fft.ifft2(scipy.fft.fft2(screen) * bspline_prefilter(fy, fx)).real
    for offset in ((0, 0), (7, -3), (39, 35)):
        expected = np.roll(screen, (-offset[0], -offset[1]), axis=(0, 1))[:24, :24]
        np.testing.assert_allclose(shifted(coefficients, np.array(offset, float), 24), expected, atol=1e-12)


def test_bspline_keeps_the_power_in_the_big_screens_square_where_catmull_rom_did_not():
    """The module docstring's numbers: at every fractional offset the B-spline kernel keeps the
    power within 0.21 % on the sides of the square the big screens hold (19.5/160 cycle per
    pixel) and 0.41 % at its corner; the Catmull-Rom kernel of earlier versions lost 3.0 % at that
    corner, and on the diagonal at a half-pixel offset 3 % at the DM's cutoff (1/8 cycle per
    pixel), 39 % at 20 lambda/D and 96 % at 32 lambda/D (per axis 1/4 and 0.4 cycle per pixel)."""
    edge = 19.5 / 160
    fracs = np.linspace(0.0, 1.0, 201)[:-1]
    side = min(kernel_power(bspline_weights, edge, s, True) for s in fracs)
    assert 1 - 0.0021 < side < 1 - 0.002
    assert side ** 2 > 1 - 0.0042
    catmull = min(kernel_power(cubic_weights, edge, s, False) for s in fracs)
    assert catmull ** 2 < 0.97
    lost = [1 - kernel_power(cubic_weights, f, 0.5, False) ** 2 for f in (1 / 8, 1 / 4, 0.4)]
    np.testing.assert_allclose(lost, [0.033, 0.39, 0.96], atol=0.005)


def radial_power_ratio(move, sources, offsets: np.ndarray, n: int) -> np.ndarray:
    """Moved against unmoved, per radial bin up to the Nyquist frequency: the summed (Hann-
    windowed) power spectra of the (n, n) blocks ``move(source, s)`` at the sub-pixel offsets s,
    over the sum of those at the integer offsets around s, weighted bilinearly (which cancels
    the first-order change of the window's content, so that the ratio of an exact translation
    is 1 within 1e-3 on a few hundred blocks); bins of width 1 / n centred on k / n, k = 1..n/2."""
    window = np.outer(np.hanning(n), np.hanning(n))
    f = np.fft.fftfreq(n)
    radius = np.hypot(f[:, None], f[None, :])
    index = np.rint(radius * n).astype(int) - 1
    keep = (index >= 0) & (radius <= 0.5)

    def power(block):
        return np.bincount(index[keep], (np.abs(np.fft.fft2(block * window)) ** 2)[keep], n // 2)
    moved, unmoved = np.zeros(n // 2), np.zeros(n // 2)
    for source in sources:
        for s in offsets:
            start, frac = np.floor(s), s - np.floor(s)
            moved += power(move(source, s))
            for corner in ((0, 0), (0, 1), (1, 0), (1, 1)):
                weight = np.prod(np.where(corner, frac, 1 - frac))
                if weight > 0:
                    unmoved += weight * power(move(source, start + corner))
    return moved / unmoved


@pytest.mark.parametrize("offsets", ["random", "half-pixel diagonal"])
def test_moved_screens_keep_their_power_spectrum_up_to_nyquist(offsets):
    """Issue 18: the frozen flow moved by any sub-pixel offset keeps the power of the unmoved
    screens within 1 % in every radial bin up to the pupil grid's Nyquist frequency, on the
    reference 80-px pupil: 3 layers, 2 big screens and 16 tiles each, 4 offsets per tile
    (random ones, one of them on the half-pixel diagonal; or all on it). Measured: worst bin
    0.9986 (random) and 0.9987 / 1.0013 (half-pixel diagonal), the statistical spread of 48 tiles
    in the last two bins; elsewhere within 0.1 %, the B-spline's loss at 0.10-0.13 cycle per
    pixel. The Catmull-Rom kernel of earlier versions on the whole spectrum, broken on purpose:
    on the same fractional offsets it keeps 26 % of the power at Nyquist (7 % on the half-pixel
    diagonal) and fails the criterion from 0.125 cycle per pixel on."""
    n, dx = 80, 10.95 / 80
    rng = np.random.default_rng(18)
    s = rng.uniform(-30.0, 50.0, (4, 2))
    s[0] = np.floor(s[0]) + 0.5
    if offsets != "random":
        s = np.floor(s) + 0.5
    layers = [FrozenLayer(LayerSpec(0.0, 1.0, 10.0, 30.0 + 50 * i), n, dx, 20.0, None, (i,)) for i in range(3)]
    sources = [(layer, k % 2, k) for layer in layers for k in range(16)]  # (layer, screen, tile)
    ratio = radial_power_ratio(lambda src, offset: src[0].moved(src[1], src[2], offset), sources, s, n)
    assert np.abs(ratio - 1).max() < 0.01
    screens = [make_phase_screen((256, 256), dx, 1.0, 20.0, np.random.default_rng(i)) for i in range(6)]
    old = radial_power_ratio(lambda screen, offset: shifted(screen, offset, n, cubic_weights), screens,
                             np.concatenate([s + 7 * i for i in range(6)]), n)
    assert np.abs(old - 1).max() > 0.4
    first_failing = (np.argmax(np.abs(old - 1) > 0.01) + 1) / n
    assert first_failing <= 0.15


def test_tiles_move_exactly(rng):
    """The Fourier translation of a tile: an integer offset is the same tile moved by whole
    pixels; moving by a, then by b, is moving by a + b; the fused kernel is its numpy reference.
    A layer moved by whole pixels (screen and tile) is the same layer, the big screen the
    low-order screen drawn without the prefilter."""
    layer = FrozenLayer(LayerSpec(0.0, 1.0, 10.0, 20.0), 24, 0.3, 10.0, None, (5,))
    tile, size = layer.tile(0), layer.tile_size
    whole = fourier_shifted(tile, np.zeros(2), size)
    for m in ((0, 0), (3, -7), (47, 13)):
        np.testing.assert_allclose(fourier_shifted(tile, np.array(m, float), 24),
                                   np.roll(whole, (-m[0], -m[1]), axis=(0, 1))[:24, :24], atol=1e-6 * np.abs(whole).max())
    a, b = np.array([0.37, -5.81]), np.array([12.5, 0.5])
    once = scipy.fft.rfft2(fourier_shifted(tile, a, size))
    np.testing.assert_allclose(fourier_shifted((once.real, once.imag), b, 24), fourier_shifted(tile, a + b, 24),
                               atol=1e-6 * np.abs(whole).max())
    # the layer moved by whole pixels: screen and tile together
    np.testing.assert_allclose(layer.moved(0, 0, np.array([2.0, 3.0]))[:20, :20],
                               layer.moved(0, 0, np.zeros(2))[2:22, 3:23], atol=1e-6 * np.abs(whole).max())
    # a big screen at integer offsets is the low-order screen itself (its B-spline prefilter undone)
    rng_0 = np.random.default_rng(np.random.SeedSequence(layer.seed + (0,)))
    low = make_phase_screen(layer.shape, layer.pixel_m, 1.0, layer.outer_scale_m, rng_0,
                            lambda fy, fx: layer._low(fy, fx).astype(float)) * 500e-9 / (2 * np.pi)
    for m in ((0, 0), (5, -3), (layer.shape[0] - 2, 7)):
        np.testing.assert_allclose(shifted(layer.screen(0), np.array(m, float), 24),
                                   np.roll(low, (-m[0], -m[1]), axis=(0, 1))[:24, :24], atol=1e-5 * np.abs(low).max())
    # the fused kernel: random spectra, offsets and weights (one of them 0)
    spectra = [rng.standard_normal((2, 16, 9)).astype(np.float32) for _ in range(3)]
    re, im = List([x[0] for x in spectra]), List([x[1] for x in spectra])
    row0, col0 = np.array([0, 5, 15]), np.array([3, 0, 9])
    frac_row, frac_col, weight = np.array([0.5, 0.1, 0.99]), np.array([0.25, 0.5, 0.0]), np.array([0.7, 0.0, 1.3])
    acc_re, acc_im = np.ones((16, 9), np.float32), np.zeros((16, 9), np.float32)
    add_tiles(re, im, row0, col0, frac_row, frac_col, weight, acc_re, acc_im)
    expected = 1.0 + add_tiles_numpy(re, im, row0, col0, frac_row, frac_col, weight)
    np.testing.assert_allclose(acc_re + 1j * acc_im, expected, atol=2e-6 * np.abs(expected).max())


def test_a_copy_of_the_atmosphere_has_the_same_future():
    """The paired protocol forks the sky: the copy's frames are the original's, bit for bit,
    across screen and tile changes."""
    cfg = AtmosphereConfig(wind_speed_scale=2.0)
    atm = Atmosphere(cfg, 24, 10.95, np.random.default_rng(8), control_limit_per_m=0.5 / 0.56)
    atm.opd_m(0.0)
    fork = copy.deepcopy(atm)
    times = np.arange(0.001, 1.2, 0.037)
    first = [atm.opd_m(t) for t in times]
    for t, frame in zip(times, first):
        np.testing.assert_array_equal(fork.opd_m(t), frame)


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


def test_a_custom_profile_of_kaon303s_layers_is_kaon303_bit_for_bit():
    """The 'custom' profile (what pwfc sky writes) builds its layers as the tabulated ones do:
    KAON 303 given layer by layer (shares unnormalised) is the same sky, frame for frame."""
    from e2e.config import ConfigError, config_from_dict

    dirs = KAON303_DIRECTIONS_DEG
    layers = [{"altitude_m": h, "cn2_fraction": 0.5 * f, "speed_mps": v, "direction_deg": d}
              for (h, f, v), d in zip(KAON303, dirs)]
    custom = config_from_dict({"atmosphere": {"profile": "custom", "layers": layers, "wind_speed_scale": 2.0}})
    assert layer_specs(custom.atmosphere) == pytest.approx(layer_specs(AtmosphereConfig(wind_speed_scale=2.0)))
    a, b = (Atmosphere(c, 24, 10.95, np.random.default_rng(8), control_limit_per_m=0.5 / 0.56)
            for c in (custom.atmosphere, AtmosphereConfig(wind_speed_scale=2.0)))
    for t in (0.0, 0.4, 1.3):
        np.testing.assert_array_equal(a.opd_m(t), b.opd_m(t))
    for bad, phrase in (({"profile": "custom"}, "at least one"),
                        ({"profile": "single", "layers": layers[:1]}, "not 'custom'"),
                        ({"profile": "custom", "layers": layers[:1], "wind_direction_deg": 10.0}, "each layer"),
                        ({"profile": "custom", "layers": [{"cn2_fraction": 0.0, "speed_mps": 5.0}]}, "cn2_fraction")):
        with pytest.raises(ConfigError, match=phrase):
            config_from_dict({"atmosphere": bad})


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
    """The fused kernels (B-spline screens, every tile summed in Fourier space, one inverse FFT)
    against the layers' plain numpy sums, screen by screen and tile by tile."""
    cfg = AtmosphereConfig(wind_direction_deg=[10.0 * i for i in range(7)], frozen_fraction=1.0)
    atm = Atmosphere(cfg, 24, 10.95, rng, control_limit_per_m=0.5 / 0.56)
    times = (0.0, 0.0137, 0.5, 1.23, 3.3, 7.9)  # 3.3 s and 7.9 s: some layers cross-fade their screens
    assert sum(len(layer.active_tiles(t)) == 2 for layer in atm.layers for t in times) >= 3  # and tiles
    for t in times:
        direct = sum(np.sqrt(s.cn2_fraction) * layer.opd_m(t) for s, layer in zip(atm.specs, atm.layers))
        np.testing.assert_allclose(atm.opd_m(t), direct * 0.2 ** (-5 / 6), rtol=1e-5, atol=1e-12)


def test_the_translating_evolution_moves_with_the_wind():
    """``evolution = "translating"`` (Srinath et al. 2015): with no frozen share and boiling far
    slower than the step, the evolving OPD 4 ms later is the same field moved by v dt. A wind of
    one pixel per 4 ms along +x (85.5 m/s): the field at t + dt, column x + 1, equals the field at
    t, column x (to the boiling's kick: 4e-4 of the field, measured); the in-place "slow" (0.26)
    sky does not move."""
    from e2e.atmosphere import Atmosphere
    from e2e.config import AtmosphereConfig

    n, width, dt = 32, 10.95, 4e-3
    speed = width / n / dt  # one pixel per step
    moved = {}
    for evolution in ("translating", "slow"):
        cfg = AtmosphereConfig(profile="single", wind_speed_mps=speed, wind_direction_deg=0.0, frozen_fraction=0.0,
                               evolution=evolution, boiling_time_s=1e4)
        atm = Atmosphere(cfg, n, width, np.random.default_rng(5), control_limit_per_m=0.5 / 0.56)
        a, b = atm.evolving.opd_m(1.0), atm.evolving.opd_m(1.0 + dt)
        moved[evolution] = np.std(b[:, 1:] - a[:, :-1]) / np.std(a)
    assert moved["translating"] < 2e-3
    assert moved["slow"] > 0.05
