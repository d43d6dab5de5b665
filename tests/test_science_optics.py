"""Science optics with known answers: the vortex against HCIPy, coronagraphic suppression,
leakage on the Keck pupil, Strehl, speckle positions, halos of AO residuals, pointing."""
import numpy as np
import hcipy
import pytest

from conftest import CLEAN, radius_lod, science_camera as camera
from e2e.config.science import ScienceConfig, TargetConfig
from e2e.science import HcipyReference, PowerLawScreen, QuasiStaticAberrations, ScienceCamera, VortexFilter
from e2e.telescope import KECK_DIAMETER_M, keck_aperture, make_pupil_grid


def circular(grid, diameter_m=KECK_DIAMETER_M):
    return hcipy.evaluate_supersampled(hcipy.make_circular_aperture(diameter_m), grid, 8)


def power_law_screen(rng, ny, nx, rms_m, index=11 / 3):
    """Random periodic screen with a 2-D PSD ~ f^-index (Kolmogorov by default), RMS ``rms_m``."""
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(nx), np.fft.fftfreq(ny)))
    amp = np.where(f > 0, f, np.inf) ** (-index / 2)
    screen = np.real(np.fft.ifft2(amp * (rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx)))))
    return screen / screen.std() * rms_m


def test_vortex_filter_equals_hcipy_multiscale_vortex(grid48):
    rng = np.random.default_rng(1)
    field = (rng.standard_normal(grid48.size) + 1j * rng.standard_normal(grid48.size))
    vortex = VortexFilter(grid48, 2, q=1024)
    ref = vortex.reference.forward(hcipy.Wavefront(hcipy.Field(field, grid48), 1.0)).electric_field.shaped
    ours = vortex.forward(field.reshape(48, 48))
    assert np.abs(ours - ref).max() < 1e-10 * np.abs(ref).max()


def test_camera_matches_the_straightforward_hcipy_pipeline(grid48):
    cam = camera(grid48, keck_aperture(grid48), band="K", subarray_px=64, ncpa_rms_nm=80.0)
    opd = power_law_screen(np.random.default_rng(2), 48, 48, 150e-9).ravel()
    ours, ref = cam.forward(opd), HcipyReference(cam).forward(opd)
    assert np.abs(ours - ref).max() < 1e-5 * ref.max()  # complex64 detector transform


def test_low_q_vortex_is_accurate_for_charge_2(grid48):
    ap = keck_aperture(grid48)
    a = camera(grid48, ap, band="K", subarray_px=64, vortex_q=32, **CLEAN).forward(np.zeros(grid48.size))
    b = camera(grid48, ap, band="K", subarray_px=64, vortex_q=1024, **CLEAN).forward(np.zeros(grid48.size))
    assert np.abs(a - b).max() < 1e-4 * b.max()


def test_flat_wavefront_on_circular_pupil_is_suppressed_below_1e7():
    grid = make_pupil_grid(64)
    cam = camera(grid, circular(grid), subarray_px=64, **CLEAN)
    cam_stop = ScienceCamera.from_config(ScienceConfig(subarray_px=64, **CLEAN), TargetConfig(), grid,
                                         circular(grid), np.random.default_rng(0),
                                         lyot_stop=circular(grid, 0.95 * KECK_DIAMETER_M))
    assert cam.pupil.lyot_stop_name == "lband_2018" and cam_stop.pupil.lyot_stop_name == "custom"
    coro = cam_stop.to_dn_per_frame(cam_stop.forward(np.zeros(grid.size)))
    peak_ratio = coro.max() / cam_stop.perfect_psf().max()
    assert peak_ratio < 1e-7  # ideal: 0; measured 2.4e-8 on this 64-px grid, the sampling's (docs/SCIENCE.md)


def test_keck_pupil_with_the_lband_stop_leaks_a_finite_amount():
    grid = make_pupil_grid(64)
    cam = camera(grid, keck_aperture(grid), subarray_px=128, **CLEAN)
    coro = cam.to_dn_per_frame(cam.forward(np.zeros(grid.size)))
    peak_ratio = coro.max() / cam.perfect_psf().max()
    # a regression band (+-20 % around the measured 8.5e-3, the central obscuration's leak,
    # docs/SCIENCE.md), not a derived bound
    assert peak_ratio == pytest.approx(8.5e-3, rel=0.2)
    without_vortex = camera(grid, keck_aperture(grid), subarray_px=128, coronagraph=False,
                            lyot_stop="lband_2018", **CLEAN)
    assert coro.sum() < 0.1 * without_vortex.to_dn_per_frame(without_vortex.forward(np.zeros(grid.size))).sum()


def test_strehl_follows_marechal_for_static_aberrations(grid48):
    cam = camera(grid48, keck_aperture(grid48), band="K", coronagraph=False, subarray_px=64,
                 ncpa_rms_nm=150.0, quasistatic_rms_nm=0.0)
    mask = cam.pupil.aperture > 0.5
    rms = cam.ncpa_opd[mask].std()
    expected = np.exp(-(2 * np.pi * rms / cam.band.wavelength_m) ** 2)
    assert cam.strehl(cam.offaxis_psf()) == pytest.approx(expected, rel=0.05)
    assert cam.strehl(cam.perfect_psf()) == pytest.approx(1.0)


@pytest.mark.parametrize("band", ["Lp", "K"])
def test_sinusoidal_ripple_puts_speckles_at_f_lambda_over_d(grid48, band):
    cycles = 6
    cam = camera(grid48, circular(grid48), band=band, coronagraph=False, subarray_px=128, **CLEAN)
    x = grid48.x
    opd = 150e-9 * np.cos(2 * np.pi * cycles * x / KECK_DIAMETER_M)  # speckle >> PSF wings
    img = cam.forward(opd)
    n = cam.shape[0]
    row = img[n // 2, n // 2:]
    expected = cycles * cam.lambda_over_d_px
    near = np.abs(np.arange(row.size) - expected) < 2
    i = np.nonzero(near)[0][np.argmax(row[near])]
    found = i + 0.5 * (row[i - 1] - row[i + 1]) / (row[i - 1] - 2 * row[i] + row[i + 1])  # parabolic peak
    assert found == pytest.approx(expected, abs=0.1)


def test_polychromatic_speckles_spread_radially(grid48):
    x = grid48.x
    opd = 40e-9 * np.cos(2 * np.pi * 8 * x / KECK_DIAMETER_M)

    def radial_width(n_wavelengths):
        cam = camera(grid48, circular(grid48), band="K", coronagraph=False, subarray_px=96,
                     n_wavelengths=n_wavelengths, **CLEAN)
        img = cam.forward(opd)
        n = cam.shape[0]
        centre = 8 * cam.lambda_over_d_px
        xs = np.arange(n) - n // 2
        win = np.abs(xs - centre) < 1.5 * cam.lambda_over_d_px
        prof = img[n // 2 - 2:n // 2 + 3].sum(axis=0)[win]
        mean = np.sum(prof * xs[win]) / prof.sum()
        return np.sqrt(np.sum(prof * (xs[win] - mean) ** 2) / prof.sum()), img.sum()

    mono, flux_mono = radial_width(1)
    poly, flux_poly = radial_width(5)
    assert poly > 1.1 * mono  # K is 15 % wide: the speckle at 8 lambda/D stretches by ~5 px
    assert flux_poly == pytest.approx(flux_mono, rel=0.02)


def _halo(cam, opds, r_lod, lo=3.0, hi=7.0):
    mean = sum(cam.forward(o) for o in opds) / len(opds)
    return mean, mean[(r_lod > lo) & (r_lod < hi)].mean()


def test_larger_residuals_give_a_brighter_halo_at_3_to_7_lambda_over_d(grid48):
    """Small-phase regime: the halo above the leakage grows as the residual variance (x4 for x2)."""
    cam = camera(grid48, keck_aperture(grid48), band="K", subarray_px=64, **CLEAN)
    r, _ = radius_lod(cam)
    rng = np.random.default_rng(5)
    screens = [power_law_screen(rng, 48, 48, 1.0, index=2.0).ravel() for _ in range(4)]
    _, leak = _halo(cam, [np.zeros(grid48.size)], r)
    _, small = _halo(cam, [50e-9 * s for s in screens], r)
    _, large = _halo(cam, [100e-9 * s for s in screens], r)
    assert small > 1.2 * leak
    assert 3.0 < (large - leak) / (small - leak) < 5.0


def test_servo_lag_residual_gives_a_butterfly_along_the_wind(grid48):
    """A screen moving along +x, corrected with the screen of `lag` steps earlier: the residual
    phi(x - v t) - phi(x - v (t - lag)) has a PSD ~ sin^2(pi f_x v lag): no power along f_y, so
    the halo lies along x, the wind direction."""
    cam = camera(grid48, circular(grid48), band="K", subarray_px=64, **CLEAN)
    r, angle = radius_lod(cam)
    rng = np.random.default_rng(7)
    big = power_law_screen(rng, 48, 48 * 8, 400e-9)
    shift, lag = 3, 1
    opds = [(big[:, t * shift:t * shift + 48] - big[:, (t - lag) * shift:(t - lag) * shift + 48]).ravel()
            for t in range(1, 40, 2)]
    mean, _ = _halo(cam, opds, r)
    ring = (r > 3) & (r < 7)
    along_x = ring & ((np.abs(angle) < 25) | (np.abs(angle) > 155))
    along_y = ring & (np.abs(np.abs(angle) - 90) < 25)
    assert mean[along_x].mean() > 3 * mean[along_y].mean()


def test_pointing_offset_moves_the_star_and_jitter_draws_per_snapshot(grid48):
    cam = camera(grid48, circular(grid48), band="K", coronagraph=False, subarray_px=64,
                 pointing_offset_x_mas=30.0, pointing_offset_y_mas=-20.0, **CLEAN)
    img = cam.forward(np.zeros(grid48.size))
    n = cam.shape[0]
    yy, xx = np.mgrid[:n, :n] - n // 2
    core = np.hypot(xx - 3, yy + 2) < 5
    cx, cy = (img * xx)[core].sum() / img[core].sum(), (img * yy)[core].sum() / img[core].sum()
    assert cx == pytest.approx(30.0 / 9.971, abs=0.05)
    assert cy == pytest.approx(-20.0 / 9.971, abs=0.05)
    still = camera(grid48, keck_aperture(grid48), band="K", subarray_px=64, **CLEAN)
    assert np.array_equal(still.forward(np.zeros(grid48.size)), still.forward(np.zeros(grid48.size)))
    shaky = camera(grid48, keck_aperture(grid48), band="K", subarray_px=64, jitter_mas=5.0, **CLEAN)
    a, b = shaky.forward(np.zeros(grid48.size)), shaky.forward(np.zeros(grid48.size))
    assert not np.allclose(a, b)
    assert a.max() > still.forward(np.zeros(grid48.size)).max()  # off-centre star leaks more


def test_power_law_screen_has_the_configured_expected_rms():
    mask = np.hypot(*np.mgrid[-20:20, -20:20] + 0.5) < 19
    screen = PowerLawScreen(mask, 2.0, 50e-9)
    rng = np.random.default_rng(11)
    rms = [screen.opd(screen.coefficients(rng))[mask].std() for _ in range(300)]
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(50e-9, rel=0.05)
    one = screen.opd(screen.coefficients(rng))[mask]
    yy, xx = np.nonzero(mask)
    assert abs(np.mean(one)) < 1e-12 and abs(np.corrcoef(one, xx)[0, 1]) < 1e-6  # no piston / tilt


def test_quasistatic_aberrations_decorrelate_over_their_timescale():
    mask = np.hypot(*np.mgrid[-16:16, -16:16] + 0.5) < 15
    qs = QuasiStaticAberrations(PowerLawScreen(mask, 2.0, 20e-9), 300.0, np.random.default_rng(3))
    c0 = qs.coefficients.copy()
    qs.advance(300.0)
    corr = np.real(np.vdot(c0, qs.coefficients)) / np.vdot(c0, c0).real
    assert corr == pytest.approx(np.exp(-1), abs=0.03)
    assert np.mean(np.abs(qs.coefficients) ** 2) == pytest.approx(1.0, rel=0.05)  # stationary


def test_science_grid_finer_than_the_loop_grid(grid48):
    """pupil_pixels = 96 on a 48-px loop grid: the OPD is resampled, the aperture (None: Keck)
    and the stop are built on the finer grid, and a tilt moves the star as on the loop's grid."""
    tilt_rad = 25.0 / 206264806.0  # 25 mas
    opd = tilt_rad * grid48.x
    shifts = []
    for pixels, aperture in ((None, keck_aperture(grid48)), (96, None)):
        cam = camera(grid48, aperture, band="K", coronagraph=False, subarray_px=64,
                     pupil_pixels=pixels, **CLEAN)
        img = cam.forward(opd)
        n = cam.shape[0]
        yy, xx = np.mgrid[:n, :n] - n // 2
        core = np.hypot(xx - 2.5, yy) < 5
        shifts.append((img * xx)[core].sum() / img[core].sum())
    assert cam.grid.shape[0] == 96 and cam.photometry.geometric_area_m2 == pytest.approx(71.7, rel=0.02)
    assert shifts[0] == pytest.approx(25.0 / 9.971, abs=0.05)
    assert shifts[1] == pytest.approx(shifts[0], abs=0.05)
