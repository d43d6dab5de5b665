"""Contrast curves with known answers, on the real NACO beta Pic sequence and on synthetic cubes.

NACO facts (tests/data/naco_betapic/README.md): pxscale 0.02719 arcsec/px, FWHM 4.80 px,
starphot 764939.6. The cube is cropped to 61 px (radius 30 px, ~6 FWHM) to keep this fast.
"""
from pathlib import Path

import numpy as np
import pytest
import vip_hci as vip
from photutils.aperture import CircularAperture, aperture_photometry

from pipelines import adi, contrast, io, process
from pipelines.errors import PipelineInputError

NACO = Path(__file__).parent / "data" / "naco_betapic"
PXSCALE, FWHM, STARPHOT = 0.02719, 4.80, 764939.6
CROP = 30


@pytest.fixture(scope="module")
def naco():
    cube = io.read_cube(NACO / "naco_betapic_cube.fits")
    angles = io.read_angles(NACO / "naco_betapic_pa.fits")
    psf = io.read_psf(NACO / "naco_betapic_psf.fits")
    return cube, angles, psf


#: VIP's contrast_curve(noise_sep=None): samples and companions every FWHM, one branch, fixed S/N
VIP_FWHM_SAMPLING = dict(noise_step_px=None, nbranch=1, fc_iterations=1)


@pytest.fixture(scope="module")
def naco_settings():
    return process.ContrastSettings(fwhm_px=FWHM, pxscale_arcsec=PXSCALE, starphot=STARPHOT,
                                    crop_radius_px=CROP, **VIP_FWHM_SAMPLING)


@pytest.fixture(scope="module")
def naco_curve(naco, naco_settings):
    cube, angles, psf = naco
    return process.process_single(cube, angles, psf, naco_settings)


def test_pipeline_at_fwhm_sampling_equals_vip_contrast_curve(naco, naco_curve):
    """Our contrast curve is VIP's, step by step (our throughput loop on VIP's primitives, so
    that the companions' flux can differ per separation): with VIP's fixed S/N, one branch and
    FWHM sampling it must give vip.metrics.contrast_curve(noise_sep=None) to rounding. Wiring
    and rewriting only; the physics is in the injection-recovery and noise-only tests below."""
    cube, angles, psf = naco
    c = 50  # star pixel of the 101 x 101 NACO frames
    cropped = np.array(cube[:, c - CROP:c + CROP + 1, c - CROP:c + CROP + 1], dtype=float)
    df = vip.metrics.contrast_curve(
        cropped, angles, psf, FWHM, PXSCALE, STARPHOT, vip.psfsub.median_sub, sigma=5,
        nbranch=1, theta=0, inner_rad=1, fc_rad_sep=3, noise_sep=None, fc_snr=10,
        student=True, smooth=False, plot=False, verbose=False, imlib="vip-fft", nproc=1)
    np.testing.assert_allclose(naco_curve.sep_px, df["distance"], rtol=1e-12)
    np.testing.assert_allclose(naco_curve.sep_arcsec, df["distance_arcsec"], rtol=1e-12)
    np.testing.assert_allclose(naco_curve.noise, df["noise"], rtol=1e-9)
    np.testing.assert_allclose(naco_curve.throughput, df["throughput"], rtol=1e-9)
    np.testing.assert_allclose(naco_curve.contrast_gaussian, df["sensitivity_gaussian"], rtol=1e-9)
    np.testing.assert_allclose(naco_curve.contrast_student, df["sensitivity_student"], rtol=1e-9)
    # real contrast on real data: 1e-3-ish at 3 FWHM, decreasing outwards, never clipped
    assert np.all(np.isfinite(naco_curve.contrast_student))
    assert 1e-4 < naco_curve.contrast_student[2] < 1e-2
    assert np.all(np.diff(naco_curve.contrast_student) < 0)


def test_fake_companions_do_not_overlap(naco_curve):
    """Fake-companion separations are 1 FWHM apart, so those of one pattern (fc_rad_sep = 3
    samples apart) are 3 FWHM apart, whatever the noise sampling."""
    np.testing.assert_allclose(np.diff(naco_curve.throughput_sep_px), FWHM)
    assert naco_curve.settings["fc_rad_sep"] * FWHM >= 3 * FWHM


@pytest.fixture(scope="module")
def naco_curve_px(naco):
    """The default curve: VIP's resolution (noise every pixel), 4 branches, companions at the
    limit flux."""
    cube, angles, psf = naco
    return process.process_single(cube, angles, psf, process.ContrastSettings(
        fwhm_px=FWHM, pxscale_arcsec=PXSCALE, starphot=STARPHOT, crop_radius_px=CROP))


def test_curve_at_vip_resolution_matches_vip_contrast_curve_at_every_sample(naco, naco_curve_px):
    """Against vip.metrics.contrast_curve with its default sampling (noise_sep=1) and the same
    settings (4 branches, fc_snr 10, order-2 throughput spline, no smoothing): the same samples,
    the same noise and student threshold at every one (1e-9). The contrasts differ only by the
    throughput: VIP's companions are 3 *pixels* apart (overlapping) at 10 x noise, ours 3 FWHM
    apart at the limit flux (measured: ours/VIP 0.90-1.29, 1.29 at 1 FWHM where VIP's brighter
    companions overestimate the throughput; 1.36e-2, 1.60e-3, 6.4e-4 against VIP's 1.33e-2,
    1.62e-3, 6.1e-4 at 0.2, 0.4, 0.6 arcsec). Asserted: within 0.8-1.4 at every sample, within
    10 % beyond 2 FWHM in the median."""
    cube, angles, psf = naco
    cropped = adi.crop_cube(cube, CROP)
    df = vip.metrics.contrast_curve(
        cropped, angles, psf, FWHM, PXSCALE, STARPHOT, vip.psfsub.median_sub, sigma=5,
        nbranch=4, theta=0, inner_rad=1, fc_rad_sep=3, fc_snr=10, student=True, smooth=False,
        plot=False, verbose=False, imlib="vip-fft", nproc=1)
    ours = naco_curve_px
    np.testing.assert_allclose(ours.sep_px, df["distance"], rtol=1e-12)
    np.testing.assert_allclose(ours.noise, df["noise"], rtol=1e-9)
    np.testing.assert_allclose(ours.sigma_student, df["sigma corr"], rtol=1e-9)
    ratio = ours.contrast_student / np.asarray(df["sensitivity_student"])
    assert np.all((ratio > 0.8) & (ratio < 1.4)), ratio
    assert np.median(ratio[ours.sep_px > 2 * FWHM]) == pytest.approx(1.0, abs=0.1)
    for at in (0.2, 0.4, 0.6):
        mine = np.interp(at, ours.sep_arcsec, ours.contrast_student)
        theirs = np.interp(at, df["distance_arcsec"], df["sensitivity_student"])
        assert mine == pytest.approx(theirs, rel=0.1), at


def test_student_threshold_matches_mawet_2014(naco_curve):
    """Mawet et al. 2014's threshold at n = floor(2 pi r / FWHM) resolution elements, computed
    another way (Student's inverse CDF as scipy.special.stdtrit, the 5 sigma false-positive
    fraction as erfc(5 / sqrt 2) / 2): 34.4 sigma at n = 6 (1 FWHM), 10.7 at 12, 5.37 at 100,
    and 5 in the Gaussian limit."""
    from scipy import special

    def mawet(n):
        return special.stdtrit(n - 1, 1 - 0.5 * special.erfc(5 / np.sqrt(2))) * np.sqrt(1 + 1 / n)

    n = np.floor(2 * np.pi * naco_curve.sep_px / FWHM)
    np.testing.assert_allclose(naco_curve.sigma_student, mawet(n), rtol=1e-9)
    np.testing.assert_allclose(contrast.student_sigma(np.array([1.0, 2.0, 16.0, 1600.0]) * FWHM, FWHM),
                               [34.3987, 10.6760, 5.37452, 5.00350], rtol=1e-4)


def _inject_and_reduce(cropped, angles, psf, contrast_value, r, theta):
    psf_n = vip.fm.normalize_psf(psf, FWHM, size=15, verbose=False)  # 1 in a FWHM aperture
    cube_fc = vip.fm.cube_inject_companions(cropped, psf_n, angles, contrast_value * STARPHOT,
                                            rad_dists=[r], theta=theta, imlib="vip-fft")
    return adi.median_adi(cube_fc, angles)


def test_injected_companion_is_recovered_where_and_as_bright_as_its_contrast_implies(
        naco, naco_curve):
    """Companions at twice the 5-sigma Gaussian contrast at 4 FWHM (implied S/N ~ 10), injected
    one at a time at three position angles.

    Implied S/N (Mawet 2014 estimator, as vip.metrics.snr measures it): the empty frame's S/N
    at that position plus contrast x starphot x throughput / sigma_ring, sigma_ring being the
    student-corrected std of the ring's background apertures in the empty frame. Tolerance 30 %
    per position and 15 % on the mean of the three: the recovered flux of a *single* faint
    companion scatters by ~10 % with azimuth around VIP's throughput (median ADI is not
    linear), and the companion's own negative ADI lobes widen the ring's std by ~10 %. A
    factor-2 error in starphot, throughput or PSF normalisation is far outside.
    """
    cube, angles, psf = naco
    cropped = adi.crop_cube(cube, CROP)
    k = 3
    r = naco_curve.sep_px[k]
    assert r == pytest.approx(4 * FWHM)
    c_inj = 2.0 * naco_curve.contrast_gaussian[k]
    ratios = []
    for theta in (60.0, 180.0, 300.0):
        frame = _inject_and_reduce(cropped, angles, psf, c_inj, r, theta)
        xy = contrast.companion_xy(cropped.shape[-1], r, theta)
        # position: the S/N along the companion's ring peaks at its position angle
        ring = np.arange(0.0, 360.0, 2.0)
        snrs = [contrast.snr_at(frame, contrast.companion_xy(frame.shape[-1], r, t), FWHM)
                for t in ring]
        dtheta = (ring[int(np.argmax(snrs))] - theta + 180) % 360 - 180
        assert abs(np.deg2rad(dtheta) * r) <= 1.0, theta  # within 1 px along the ring
        # brightness: measured S/N against the S/N the contrast implies
        _, _, _, bg, snr_empty = vip.metrics.snr(naco_curve.final_frame, xy, FWHM,
                                                 full_output=True)
        sigma_ring = bg.std(ddof=1) * np.sqrt(1 + 1 / bg.size)
        implied = snr_empty + c_inj * STARPHOT * naco_curve.throughput[k] / sigma_ring
        ratios.append(contrast.snr_at(frame, xy, FWHM) / implied)
    assert np.all(np.abs(np.array(ratios) - 1.0) <= 0.30), ratios
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.15), ratios


# --------------------------------------------------------------------------------------------
# noise-only synthetic cube


N_FRAMES, SIZE, FWHM_S, SIGMA_PIX, STARPHOT_S = 40, 81, 4.0, 3.0, 1.0e4


def _gaussian_psf(fwhm):
    yy, xx = np.mgrid[-7:8, -7:8]
    return np.exp(-(xx ** 2 + yy ** 2) / (2 * (fwhm / 2.3548) ** 2))


def _vip_ring_aperture_sums(frame, radius, fwhm):
    """Aperture sums on the ring VIP's noise_per_annulus uses (re-derived here)."""
    c = frame.shape[0] // 2
    npoints = 2 * np.pi * radius / fwhm
    step = 360.0 / npoints
    t = np.deg2rad(step * np.arange(int(npoints)))
    xy = np.c_[c + radius * np.cos(t), c + radius * np.sin(t)]
    return np.asarray(aperture_photometry(frame, CircularAperture(xy, fwhm / 2))["aperture_sum"])


@pytest.fixture(scope="module")
def noise_only():
    rng = np.random.default_rng(1)
    cube = rng.normal(0.0, SIGMA_PIX, (N_FRAMES, SIZE, SIZE))
    angles = np.linspace(0.0, 180.0, N_FRAMES)
    curve = contrast.contrast_curve(cube, angles, _gaussian_psf(FWHM_S), FWHM_S, 0.01, STARPHOT_S,
                                    **VIP_FWHM_SAMPLING)
    return cube, angles, curve


def test_noise_only_cube_gives_sigma_times_std_over_starphot(noise_only):
    """Contrast = sigma_t(n) x std(aperture sums) / (throughput x starphot), and the std is
    the white-noise prediction: per pixel s sqrt(pi/2N (1 + pi/2N - 2/N)) after median
    subtraction and median combination of N frames, times sqrt(sum w^2) for an aperture of
    exact-overlap weights w. The mean over the rings beyond 3 FWHM (~200 apertures, ~5 %
    sampling error) must match within 15 %; with 180 deg of rotation a fake companion covers
    any pixel in <~10 % of the frames, so the median ADI throughput is above 0.75 there."""
    _, _, curve = noise_only
    std = np.array([_vip_ring_aperture_sums(curve.final_frame, r, FWHM_S).std()
                    for r in curve.sep_px])
    sigma_t = contrast.student_sigma(curve.sep_px, FWHM_S, 5.0)
    np.testing.assert_allclose(curve.contrast_student,
                               sigma_t * std / (curve.throughput * STARPHOT_S), rtol=1e-6)
    np.testing.assert_allclose(curve.contrast_gaussian,
                               5.0 * std / (curve.throughput * STARPHOT_S), rtol=1e-6)

    pix = SIGMA_PIX * np.sqrt(np.pi / (2 * N_FRAMES) * (1 + np.pi / (2 * N_FRAMES) - 2 / N_FRAMES))
    w = CircularAperture([(40.3, 40.7)], FWHM_S / 2).to_mask(method="exact")[0].data
    expected_std = pix * np.sqrt(np.sum(w ** 2))
    outer = curve.sep_px >= 3 * FWHM_S
    assert np.mean(std[outer] / expected_std) == pytest.approx(1.0, abs=0.15)
    assert np.all((curve.throughput[outer] > 0.75) & (curve.throughput[outer] <= 1.0))


def test_contrast_scales_with_noise_and_inversely_with_starphot(noise_only):
    cube, angles, curve = noise_only
    twice = contrast.contrast_curve(2.0 * cube, angles, _gaussian_psf(FWHM_S), FWHM_S, 0.01,
                                    4.0 * STARPHOT_S, **VIP_FWHM_SAMPLING)
    np.testing.assert_allclose(twice.noise, 2.0 * curve.noise, rtol=1e-6)
    np.testing.assert_allclose(twice.throughput, curve.throughput, rtol=1e-6)
    np.testing.assert_allclose(twice.contrast_student, 0.5 * curve.contrast_student, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# gains


def test_pair_with_half_the_residual_has_gain_two_and_matched_rotation():
    """Median ADI is homogeneous: a predictor cube equal to half the integrator cube has exactly
    half the contrast (gain 2 everywhere, and at 3 lambda/D). The predictor's extra frames
    (more rotation) are trimmed to the integrator's rotation."""
    rng = np.random.default_rng(3)
    n, size, lod = 14, 49, 4.0
    base = rng.normal(0.0, 1.0, (n + 6, size, size))
    ang_pred = np.linspace(0.0, 90.0, n + 6)
    ang_int = ang_pred[:n].copy()  # same angles: the two reductions differ only by the factor
    settings = process.ContrastSettings(fwhm_px=1.029 * lod, pxscale_arcsec=0.01,
                                        starphot=1e4, lod_px=lod)
    pair = process.process_pair(base[:n], ang_int, 0.5 * base, ang_pred, _gaussian_psf(4.1),
                                settings)
    assert pair.frames_predictor == slice(0, n)
    assert pair.rotation_deg[0] == pytest.approx(pair.rotation_deg[1])
    # 1e-4: VIP fills its injected-flux map with 1e-6 (a constant that does not scale)
    np.testing.assert_allclose(pair.gain, 2.0, rtol=1e-4)
    assert pair.gain_3lod == pytest.approx(2.0, rel=1e-4)
    np.testing.assert_allclose(pair.integrator.sep_lod, pair.integrator.sep_px / lod)


def test_each_half_is_normalised_by_its_own_psf():
    """The same cube in both halves, the predictor's PSF three times the integrator's: its fake
    companions carry three times the flux at the same contrast and its starphot is three times
    larger, so its contrast is a third and the gain 3 (throughput is a flux ratio); without a
    predictor PSF, or with the integrator's, the gain is 1."""
    rng = np.random.default_rng(4)
    n, size, lod = 12, 49, 4.0
    cube = rng.normal(0.0, 1.0, (n, size, size))
    angles = np.linspace(0.0, 90.0, n)
    settings = process.ContrastSettings(fwhm_px=1.029 * lod, pxscale_arcsec=0.01, starphot=1e4, lod_px=lod)
    psf = _gaussian_psf(4.1)
    same = process.process_pair(cube, angles, cube, angles, psf, settings, psf_pred=psf)
    np.testing.assert_allclose(same.gain, 1.0, rtol=1e-12)
    brighter = process.process_pair(cube, angles, cube, angles, psf, settings, psf_pred=3.0 * psf)
    np.testing.assert_allclose(brighter.gain, 3.0, rtol=1e-4)
    np.testing.assert_allclose(brighter.predictor.throughput, same.predictor.throughput, rtol=1e-4)


def test_gain_at_interpolates_log_gain_and_refuses_extrapolation():
    from pipelines import uncertainty

    sep = np.array([1.0, 2.0, 4.0])
    log_gain = np.log([1.0, 2.0, 8.0])
    cov = np.diag([0.01, 0.01, 0.01])
    gain_at = lambda at: np.exp(uncertainty.at_separation(sep, log_gain, cov, at).log)
    assert gain_at(3.0) == pytest.approx(4.0)
    assert gain_at(2.0) == pytest.approx(2.0)
    assert np.isnan(gain_at(5.0))


def test_lambda_over_d_in_pixels():
    # NIRC2 L': 3.776 um / 10.95 m = 71.13 mas, at 9.971 mas/px = 7.13 px (SOURCES.md)
    assert contrast.lambda_over_d_px(3.776e-6, 10.95, 0.009971) == pytest.approx(7.13, abs=0.01)


def test_starphot_in_the_wrong_units_is_an_error(naco):
    cube, angles, psf = naco
    small = adi.crop_cube(cube[::3], CROP)
    with pytest.raises(PipelineInputError, match="starphot"):
        contrast.contrast_curve(small, angles[::3], psf, FWHM, PXSCALE, 1.0)


def test_transmission_lowers_the_throughput_by_its_value(naco, naco_curve):
    """With a vortex transmission T(r), VIP multiplies the throughput by T interpolated at r."""
    cube, angles, psf = naco
    sep = np.linspace(0.0, 60.0, 61)
    trans = np.vstack([sep, np.full_like(sep, 0.5)])
    with_t = process.process_single(cube, angles, psf, process.ContrastSettings(
        fwhm_px=FWHM, pxscale_arcsec=PXSCALE, starphot=STARPHOT, crop_radius_px=CROP, **VIP_FWHM_SAMPLING),
        transmission=trans)
    np.testing.assert_allclose(with_t.throughput, 0.5 * naco_curve.throughput, rtol=1e-9)
    np.testing.assert_allclose(with_t.contrast_student, 2.0 * naco_curve.contrast_student,
                               rtol=1e-9)



def test_ring_sums_of_a_cube_are_photutils_sums_of_each_frame():
    """The vectorised ring sums (every frame on one set of exact-overlap masks) are photutils'
    aperture_photometry of each frame, to rounding."""
    from photutils.aperture import CircularAperture, aperture_photometry

    rng = np.random.default_rng(5)
    cube = rng.normal(0.0, 1.0, (3, 41, 41))
    sep, sums = contrast.ring_apertures(cube, 4.0, 2.0)
    assert len(sums) == len(sep) > 3
    for k, rad in enumerate(sep):
        n_points = 2 * np.pi * rad / 4.0
        t = np.deg2rad(360.0 / n_points * np.arange(int(n_points)))
        xy = np.c_[20 + rad * np.cos(t), 20 + rad * np.sin(t)]
        for f in range(3):
            ref = np.asarray(aperture_photometry(cube[f], CircularAperture(xy, 2.0))["aperture_sum"])
            np.testing.assert_allclose(sums[k][f], ref, rtol=1e-12, atol=1e-12)
    one_sep, one = contrast.ring_apertures(cube[1], 4.0, 2.0)
    np.testing.assert_array_equal(one_sep, sep)
    np.testing.assert_array_equal(one[2], sums[2][1])
