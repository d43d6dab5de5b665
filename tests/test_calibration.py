"""Calibration as on the Keck RTC: reconstruction, Fourier modal gains, mode filter, cache; and
the reference system's Strehl on a bright star."""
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
