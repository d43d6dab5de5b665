"""Calibration as on the Keck RTC: the KL basis (orthonormal on the pupil, ordered by spatial
frequency, every controlled mode at its loop gain), the Zernike basis of earlier versions,
reconstruction, Fourier modal gains, mode filter, cache; and the reference system's Strehl on a
bright star."""
from pathlib import Path

import numpy as np
import pytest

from conftest import tiny_dict
from e2e.calibration import cache_dir, fourier_gain_operator
from e2e.config import config_from_dict
from e2e.dm import controlled_actuators
from e2e.simulation import simulate
from e2e.system import build_system


@pytest.fixture(scope="module")
def tiny_system():
    return build_system(config_from_dict(tiny_dict()))


# the tiny system with as many modes asked as it has actuators (69): 68 KL modes exist; 69
# Zernikes on 69 actuators make the IM ill-conditioned as 350 do on the reference system
FULL = dict(calibration={"calibrated_modes": 69}, controller={"num_modes": 60})


@pytest.fixture(scope="module")
def full_kl():
    return build_system(config_from_dict(tiny_dict(**FULL)))


def _weighted(system):
    """The DM OPD of every mode (n_pix, n_modes), nm per nm, and the pupil weights (sum 1)."""
    cal, dm = system.calibration, system.dm
    shapes = dm.influence.astype(float) @ cal.m2c * dm.volts_to_opd_m * 1e9
    return shapes, system.aperture / system.aperture.sum()


@pytest.mark.parametrize("ho_gain", [0.0, 0.4])
@pytest.mark.parametrize("cutoff_lod", [3.0, 5.0])
def test_kl_basis_controls_every_controlled_mode_at_its_gain(full_kl, ho_gain, cutoff_lod):
    """Every eigenvalue of the controlled block of pinv(IM) IM (the first 60 modes of nonzero gain)
    is within [0.95, 1.05] (measured 1 to 1e-14: the KL IM's condition number is 5, nothing is
    truncated). The Zernike basis on the same system does not: 69 Zernikes on 69 actuators,
    condition number 1e4, rcond 0.05 leaves directions at 0.04 of their gain at CoF 5."""
    ctrl = full_kl.config.controller.model_copy(update=dict(ho_gain=ho_gain, cutoff_lod=cutoff_lod))
    gains = full_kl.calibration.controlled_mode_gains(ctrl)
    assert gains.size == (60 if ho_gain else np.sum(full_kl.calibration.mode_frequency_lod[:60] <= cutoff_lod))
    assert gains.min() >= 0.95 and gains.max() <= 1.05, (gains.min(), gains.max())
    if cutoff_lod == 5.0 and ho_gain == 0.0:
        zernike = build_system(config_from_dict(tiny_dict(**{**FULL, "calibration": {"calibrated_modes": 69,
                                                                                      "basis": "zernike"}})))
        assert zernike.calibration.controlled_mode_gains(ctrl).min() < 0.5


def test_kl_modes_exist_up_to_actuators_minus_piston(full_kl):
    """69 modes asked of 69 actuators: the 68 that exist (piston removed) are calibrated, and the
    controller's 60 are the first of them; the summary's numbers say so."""
    from e2e.stability import integrator_stability

    cal = full_kl.calibration
    assert full_kl.dm.num_actuators == 69 and cal.num_modes == 68 and cal.im.shape[1] == 68
    stats = integrator_stability(cal, full_kl.config.controller, 1.7)
    assert stats["calibrated_modes"] == 68 and stats["calibration_basis"] == "kl"
    many = full_kl.config.controller.model_copy(update=dict(num_modes=69, ho_gain=0.4))
    assert cal.controlled_modes(many).size == 68
    cm, full = cal.command_matrix(many, modal_gains=False), cal.cm_full
    assert np.abs(cm - full).max() <= 1e-6 * np.abs(full).max()


def test_kl_modes_are_orthonormal_on_the_pupil_without_piston(full_kl):
    """Unit RMS and uncorrelated over the Keck pupil (aperture weights: segments, gaps, spiders),
    zero mean; the DM makes each of them (the OPD is the DM's)."""
    shapes, w = _weighted(full_kl)
    gram = shapes.T @ (w[:, None] * shapes)
    np.testing.assert_allclose(gram, np.eye(68), atol=1e-5)  # float32 influence functions
    assert np.abs(w @ shapes).max() < 1e-5


def test_kl_modes_are_ordered_by_spatial_frequency(full_kl):
    """Tip and tilt first, then the KL modes by decreasing turbulence variance (exactly, by
    construction) = increasing spatial frequency: the median of each mode's power spectrum never
    falls more than 0.75 lambda/D below that of an earlier mode (measured 0.55) and its means over
    blocks of 8 modes increase."""
    cal = full_kl.calibration
    var = cal.mode_variance
    assert np.all(np.diff(var[2:]) <= 1e-12) and var[:2].min() >= var[2]
    f = cal.mode_frequency_lod
    assert f[0] == pytest.approx(f[1], abs=0.05) and f[0] < 1.2  # tip, tilt: about 1 lambda/D
    assert np.max(np.maximum.accumulate(f) - f) < 0.75
    blocks = f[:64].reshape(8, 8).mean(axis=1)
    assert np.all(np.diff(blocks) > 0)


def test_zernike_basis_reproduces_the_old_interaction_matrix():
    """calibration.basis = "zernike" is the calibration of earlier versions: the tiny system's IM,
    M2C and mode frequencies equal those of the code before the KL basis (numbers of commit
    b0183f5, to 1e-6)."""
    cal = build_system(config_from_dict(tiny_dict(calibration={"basis": "zernike"}))).calibration
    im = cal.im
    sv = np.linalg.svd(im, compute_uv=False)
    np.testing.assert_allclose([np.linalg.norm(im), sv[0], sv[-1]],
                               [0.12816365561324217, 0.03405282847723395, 0.009271754986332443], rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(im, axis=0)[[0, 1, 10, 39]],
                               [0.0115964203, 0.0112819574, 0.0203750897, 0.0276118256], rtol=1e-6)
    np.testing.assert_allclose(im[[0, 100, 300]][:, [0, 5, 20]],
                               [[-3.5897315684e-05, 2.9266811907e-07, -2.3169908673e-05],
                                [-7.4257154483e-04, -1.9103572413e-04, 1.4158661943e-03],
                                [-4.0548852667e-06, 1.6603014956e-04, -5.0451006973e-04]], rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cal.m2c, axis=0)[[0, 1, 10, 39]],
                               [0.0111207378, 0.0111207378, 0.0151177083, 0.0178174226], rtol=1e-6)
    np.testing.assert_allclose(cal.mode_frequency_lod[[0, 1, 10, 39]], [1.0, 1.0, 2.2638462845, 4.6703854231],
                               rtol=1e-6)
    assert cal.basis == "zernike" and cal.mode_variance is None


def test_keck_layout_has_349_actuators():
    assert len(controlled_actuators(21)) == 349


def test_full_command_matrix_reconstructs_dm_commands(tiny_system, rng):
    s = tiny_system
    n = s.n
    c = s.calibration.m2c[:, :30] @ rng.standard_normal(30) * 0.5  # 0.5 nm per mode
    slopes = s.wfs.measure(s.dm.opd_m(c).reshape(n, n)) - s.calibration.s_ref
    rec = s.cm_full @ slopes
    assert np.corrcoef(c, rec)[0, 1] > 0.99
    assert (rec @ c) / (c @ c) == pytest.approx(1.0, abs=0.05)


def test_fourier_gains_split_at_the_cutoff():
    ij = controlled_actuators(21)
    pitch, diameter = 0.56, 10.95
    op = fourier_gain_operator(ij, 21, pitch, diameter, cutoff_lod=5.0, lo_gain=1.0, ho_gain=0.2)
    x = ij[:, 1] * pitch
    for f_lod, expected in ((2.0, 1.0), (8.0, 0.2)):
        pattern = np.cos(2 * np.pi * f_lod / diameter * x)
        out = op @ pattern
        inner = np.hypot(ij[:, 0] - 10, ij[:, 1] - 10) < 7  # away from the edge of the actuator disk
        gain = (out[inner] @ pattern[inner]) / (pattern[inner] @ pattern[inner])
        assert gain == pytest.approx(expected, abs=0.1)


def test_controller_cm_uses_modes_and_gains(tiny_system, rng):
    s = tiny_system
    n = s.n
    cfg = s.config
    c_low = s.calibration.m2c[:, 1] * 0.5  # tilt, below the cut-off
    slopes = s.wfs.measure(s.dm.opd_m(c_low).reshape(n, n)) - s.calibration.s_ref
    r = s.cm @ slopes
    assert (r @ c_low) / (c_low @ c_low) == pytest.approx(cfg.controller.lo_gain, abs=0.05)
    c_out = s.calibration.m2c[:, 35] * 0.5  # beyond num_modes = 30: not controlled
    slopes = s.wfs.measure(s.dm.opd_m(c_out).reshape(n, n)) - s.calibration.s_ref
    assert abs((s.cm @ slopes) @ c_out) / (c_out @ c_out) < 0.05


def test_calibration_is_cached_by_config(tiny_system):
    key = tiny_system.calibration.key
    assert (cache_dir() / f"calibration-{key}.npz").exists()
    again = build_system(config_from_dict(tiny_dict()))
    assert again.calibration.key == key
    np.testing.assert_array_equal(again.calibration.im, tiny_system.calibration.im)
    other = build_system(config_from_dict(tiny_dict(calibration={"poke_nm": 5.0})))
    assert other.calibration.key != key
    zernike = build_system(config_from_dict(tiny_dict(calibration={"basis": "zernike"})))
    assert zernike.calibration.key != key and zernike.calibration.basis == "zernike"
    again = build_system(config_from_dict(tiny_dict(calibration={"basis": "zernike"})))  # from the cache
    assert again.calibration.basis == "zernike" and again.calibration.mode_variance is None
    np.testing.assert_array_equal(tiny_system.calibration.mode_variance,
                                  build_system(config_from_dict(tiny_dict())).calibration.mode_variance)
    # the guide star's brightness does not change a noise-free calibration
    bright = build_system(config_from_dict(tiny_dict(wfs={"guide_star_mag_h": 3.0})))
    assert bright.calibration.key == key


def test_calibration_key_follows_the_code(monkeypatch):
    """A cached calibration made by other code (even one that only moves the rounding) is not reused."""
    import e2e.calibration as calibration

    key = calibration.calibration_key({"a": 1})
    assert calibration.calibration_key({"a": 1}) == key
    monkeypatch.setattr(calibration, "_code_fingerprint", lambda: "edited pywfs.py")
    assert calibration.calibration_key({"a": 1}) != key
    assert set(calibration.CALIBRATION_CODE) >= {"pywfs.py", "_kernels.py", "dm.py"}


def test_bright_star_on_the_reference_system_reaches_the_papers_strehl():
    """Paper (Bond et al. 2020): Strehl above 65 % in H for H = 5 with the Keck PyWFS; measured
    0.80 here (32 modulation points, rcond 0.05): the bound is 0.75, a regression margin."""
    cfg = config_from_dict({"wfs": {"guide_star_mag_h": 5.0}, "loop": {"seconds": 0.3}})
    summary = simulate(cfg).summary
    assert summary["strehl_h_median"] > 0.75
    assert summary["cl_full_nm_median"] >= summary["cl_filt_nm_median"]


def test_segment_pistons_have_the_requested_rms(rng):
    from e2e.telescope import keck_segments, make_pupil_grid, segment_piston_opd

    grid = make_pupil_grid(64)
    opd = np.asarray(segment_piston_opd(grid, 100.0, rng))
    segments = keck_segments(grid)
    assert len(segments) == 36
    pistons = np.array([np.median(opd[s > 0.99]) for s in segments])
    assert np.std(pistons) == pytest.approx(100e-9, rel=1e-6) and abs(pistons.mean()) < 1e-15
    assert np.ptp(opd[segments[0] > 0.99]) < 1e-15  # flat on each segment
    assert not np.any(segment_piston_opd(grid, 0.0, rng))


def test_dm_commands_clip_at_the_stroke(tiny_system):
    dm = tiny_system.dm
    volts = np.zeros(dm.num_actuators)
    volts[:3] = [2 * dm.max_volts, -3 * dm.max_volts, 0.5 * dm.max_volts]
    clipped, saturated = dm.clip(volts)
    assert saturated == 2
    np.testing.assert_allclose(clipped[:3], [dm.max_volts, -dm.max_volts, 0.5 * dm.max_volts])
    assert dm.max_volts * dm.cfg.volts_to_opd_um == pytest.approx(dm.cfg.stroke_um)
    # OPD = 0.6 um per volt at an actuator's peak (influence normalised to 1)
    one = np.zeros(dm.num_actuators)
    one[dm.num_actuators // 2] = 1.0
    assert dm.opd_m(one).max() == pytest.approx(dm.cfg.volts_to_opd_um * 1e-6, rel=1e-3)


def test_the_calibration_and_the_system_cannot_be_changed_in_place_and_a_reference_makes_a_new_system(tiny_system):
    """State passed, not patched: the calibration's fields and arrays are read only, and a system
    with a reference wavefront is a new system whose S_ref is the PyWFS's slopes of it, the
    original keeping the flat one."""
    import dataclasses

    s = tiny_system
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.calibration.s_ref = np.zeros_like(s.calibration.s_ref)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.s_ref = np.zeros_like(s.s_ref)
    with pytest.raises(ValueError):
        s.calibration.reconstructor[0, 0] = 1.0
    assert np.array_equal(s.s_ref, s.calibration.s_ref)
    n = s.n
    reference = s.dm.opd_m(s.calibration.m2c[:, 3] * 20.0)  # 20 nm of one mode
    shifted = s.with_reference(reference)
    assert shifted is not s and shifted.calibration is s.calibration
    assert np.array_equal(shifted.s_ref, s.wfs.measure(reference.reshape(n, n)))
    assert np.array_equal(s.s_ref, s.calibration.s_ref)  # the original keeps its flat reference
    assert np.abs(shifted.s_ref - s.s_ref).max() > 1e-3 * np.abs(s.calibration.im[:, 3]).max()


def test_the_calibration_and_a_run_do_not_depend_on_the_blas_threads(tmp_path):
    """The same config gives the same calibration and the same telemetry, bit for bit, under 1
    and 3 BLAS threads (each in its own process, no cache): the simulation runs BLAS on one
    thread throughout (before, the tiny system's KL modes came out with other signs under 2)."""
    import os
    import subprocess
    import sys

    code = ("import sys, numpy as np; sys.path.insert(0, 'tests'); from conftest import tiny_dict;"
            "from e2e.config import config_from_dict; from e2e.simulation import simulate;"
            "cfg = config_from_dict(tiny_dict(calibration={'cache': False}, loop={'seconds': 0.05}));"
            "r = simulate(cfg); np.savez(sys.argv[1], im=r.system.calibration.im, m2c=r.system.calibration.m2c,"
            " dm=r.telemetry.vectors['DM'])")
    root = Path(__file__).resolve().parents[1]
    for threads in ("1", "3"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}
        proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / f"t{threads}.npz")], cwd=root, env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    with np.load(tmp_path / "t1.npz") as one, np.load(tmp_path / "t3.npz") as three:
        for key in ("m2c", "im", "dm"):
            np.testing.assert_array_equal(one[key], three[key], err_msg=key)
