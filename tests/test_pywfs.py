"""Our fast PyWFS against HCIPy's ModulatedPyramidWavefrontSensorOptics (the reference)."""
import numpy as np
import pytest
import hcipy

from e2e._kernels import add_power_runs, add_power_runs_numpy, apply_mask, cubic_shift_add, multiply_rows
from e2e.atmosphere import cubic_weights
from e2e.config import WFSConfig
from e2e.pywfs import H_BAND_PHOTONS_PER_S_M2, FastModulatedPyramid, PyramidWFS, fft_size
from e2e.telescope import keck_aperture

D = 10.95
WL = 1.63e-6


def hcipy_reference(grid, separation_m, output_grid, steps=12, q=None):
    pwfs = hcipy.PyramidWavefrontSensorOptics(grid, output_grid, separation=separation_m, pupil_diameter=D,
                                              wavelength_0=WL, q=q)
    return hcipy.ModulatedPyramidWavefrontSensorOptics(pwfs, 5 * WL / D, steps, fast_modulation_method=True), pwfs


def random_phase(grid, rng, n_modes=60, rms_rad=1.0):
    zern = hcipy.make_zernike_basis(n_modes, D, grid, starting_mode=2)
    coeffs = rng.standard_normal(n_modes) / np.arange(1, n_modes + 1) ** 0.5
    phase = zern.transformation_matrix @ coeffs
    return phase * rms_rad / np.std(phase)


@pytest.fixture(scope="module")
def setup32():
    n, sep_px = 32, 36
    grid = hcipy.make_pupil_grid(n, D)
    aperture = keck_aperture(grid)
    out_grid = hcipy.make_pupil_grid(2 * sep_px, 2 * sep_px * D / n)
    reference, pwfs = hcipy_reference(grid, sep_px * D / n, out_grid)
    return grid, aperture, out_grid, reference, pwfs, sep_px


def test_same_sampling_as_hcipy_is_the_same_computation(setup32, rng):
    """With HCIPy's own focal sampling (q = 3 here) our FFT kernel reproduces its images to 3e-6
    of the peak (measured 6e-7: complex64 rounding)."""
    grid, aperture, out_grid, reference, pwfs, sep_px = setup32
    q = int(pwfs.focal_grid.shape[0]) // 32
    ours = FastModulatedPyramid(grid, WL, sep_px * D / 32, 5 * WL / D, 12, fft_pixels=q * 32,
                                output_pixels=2 * sep_px)
    for rms in (0.0, 0.5, 2.0):
        wf = hcipy.Wavefront(aperture * np.exp(1j * random_phase(grid, rng, rms_rad=rms)), WL)
        ref = sum(o.power for o in reference.forward(wf)) / 12
        mine = ours.forward(wf)
        assert np.abs(mine - ref).max() < 3e-6 * ref.max()


def _bin(image, b):
    m = image.shape[0] // b
    return image.reshape(m, b, m, b).sum(axis=(1, 3))


def make_setup80(steps=12):
    n, sep_px = 80, 88
    grid = hcipy.make_pupil_grid(n, D)
    aperture = keck_aperture(grid)
    out_grid = hcipy.make_pupil_grid(2 * sep_px, 2 * sep_px * D / n)
    reference, _ = hcipy_reference(grid, sep_px * D / n, out_grid, steps=steps)
    ours = FastModulatedPyramid(grid, WL, sep_px * D / n, 5 * WL / D, steps, fft_pixels=fft_size(3.0 * n, 2 * sep_px),
                                output_pixels=2 * sep_px)
    return grid, aperture, reference, ours


@pytest.fixture(scope="module")
def setup80():
    return make_setup80()


@pytest.mark.parametrize("steps", [12, 32])
def test_default_sampling_detector_images_equal_hcipy(steps, rng):
    """The default focal sampling (3) against HCIPy on the reference 80-px Keck pupil, at HCIPy's
    12 and our 32 modulation points: detector images (binned 2 x 2 onto the 40-px PyWFS) agree
    to 3e-6 of the peak (measured 2.5e-7 and 3.2e-7)."""
    grid, aperture, reference, ours = make_setup80(steps)
    for rms in (0.0, 0.5, 1.5):
        wf = hcipy.Wavefront(aperture * np.exp(1j * random_phase(grid, rng, rms_rad=rms)), WL)
        ref = _bin(np.asarray(sum(o.power for o in reference.forward(wf)) / steps).reshape(176, 176), 2)
        mine = _bin(np.asarray(ours.forward(wf)).reshape(176, 176), 2)
        assert np.abs(mine - ref).max() < 3e-6 * ref.max()


def test_interaction_matrix_columns_correlate_with_hcipy(setup80):
    grid, aperture, reference, ours = setup80
    zern = hcipy.make_zernike_basis(200, D, grid, starting_mode=2).transformation_matrix
    amp = 0.05  # rad, push-pull
    for j in (0, 1, 3, 10, 40, 99, 150, 199):
        cols = []
        for optics in ("hcipy", "ours"):
            images = []
            for sign in (1, -1):
                wf = hcipy.Wavefront(aperture * np.exp(1j * sign * amp * zern[:, j]), WL)
                if optics == "hcipy":
                    img = np.asarray(sum(o.power for o in reference.forward(wf)) / 12)
                else:
                    img = np.asarray(ours.forward(wf))
                images.append(_bin(img.reshape(176, 176), 2))
            cols.append(((images[0] - images[1]) / (images[0] + images[1]).sum()).ravel())
        assert np.corrcoef(cols[0], cols[1])[0, 1] > 0.99


def test_numba_kernels_equal_their_numpy_expressions(rng):
    cplx = lambda *shape: (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
    x = cplx(20, 24)
    starts, length = np.array([1, 9, 16]), 6
    xt = cplx(18, 20)
    f, out = cplx(20), np.empty((18, 20), np.complex64)
    multiply_rows(xt, f, out)
    np.testing.assert_allclose(out, xt * f[None, :], rtol=1e-6)
    mask, masked = (rng.random((20, 24)) > 0.5).astype(np.float32), x.copy()
    apply_mask(masked, mask)
    np.testing.assert_array_equal(masked, x * mask)
    y = cplx(12, 30)
    for binning in (1, 2, 3):
        acc = np.zeros((12 // binning, 18 // binning), np.float32)
        add_power_runs(y.view(np.float32), starts, length, binning, acc)
        add_power_runs(y.view(np.float32), starts, length, binning, acc)  # it accumulates
        np.testing.assert_allclose(acc, 2 * add_power_runs_numpy(y, starts, length, binning), rtol=1e-5)
    screen = rng.standard_normal((40, 50))
    wy, wx = cubic_weights(0.3), cubic_weights(0.8)
    for col0 in (-3, 5, 32, 33):  # wrapping in x, inside, the last start without wrapping, wrapping
        acc = np.zeros((16, 16))
        cubic_shift_add(screen, 37, col0, wy, wx, 2.0, acc)
        rows_i = (np.arange(37 - 1, 37 + 16 + 2)) % 40
        cols_i = (np.arange(col0 - 1, col0 + 16 + 2)) % 50
        block = screen[np.ix_(rows_i, cols_i)]
        ax = sum(wx[t] * block[:, t:t + 16] for t in range(4))
        ref = sum(wy[t] * ax[t:t + 16] for t in range(4))
        np.testing.assert_allclose(acc, 2.0 * ref, rtol=1e-12, atol=1e-12)


def test_32_modulation_points_converge_to_a_continuous_modulation(setup80):
    """The config comment's claim: 12 points misjudge the tip/tilt sensitivity (HCIPy's default
    too), 32 points (1 lambda/D apart) match a 96-point circle."""
    grid, aperture, _, _ = setup80
    zern = hcipy.make_zernike_basis(60, D, grid, starting_mode=2).transformation_matrix

    def columns(steps):
        optics = FastModulatedPyramid(grid, WL, 88 * D / 80, 5 * WL / D, steps, output_pixels=176)
        out = []
        for j in (0, 1, 3, 10, 59):
            ip = optics.intensity((aperture * np.exp(0.05j * zern[:, j])).shaped.astype(np.complex64))
            im = optics.intensity((aperture * np.exp(-0.05j * zern[:, j])).shaped.astype(np.complex64))
            out.append(_bin(ip - im, 2).ravel())
        return out

    ref, c12, c32 = columns(96), columns(12), columns(32)
    gain = lambda a, b: np.linalg.norm(a) / np.linalg.norm(b)
    for a, b in zip(c32, ref):
        assert np.corrcoef(a, b)[0, 1] > 0.99 and gain(a, b) == pytest.approx(1.0, abs=0.03)
    assert gain(c12[0], ref[0]) > 1.8  # tip sensed ~2.3x too strongly with 12 points


def test_fftw_and_scipy_paths_agree(rng):
    grid = hcipy.make_pupil_grid(32, D)
    aperture = keck_aperture(grid)
    e = (aperture * np.exp(1j * random_phase(grid, rng))).shaped.astype(np.complex64)
    a = FastModulatedPyramid(grid, WL, 36 * D / 32, 5 * WL / D, 12, output_pixels=72)
    b = FastModulatedPyramid(grid, WL, 36 * D / 32, 5 * WL / D, 12, output_pixels=72)
    for plan in b.plans:
        plan.fftw = False  # the scipy.fft path
    ia, ib = a.intensity(e), b.intensity(e)
    assert np.abs(ia - ib).max() < 1e-5 * ia.max()


def test_power_is_conserved_and_photon_budget_matches_the_magnitude():
    grid = hcipy.make_pupil_grid(32, D)
    aperture = np.asarray(keck_aperture(grid))
    # the optics conserve the power that passes the spatial filter (all output rows and columns)
    optics = FastModulatedPyramid(grid, WL, 36 * D / 32, 5 * WL / D, 12)
    e = np.sqrt(aperture).reshape(32, 32).astype(np.complex64)
    total = optics.intensity(e).sum()
    assert 0.97 * aperture.sum() < total <= 1.0001 * aperture.sum()
    # the PyWFS counts only the pupil images: a few % of the light falls between them
    cfg = WFSConfig(pixels_across_pupil=16, guide_star_mag_h=6.0, throughput=0.25, frame_rate_hz=1000.0)
    wfs = PyramidWFS(cfg, grid, aperture)
    image = wfs.detector_image(np.zeros((32, 32)))
    area = aperture.sum() * (D / 32) ** 2
    expected = H_BAND_PHOTONS_PER_S_M2 * 10 ** (-0.4 * 6.0) * area * 0.25 / 1000.0
    assert image.sum() == pytest.approx(expected, rel=0.05)
    assert image.sum() <= expected


def test_noise_has_poisson_statistics(rng):
    grid = hcipy.make_pupil_grid(32, D)
    wfs = PyramidWFS(WFSConfig(pixels_across_pupil=16, read_noise_e=0.0), grid, np.asarray(keck_aperture(grid)))
    image = wfs.detector_image(np.zeros((32, 32)))
    draws = np.array([wfs.add_noise(image, rng) for _ in range(300)])  # counts in, counts out
    lit = image > 20
    np.testing.assert_allclose(draws.var(axis=0)[lit] / image[lit], 1.0, atol=0.45)  # 5.5 sigma
    assert abs(draws.var(axis=0)[lit].mean() / image[lit].mean() - 1) < 0.05


def test_slopes_respond_linearly_and_separate_the_axes():
    grid = hcipy.make_pupil_grid(32, D)
    wfs = PyramidWFS(WFSConfig(pixels_across_pupil=16), grid, np.asarray(keck_aperture(grid)))
    x = np.asarray(grid.x).reshape(32, 32)
    tilt_x = x / D * 20e-9  # 20 nm of tilt across the pupil
    s0 = wfs.measure(np.zeros((32, 32)))
    nv = wfs.num_valid
    dx = wfs.measure(tilt_x) - s0
    dx2 = wfs.measure(2 * tilt_x) - s0
    dy = wfs.measure(tilt_x.T) - s0
    assert np.linalg.norm(dx2 - 2 * dx) < 0.02 * np.linalg.norm(2 * dx)  # linear
    assert abs(dx[:nv].mean()) > 20 * abs(dx[nv:].mean())  # an x tilt moves the x slopes
    assert abs(dy[nv:].mean()) > 20 * abs(dy[:nv].mean())  # a y tilt moves the y slopes
    assert np.sign(dx[:nv].mean()) == np.sign(dy[nv:].mean())


def test_default_sampling_is_close_to_a_converged_computation(setup80, rng):
    """q = 3 against q = 8.8 (the continuous limit): images within 3 % of the peak, interaction
    columns correlated above 0.995 (the config comment's claim; HCIPy at q = 3 is the same)."""
    grid, aperture, _, ours = setup80
    fine = FastModulatedPyramid(grid, WL, 88 * D / 80, 5 * WL / D, 12, fft_pixels=704, output_pixels=176)
    phase = random_phase(grid, rng, rms_rad=0.5)
    e = (aperture * np.exp(1j * phase)).shaped.astype(np.complex64)
    a, b = _bin(ours.intensity(e), 2), _bin(fine.intensity(e), 2)
    assert np.abs(a - b).max() < 0.03 * b.max()
    zern = hcipy.make_zernike_basis(120, D, grid, starting_mode=2).transformation_matrix
    for j in (0, 5, 60, 119):
        cols = []
        for optics in (ours, fine):
            ip = _bin(optics.intensity((aperture * np.exp(0.05j * zern[:, j])).shaped.astype(np.complex64)), 2)
            im = _bin(optics.intensity((aperture * np.exp(-0.05j * zern[:, j])).shaped.astype(np.complex64)), 2)
            cols.append((ip - im).ravel())
        assert np.corrcoef(*cols)[0, 1] > 0.995


def test_detector_image_is_the_binned_intensity(rng):
    grid = hcipy.make_pupil_grid(32, D)
    aperture = np.asarray(keck_aperture(grid))
    wfs = PyramidWFS(WFSConfig(pixels_across_pupil=16), grid, aperture)
    opd = (random_phase(grid, rng, rms_rad=0.5) * WL / (2 * np.pi)).reshape(32, 32)
    field = (wfs.field_amplitude * np.exp(2j * np.pi / WL * opd)).astype(np.complex64)
    full = wfs.optics.intensity(field)
    keep = wfs.optics.keep
    expected = _bin(full[np.ix_(keep, keep)], 2)
    np.testing.assert_allclose(wfs.detector_image(opd), expected, rtol=1e-4, atol=1e-6 * expected.max())


def test_a_frame_without_light_gives_finite_slopes(rng):
    """A guide star so faint that a frame's total is read noise about 0 (issue 20): the global
    normalisation divides by a tenth of the expected flux at least, so the slopes stay of the
    order of the noise over that flux instead of 1e30 (before: max(total, 1e-30))."""
    grid = hcipy.make_pupil_grid(32, D)
    wfs = PyramidWFS(WFSConfig(pixels_across_pupil=16, guide_star_mag_h=20.0, read_noise_e=0.5), grid,
                     np.asarray(keck_aperture(grid)))
    dark = rng.normal(0.0, 0.5, (4, wfs.num_valid))
    dark -= dark.sum(axis=0).mean() / 4  # a total of exactly 0
    slopes = wfs._slopes(dark)
    assert np.all(np.isfinite(slopes))
    assert np.abs(slopes).max() < 10 * 0.5 * 4 / (0.1 * wfs.mean_flux)
