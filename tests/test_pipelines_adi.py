"""ADI preparation with known answers: crop keeps the star on VIP's centre, rotation matching,
VIP's angle convention through median ADI."""
import numpy as np
import pytest
import vip_hci as vip

from pipelines import adi, contrast, process
from pipelines.errors import PipelineInputError


@pytest.mark.parametrize("size", [64, 65])
def test_crop_keeps_the_star_on_vip_centre(size):
    cube = np.zeros((3, size, size))
    cy, cx = vip.var.frame_center(cube[0])
    cube[:, cy, cx] = 1.0
    cube[:, cy, cx + 5] = 2.0  # a marker 5 px to the right (+x)
    out = adi.crop_cube(cube, 10)
    assert out.shape == (3, 21, 21)
    assert out[0, 10, 10] == 1.0 and out[0, 10, 15] == 2.0
    assert vip.var.frame_center(out[0]) == (10, 10)


def test_crop_radius_larger_than_frame_gives_largest_centred_crop():
    cube = np.zeros((2, 64, 64))
    cube[:, 32, 32] = 1.0
    out = adi.crop_cube(cube, 1000)
    assert out.shape == (2, 63, 63) and out[0, 31, 31] == 1.0


def test_total_rotation_unwraps_through_180():
    assert adi.total_rotation(np.array([170.0, 175.0, -175.0, -170.0])) == pytest.approx(20.0)


def test_match_rotation_keeps_as_many_frames_in_both_halves_over_the_same_arc():
    ang_int = np.linspace(0.0, 40.0, 20)           # 40 deg
    ang_pred = np.linspace(40.0, 100.0, 30)        # 60 deg, step 60/29 deg
    s_int, s_pred = adi.match_rotation(ang_int, ang_pred)
    assert (s_int.start, s_int.stop) == (0, 20)    # untouched
    assert s_pred == slice(0, 20)                  # as many frames, the first ones (nearest the switch)
    assert adi.total_rotation(ang_pred[s_pred]) == pytest.approx(40.0, rel=adi.ROTATION_TOLERANCE)
    # integrator rotating more: it keeps its *last* frames (those just before the switch)
    s_int, s_pred = adi.match_rotation(ang_pred - 100.0, ang_int + 50.0)
    assert s_int == slice(10, 30) and s_pred == slice(0, 20)


def test_match_rotation_never_compares_unequal_frame_counts():
    """Issue 19: the old trim kept 7 integrator frames against 10 predictor frames of the same
    rotation. A transit between the halves: the runs nearest it rotate fastest, so both are
    trimmed to runs of equal length and rotation (within 5 %)."""
    from e2e.sky import parallactic_angle_deg

    q = parallactic_angle_deg(22.0, np.linspace(-0.5, 0.3, 17))  # transit inside the predictor half
    ang_int, ang_pred = q[:7], q[7:]
    s_int, s_pred = adi.match_rotation(ang_int, ang_pred)
    n = s_int.stop - s_int.start
    assert n == s_pred.stop - s_pred.start >= 2
    r_int, r_pred = adi.total_rotation(ang_int[s_int]), adi.total_rotation(ang_pred[s_pred])
    assert abs(r_int - r_pred) <= adi.ROTATION_TOLERANCE * min(r_int, r_pred)


def test_a_pair_that_cannot_be_matched_is_refused():
    """Every run of the predictor half rotates 1.5 times as fast as the integrator's: no two runs
    of the same length rotate alike."""
    with pytest.raises(PipelineInputError, match="cannot be matched"):
        adi.match_rotation(np.linspace(0.0, 20.0, 7), np.linspace(20.0, 50.0, 7))


def test_median_adi_puts_a_companion_back_at_its_position_angle():
    """FORMATS.md convention: a companion injected at theta (ccw from +x) by VIP sits at
    theta - angles[i] in frame i, and median ADI (derotation) puts it back at theta."""
    n, size, fwhm, r, theta = 16, 41, 4.0, 12.0, 30.0
    angles = np.linspace(0.0, 80.0, n)
    yy, xx = np.mgrid[-7:8, -7:8]
    psf = np.exp(-(xx ** 2 + yy ** 2) / (2 * (fwhm / 2.3548) ** 2))
    cube = vip.fm.cube_inject_companions(np.zeros((n, size, size)), psf, angles, 100.0,
                                         rad_dists=[r], theta=theta, imlib="vip-fft")
    frame = adi.median_adi(cube, angles)
    y, x = np.unravel_index(np.nanargmax(frame), frame.shape)
    ex, ey = contrast.companion_xy(size, r, theta)
    assert np.hypot(x - ex, y - ey) <= 1.0
    # the first raw frame (angle 0) has it at theta, the last one at theta - 80 deg
    y, x = np.unravel_index(np.argmax(cube[-1]), cube[-1].shape)
    ex, ey = contrast.companion_xy(size, r, theta - 80.0)
    assert np.hypot(x - ex, y - ey) <= 1.0


def test_cube_and_angles_of_different_lengths_are_rejected():
    with pytest.raises(PipelineInputError, match="10 frames but its angle list has 9"):
        adi.check_cube_angles(np.zeros((10, 8, 8)), np.zeros(9))


def test_unsupported_rotation_library_is_rejected():
    with pytest.raises(PipelineInputError, match="skimage"):
        adi.median_adi(np.zeros((3, 9, 9)), np.zeros(3), imlib="skimage")


@pytest.mark.parametrize("fwhm, lod", [(4.8, 4.66), (7.34, 7.134), (4.116, 4.0)])
def test_crop_for_ten_lambda_over_d_gives_curves_that_reach_ten_lambda_over_d(fwhm, lod):
    s = process.ContrastSettings(fwhm_px=fwhm, pxscale_arcsec=0.01, starphot=1.0, lod_px=lod)
    size = 2 * s.crop_radius() + 1
    last_sep_px = fwhm * contrast.n_separations(size, fwhm)
    assert last_sep_px >= 10 * lod
    assert last_sep_px - fwhm < 10 * lod  # and not much more: the crop is the smallest


def test_fast_rotation_is_vip_s_rotation():
    """pipelines.rotation.rotate_fft against vip_hci's rotate_fft (odd and even frames, angles in
    every quadrant and beyond 360), and a median ADI with it against VIP's own: 1e-12 of the peak."""
    import vip_hci as vip
    from vip_hci.preproc import derotation

    from pipelines import rotation

    rng = np.random.default_rng(8)
    for n in (31, 32, 61):
        frame = rng.standard_normal((n, n))
        for angle in (-30.0, 0.0, 10.0, 44.9, 45.1, 100.0, 200.0, 359.0, 400.0):
            ref = derotation.rotate_fft(frame, angle)
            np.testing.assert_allclose(rotation.rotate_fft(frame, angle), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    cube = rng.standard_normal((6, 33, 33))
    angles = np.linspace(0.0, 40.0, 6)
    ref = vip.psfsub.median_sub(cube=cube, angle_list=angles, verbose=False)
    ours = adi.median_adi(cube, angles)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert derotation.rotate_fft is not rotation.rotate_fft  # VIP's own is back after the block
    assert derotation.frame_rotate is not rotation.frame_rotate


def test_fast_frame_rotation_is_vip_s_frame_rotation():
    """pipelines.rotation.frame_rotate (VIP's padding and crop, the last shear on the kept rows
    only) against vip_hci's frame_rotate: odd and even frames, angles in every quadrant, a NaN
    mask kept where it was; 1e-12 of the peak. With another imlib it is VIP's function."""
    from vip_hci.preproc import derotation

    from pipelines import rotation

    rng = np.random.default_rng(9)
    for n in (31, 32, 61, 64):
        frame = rng.standard_normal((n, n))
        frame[n // 2 - 1:n // 2 + 2, n // 2 - 1:n // 2 + 2] = np.nan
        for angle in (-30.0, 0.0, 10.0, 44.9, 45.1, 100.0, 200.0, -170.0):
            ref = derotation.frame_rotate(frame, angle)
            ours = rotation.frame_rotate(frame, angle)
            assert ours.shape == ref.shape
            np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
            ok = ~np.isnan(ref)
            np.testing.assert_allclose(ours[ok], ref[ok], rtol=0, atol=1e-12 * np.nanmax(np.abs(ref)))
    with rotation.fast_vip_rotation():
        ours = derotation.frame_rotate(frame, 10.0, imlib="skimage", interpolation="bicubic")
    np.testing.assert_array_equal(ours, derotation.frame_rotate(frame, 10.0, imlib="skimage", interpolation="bicubic"))


def _brute_force_match(a_int, a_pred):
    """match_rotation as first written (every pair of runs of every length compared: O(N^3)),
    the reference of the sorted search."""
    from pipelines.adi import ROTATION_TOLERANCE, continuous_deg

    def rotations(a, n):
        w = np.lib.stride_tricks.sliding_window_view(continuous_deg(a), n)
        return w.max(axis=1) - w.min(axis=1)

    for n in range(min(a_int.size, a_pred.size), 1, -1):
        r_int, r_pred = rotations(a_int, n), rotations(a_pred, n)
        diff = np.abs(r_int[:, None] - r_pred[None, :])
        allowed = ROTATION_TOLERANCE * np.minimum(r_int[:, None], r_pred[None, :]) + 1e-9
        if not np.any(diff <= allowed):
            continue
        distance = (r_int.size - 1 - np.arange(r_int.size))[:, None] + np.arange(r_pred.size)[None, :]
        order = np.lexsort((distance.ravel(), np.round(diff, 6).ravel()))
        best = next(k for k in order if diff.ravel()[k] <= allowed.ravel()[k])
        i, j = divmod(int(best), r_pred.size)
        return slice(i, i + n), slice(j, j + n)
    return None


def test_rotation_matching_is_the_brute_force_search():
    """The sorted search (range-extremum tables, a binary search per run length, the best pair in
    bounded blocks) picks the same runs as comparing every pair of runs, on 300 random plans
    (uneven steps, disjoint arcs, one half rotating 1.5x faster, ties); both refuse the same."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        n1, n2 = rng.integers(2, 30, 2)
        kind = rng.integers(0, 4)
        if kind == 0:
            a, b = np.cumsum(rng.uniform(0.5, 3, n1)), np.cumsum(rng.uniform(0.5, 3, n2))
        elif kind == 1:
            a, b = np.linspace(0, 40, n1), np.linspace(40, 80, n2)
        elif kind == 2:
            a, b = np.linspace(0, 40, n1), np.linspace(0, 60, n2)
        else:
            a, b = np.cumsum(rng.choice([1.0, 2.0], n1)), np.cumsum(rng.choice([1.0, 2.0], n2))
        ref = _brute_force_match(a, b)
        if ref is None:
            with pytest.raises(PipelineInputError):
                adi.match_rotation(a, b)
        else:
            assert adi.match_rotation(a, b) == ref


def test_one_unwrapping_adds_whole_turns_only():
    """continuous_deg, the one unwrapping of parallactic angles: through a transit's +-180 deg it
    agrees with numpy's unwrap, it moves each angle by whole turns only (an angle that needs none
    is returned to the bit), and it continues a sequence from the last angle of its first part."""
    from pipelines.adi import continuous_deg

    rng = np.random.default_rng(3)
    true = np.cumsum(rng.uniform(-40.0, 40.0, 200)) + 0.1 * rng.standard_normal(200)
    wrapped = (true + 180.0) % 360.0 - 180.0
    out = continuous_deg(wrapped)
    np.testing.assert_allclose(out, np.unwrap(wrapped, period=360.0), atol=1e-9)
    np.testing.assert_allclose(out - out[0], true - true[0], atol=1e-9)
    turns = (out - wrapped) / 360.0
    np.testing.assert_array_equal(turns, np.round(turns))
    smooth = np.linspace(-170.0, 170.0, 50) + 1e-13
    assert np.array_equal(continuous_deg(smooth), smooth)  # to the bit
    np.testing.assert_array_equal(np.concatenate([continuous_deg(wrapped[:80]), continuous_deg(wrapped[80:], out[79])]), out)
