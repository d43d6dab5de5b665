"""Detector and frame synthesis with known answers: photometry against the published zero points,
background, noise, DN as the sum of the coadds, convergence of the mean halo, and companions
put back in place by VIP's derotation."""
import numpy as np
import pytest
from astropy import units as u
from astropy.modeling.models import BlackBody

from conftest import CLEAN, radius_lod, science_camera as camera
from e2e import lyot, sky
from e2e.config.science import CompanionConfig, TargetConfig
from e2e.science import (FrameAccumulator, PowerLawScreen, QuasiStaticAberrations, segment_schedule,
                         snapshot_times_s)
from e2e.telescope import keck_aperture

H, C = 6.62607015e-34, 2.99792458e8
DARK_SKY = dict(sky_mag_arcsec2=40.0, emissivity=0.0, dark_e_per_s=0.0)
# Vega F_lambda of the MKO filters, Tokunaga & Vacca (2005), W m^-2 um^-1 (the published numbers)
F0 = {"Lp": 5.31e-11, "K": 4.00e-10}
WIDTH_UM = {"Lp": 0.700, "K": 0.336}  # NIRC2 filter page (SOURCES.md)
CENTRE_M = {"Lp": 3.776e-6, "K": 2.196e-6}


@pytest.fixture(scope="module")
def aperture(grid48):
    return keck_aperture(grid48)


def photons_per_s(band, mag, area_m2, throughput):
    return F0[band] * 10 ** (-0.4 * mag) * WIDTH_UM[band] / (H * C / CENTRE_M[band]) * area_m2 * throughput


def test_keck_collecting_area(grid48, aperture):
    cam = camera(grid48, aperture, band="K", subarray_px=64, **CLEAN)
    # 36 segments of 2.104 m^2 = 75.7, less the 2.6 m obscuration outside the missing central
    # segment (3.2 m^2), the spiders (~0.65 m^2) and the gaps (~0.3 %): ~71.7 m^2
    assert cam.photometry.geometric_area_m2 == pytest.approx(71.7, rel=0.02)


@pytest.mark.parametrize("band", ["K", "Lp"])
def test_frame_counts_match_magnitude_zero_point_throughput_itime_coadds(grid48, aperture, band):
    target = TargetConfig(mag_science=6.5)
    cfg = dict(band=band, coronagraph=False, subarray_px=160 if band == "Lp" else 128, itime_s=0.2,
               coadds=50, throughput=0.4, gain_e_per_dn=4.0, **CLEAN, **DARK_SKY)
    cam = camera(grid48, aperture, target=target, **cfg)
    acc = cam.new_accumulator()
    acc.add(cam.forward(np.zeros(grid48.size)))
    dn = acc.frame(np.random.default_rng(1)).sum()
    expected = photons_per_s(band, 6.5, cam.photometry.geometric_area_m2, 0.4) * 0.2 * 50 / 4.0
    # only a deficit is physical (the PSF's wings outside the sub-array: measured 0.5 % in K, 1.1 %
    # in L'); the photon noise on 1e8 DN is 1e-4
    assert 0.98 * expected < dn < 1.001 * expected


def test_lband_background_matches_the_sky_and_a_grey_body(grid48, aperture):
    target = TargetConfig(mag_science=30.0)
    base = dict(band="Lp", subarray_px=64, throughput=0.5, dark_e_per_s=0.0, **CLEAN)
    stop_area = float(np.sum(np.asarray(lyot.lyot_stop("lband_2018", grid48)) * np.asarray(aperture))
                      * grid48.delta[0] * grid48.delta[1])
    pixel_arcsec2 = 0.009971**2
    sky_only = camera(grid48, aperture, target=target, emissivity=0.0, **base)
    expected_sky = photons_per_s("Lp", 2.91, stop_area, 0.5) * pixel_arcsec2
    assert sky_only.background_e_per_s == pytest.approx(expected_sky, rel=0.01)
    frame = sky_only.new_accumulator()
    frame.add(sky_only.forward(np.zeros(grid48.size)))
    median = np.median(frame.frame(np.random.default_rng(0)))
    assert median == pytest.approx(expected_sky * 0.3 * 90 / 4.0, rel=0.01)

    grey = camera(grid48, aperture, target=target, emissivity=1.0, sky_mag_arcsec2=40.0,
                  warm_optics_temperature_k=280.0, **base)
    b_nu = BlackBody(280 * u.K)(C / CENTRE_M["Lp"] * u.Hz).to_value(u.W / u.m**2 / u.Hz / u.sr)
    b_lambda = b_nu * C / CENTRE_M["Lp"] ** 2  # W m^-2 m^-1 sr^-1
    omega = (0.009971 / 206264.806) ** 2
    expected_thermal = b_lambda * 0.700e-6 * omega * stop_area * 0.5 / (H * C / CENTRE_M["Lp"])
    assert grey.background_e_per_s == pytest.approx(expected_thermal, rel=0.01)


def test_read_noise_dark_and_photon_noise(grid48, aperture):
    target = TargetConfig(mag_science=30.0)
    rng = np.random.default_rng(4)
    quiet = camera(grid48, aperture, target=target, band="K", subarray_px=96, read_noise_e=50.0,
                   gain_e_per_dn=4.0, coadds=90, **CLEAN, **DARK_SKY)
    acc = quiet.new_accumulator()
    acc.add(quiet.forward(np.zeros(grid48.size)))
    frame = acc.frame(rng)
    assert frame.std() == pytest.approx(50.0 * np.sqrt(90) / 4.0, rel=0.03)  # RN per coadd, summed
    assert abs(frame.mean()) < 3 * 50.0 * np.sqrt(90) / 4.0 / 96

    dark = camera(grid48, aperture, target=target, band="Lp", subarray_px=96, read_noise_e=50.0,
                  gain_e_per_dn=4.0, **CLEAN, **{**DARK_SKY, "dark_e_per_s": 2000.0})
    acc = dark.new_accumulator()
    acc.add(dark.forward(np.zeros(grid48.size)))
    frame = acc.frame(rng)
    mean_e = 2000.0 * 27.0
    assert frame.mean() == pytest.approx(mean_e / 4.0, rel=0.003)
    assert frame.var() == pytest.approx((mean_e + 50.0**2 * 90) / 16.0, rel=0.04)  # Poisson + read


def test_dn_is_the_sum_of_the_coadds(grid48, aperture):
    common = dict(band="K", coronagraph=False, subarray_px=64, itime_s=0.3, **CLEAN)
    a = camera(grid48, aperture, coadds=10, **common)
    b = camera(grid48, aperture, coadds=20, **common)
    img = a.forward(np.zeros(grid48.size))
    fa, fb = a.new_accumulator(), b.new_accumulator()
    fa.add(img)
    fb.add(img)
    assert np.allclose(fb.expected_dn(), 2 * fa.expected_dn())
    assert np.allclose(a.offaxis_psf() * 2, b.offaxis_psf())


def test_accumulator_averages_snapshots_and_reproduces_frames(grid48, aperture):
    cam = camera(grid48, aperture, band="K", subarray_px=64, **CLEAN)
    acc = cam.new_accumulator()
    assert isinstance(acc, FrameAccumulator)
    with pytest.raises(ValueError):
        acc.frame(np.random.default_rng(0))
    one, two = np.full(cam.shape, 10.0), np.full(cam.shape, 30.0)
    acc.add(one)
    acc.add(two)
    assert acc.n_snapshots == 2 and np.allclose(acc.mean_rate(), 20.0)
    expected = (20.0 + cam.background_e_per_s + cam.cfg.dark_e_per_s) * 27.0 / cam.cfg.gain_e_per_dn
    assert np.allclose(acc.expected_dn(), expected)
    assert np.array_equal(acc.frame(np.random.default_rng(9)), acc.frame(np.random.default_rng(9)))


def test_offaxis_and_perfect_psf_are_odd_centred_and_in_frame_units(grid48, aperture):
    cam = camera(grid48, aperture, band="K", subarray_px=64, ncpa_rms_nm=100.0)
    psf, perfect = cam.offaxis_psf(), cam.perfect_psf()
    assert psf.shape[0] % 2 == 1 and psf.shape == perfect.shape
    c = psf.shape[0] // 2
    assert np.unravel_index(perfect.argmax(), perfect.shape) == (c, c)
    assert cam.strehl(psf) < 1.0 == cam.strehl(perfect)
    # same flux as the star through the open parts of the stop, in DN per frame (sum of coadds)
    stop_fraction = cam.photometry.stop_area_m2 / cam.photometry.geometric_area_m2
    full = cam.star_rate_e_per_s * stop_fraction * 27.0 / 4.0
    assert 0.8 * full < perfect.sum() < full
    assert cam.fwhm_px == pytest.approx(1.03 * cam.lambda_over_d_px * 10.95 / 9.3, rel=0.1)
    with pytest.raises(ValueError):
        cam.offaxis_psf(size_px=10)


def test_transmission_curve_has_vip_format_and_vortex_shape(grid48, aperture):
    cam = camera(grid48, aperture, band="K", subarray_px=64, **CLEAN)
    t = cam.transmission_curve(n_inner=12, n_outer=4, position_angles_deg=(0.0, 90.0))
    assert t.shape[0] == 2 and t[0, 0] == 0 and np.all(np.diff(t[0]) > 0)
    assert t[0, -1] >= np.sqrt(2) * 64 / 2  # VIP would otherwise pad it with a jump to 1
    lod = cam.lambda_over_d_px
    assert t[1, 0] < 0.05  # the star itself is rejected
    assert np.interp(0.8 * lod, t[0], t[1]) < 0.35
    assert np.interp(5 * lod, t[0], t[1]) > 0.85
    assert np.all(t[1] <= 1.05)


def test_mean_halo_converges_as_one_over_sqrt_segment_length(grid48, aperture):
    """Synthetic residual process: an Ornstein-Uhlenbeck power-law screen with a correlation time
    of 4 snapshots. The difference between the mean halo of a segment of T snapshots and of 2T
    (the first T and the next T) shrinks as T^-1/2 once T >> the correlation time."""
    cam = camera(grid48, aperture, band="K", subarray_px=64, **CLEAN)
    mask = np.asarray(aperture).reshape(48, 48) > 0.5
    process = QuasiStaticAberrations(PowerLawScreen(mask, 2.0, 150e-9), 4.0, np.random.default_rng(2))
    r, _ = radius_lod(cam)
    ring = (r > 3) & (r < 7)
    halos = []
    for _ in range(512):
        process.advance(1.0)
        halos.append(cam.forward(process.opd().ravel())[ring])
    cumulative = np.cumsum(halos, axis=0)
    lengths = np.array([16, 32, 64, 128, 256])
    diffs = []
    for t in lengths:
        mean_t, mean_2t = cumulative[t - 1] / t, cumulative[2 * t - 1] / (2 * t)
        diffs.append(np.sqrt(np.mean((mean_t - mean_2t) ** 2)) / mean_2t.mean())
    slope = np.polyfit(np.log(lengths), np.log(diffs), 1)[0]
    assert -0.75 < slope < -0.3
    assert diffs[-1] < diffs[0] / 2.5


def test_segment_schedule_and_snapshot_times():
    assert segment_schedule(0.5, 10, 1000.0) == (1, 500, 50)
    assert segment_schedule(27.0, 10, 1000.0) == (1, 27000, 2700)  # the exact mode
    assert segment_schedule(0.001, 10, 1000.0) == (1, 1, 1)
    assert segment_schedule(0.25, 10, 1000.0, 5) == (5, 50, 5)
    times = snapshot_times_s(100.0, 27.0, 3)
    assert np.allclose(times, [104.5, 113.5, 122.5])


def _peak_position(image, guess_xy, box=3):
    x0, y0 = int(round(guess_xy[0])), int(round(guess_xy[1]))
    sub = image[y0 - box:y0 + box + 1, x0 - box:x0 + box + 1]
    sub = np.clip(sub - np.median(sub), 0, None)
    yy, xx = np.mgrid[-box:box + 1, -box:box + 1]
    return x0 + (sub * xx).sum() / sub.sum(), y0 + (sub * yy).sum() / sub.sum()


def test_companion_rotates_as_vip_injects_it_and_derotation_puts_it_back(grid48, aperture):
    import vip_hci

    sep_lod, pa = 5.0, 30.0
    target = TargetConfig(companions=[CompanionConfig(separation_lod=sep_lod, position_angle_deg=pa,
                                                      contrast=1e-2)])
    with_c = camera(grid48, aperture, target=target, band="K", subarray_px=64, **CLEAN)
    alone = camera(grid48, aperture, band="K", subarray_px=64, **CLEAN)
    angles = sky.parallactic_angles_deg(10.0, -0.3, np.array([0.0, 300.0, 600.0, 900.0]))
    assert np.ptp(angles) > 15
    star = alone.forward(np.zeros(grid48.size))
    cube = np.array([with_c.forward(np.zeros(grid48.size), q) - star for q in angles])
    r_px = sep_lod * with_c.lambda_over_d_px
    theta = sky.companion_theta_deg(pa)
    c = 64 // 2

    # VIP's own injection of a point source at (r, theta) with the same angles
    psf = np.zeros((9, 9))
    psf[4, 4] = 1.0
    vip_cube = vip_hci.fm.cube_inject_companions(np.zeros((4, 64, 64)), psf, angles, 1.0, r_px,
                                                 theta=theta, imlib="vip-fft", verbose=False)
    for ours, theirs in zip(cube, vip_cube):
        guess = np.unravel_index(np.argmax(theirs), theirs.shape)[::-1]
        assert np.allclose(_peak_position(ours, guess), _peak_position(theirs, guess), atol=0.5)

    derotated = vip_hci.preproc.cube_derotate(cube, angles, imlib="vip-fft")
    home = (c + r_px * np.cos(np.radians(theta)), c + r_px * np.sin(np.radians(theta)))
    for frame in derotated:
        assert np.allclose(_peak_position(frame, home), home, atol=0.5)
