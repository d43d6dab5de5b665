"""The closed loop against known answers: rejection transfer function, vibration line, stability."""
import numpy as np
import pytest
from scipy.signal import welch

from conftest import tiny_dict
from e2e.config import config_from_dict
from e2e.control import integrator_rejection
from e2e.errors import LoopDivergedError
from e2e.simulation import make_loop, simulate
from e2e.system import build_system


def linear_dm_config(delay, gain=0.4, leak=0.99, seconds=4.2, **extra):
    """Noise-free, turbulence played on the DM and weak (r0 = 1 m): the PyWFS stays linear.
    ``extra`` sections update the defaults."""
    sections = dict(
        atmosphere={"mode": "dm", "profile": "single", "r0_m": 1.0, "wind_speed_mps": 10.0},
        wfs={"photon_noise": False, "read_noise_e": 0.0},
        controller={"gain": gain, "leak": leak, "lo_gain": 1.0, "ho_gain": 1.0, "num_modes": 30},
        loop={"delay_frames": delay, "seconds": seconds})
    for name, values in extra.items():
        sections[name] = {**sections.get(name, {}), **values}
    return config_from_dict(tiny_dict(**sections))


class InControlledModes:
    """A disturbance restricted to the first controlled modes' DM shapes, so the WFS sees nothing
    the loop does not control (no modal aliasing, the analytic RTF's assumption). ``source`` is
    the turbulence (projected on the modes) or, if None, white noise (``rms_nm`` per mode)."""

    def __init__(self, shapes, n, source=None, rms_nm=2.0, seed=0):
        self.shapes, self.n, self.source, self.rms_nm = shapes, n, source, rms_nm
        self.pinv = np.linalg.pinv(shapes)
        self.rng = np.random.default_rng(seed)
        self.seeing = source.seeing if source is not None else (lambda t: 0.2)

    def opd_m(self, t):
        if self.source is None:
            coeffs = self.rng.standard_normal(self.shapes.shape[1]) * self.rms_nm
        else:
            coeffs = self.pinv @ self.source.opd_m(t).ravel()
        return (self.shapes @ coeffs).reshape(self.n, self.n)


def measured_rejection(cfg, n_frames, modes=(0, 20), white=True):
    """PSD of the true closed-loop residual over the PSD of the open-loop disturbance, summed over
    Zernike modes ``modes[0]:modes[1]`` of the DM (both known exactly in a simulation)."""
    system = build_system(cfg)
    loop = make_loop(cfg, system)
    basis = system.calibration.m2c[:, modes[0]:modes[1]]
    shapes = system.dm.opd_m(basis).astype(float)
    loop.atmosphere = InControlledModes(shapes, system.n, None if white else loop.atmosphere)
    project = np.linalg.pinv(basis)
    turb, resid = [], []
    for _ in range(n_frames):
        loop.step()
        turb.append(project @ -loop.turbulence_v)
        resid.append(project @ system.dm.fit_volts(loop.residual_opd_m))
    turb, resid = np.array(turb)[200:], np.array(resid)[200:]
    kw = dict(fs=cfg.wfs.frame_rate_hz, nperseg=256, axis=0, window="blackmanharris")
    f, p_t = welch(turb, **kw)
    _, p_r = welch(resid, **kw)
    return f, p_r.sum(axis=1) / p_t.sum(axis=1)


@pytest.mark.parametrize("delay", [2.0, 1.7])
def test_rejection_transfer_function_matches_the_formula(delay):
    """White disturbance in the controlled modes: the measured RTF is the analytic one over the
    whole band (measured: median 0.05 %, worst bin 6 %, the Welch estimate's own scatter), and it
    resolves the fractional delay."""
    cfg = linear_dm_config(delay)
    f, rtf = measured_rejection(cfg, 4200)
    theory = integrator_rejection(f, cfg.wfs.frame_rate_hz, 0.4, 0.99, delay)
    band = (f > 8) & (f < 495)  # the lowest bins see the window leak the steep RTF
    log_err = np.abs(np.log10(rtf[band] / theory[band]))
    assert np.median(log_err) < 0.005  # 1.2 %
    assert np.max(log_err) < 0.06  # 15 %
    peak = f[band][np.argmax(rtf[band])]
    assert abs(peak - f[band][np.argmax(theory[band])]) < 20
    other = integrator_rejection(f, cfg.wfs.frame_rate_hz, 0.4, 0.99, 3.7 - delay)
    assert np.median(np.abs(np.log10(rtf[band] / other[band]))) > 2 * np.median(log_err)


def test_rejection_of_frozen_flow_turbulence_follows_the_formula():
    """Fast frozen-flow turbulence in the controlled modes: where it has power (below ~40 Hz),
    PSD(closed loop) / PSD(open loop) is the analytic RTF for delay 1.7."""
    cfg = linear_dm_config(1.7, atmosphere={"mode": "dm", "profile": "single", "r0_m": 5.0,
                                             "wind_speed_mps": 60.0})
    f, rtf = measured_rejection(cfg, 4200, modes=(5, 30), white=False)
    theory = integrator_rejection(f, cfg.wfs.frame_rate_hz, 0.4, 0.99, 1.7)
    band = (f > 3) & (f < 40)
    assert np.median(np.abs(np.log10(rtf[band] / theory[band]))) < 0.15


def vibration_amplitude_mas(gain: float, frequency_hz: float, amplitude_mas: float = 4.0, n_frames: int = 2200):
    """Amplitude (mas) of the residual tip at ``frequency_hz`` (a lock-in on the true residual's
    tilt) with a tip line of ``amplitude_mas`` on sky and the integrator at ``gain``."""
    cfg = linear_dm_config(1.7, gain=gain, seconds=n_frames / 1000,
                           vibration={"frequency_hz": frequency_hz, "amplitude_mas": amplitude_mas, "axis_deg": 0.0},
                           atmosphere={"mode": "sky", "profile": "single", "r0_m": 50.0, "wind_speed_mps": 5.0})
    system = build_system(cfg)
    loop = make_loop(cfg, system)
    x = np.asarray(system.grid.x)[system.support]
    w = system.weights
    xc = x - w @ x
    tilts, times = [], []
    for _ in range(n_frames):
        loop.step()
        tilts.append((w @ (loop.residual_opd_m[system.support] * xc)) / (w @ (xc * xc)))  # rad of tilt
        times.append(loop.last["time_s"])
    tilts = np.array(tilts[200:]) / (np.pi / 180 / 3600 / 1000)  # mas, after the loop closed
    t = np.array(times[200:])
    n_cycles = int(len(t) * frequency_hz / 1000)  # whole periods: the lock-in has no leakage
    keep = slice(0, int(round(n_cycles * 1000 / frequency_hz)))
    return 2 * np.abs(np.mean(tilts[keep] * np.exp(-2j * np.pi * frequency_hz * t[keep])))


def test_vibration_line_is_rejected_as_the_formula_says():
    """A 10 Hz tip line (where the integrator rejects strongly): closed-loop over open-loop (gain 0)
    amplitude is sqrt(RTF(10 Hz)) = 0.154 for g = 0.4 and 1.7 frames, within 5 % (measured 0.8 %
    off); an open loop (ratio 1) or a gain off by 25 % would miss it (the delay is tested by the
    rejection transfer function above: at 10 Hz it barely matters)."""
    open_loop = vibration_amplitude_mas(0.0, 10.0)
    assert open_loop == pytest.approx(4.0, rel=0.02)  # the line itself, on sky
    closed = vibration_amplitude_mas(0.4, 10.0)
    expected = np.sqrt(integrator_rejection(np.array([10.0]), 1000.0, 0.4, 0.99, 1.7)[0])
    assert closed / open_loop == pytest.approx(expected, rel=0.05)
    wrong_gain = np.sqrt(integrator_rejection(np.array([10.0]), 1000.0, 0.3, 0.99, 1.7)[0])
    assert abs(wrong_gain / expected - 1) > 0.2  # the test can tell the gain


def _run(overrides, seconds=0.25):
    cfg = config_from_dict(tiny_dict(loop={"seconds": seconds}, **overrides))
    return simulate(cfg).summary


@pytest.mark.parametrize("mode", ["sky", "dm"])
@pytest.mark.parametrize("frozen_fraction, evolution, low, high", [
    (1.0, "slow", 2.7, 4.5), (0.3, "wind_matched_ar1", 2.5, 4.5), (0.3, "slow", 1.6, 2.6)])
def test_residual_grows_with_wind_speed(mode, frozen_fraction, evolution, low, high):
    """Servo-lag: a 6x faster wind gives the controlled modes (CL_filt) about 3x the residual where
    all the controllable power follows the wind (pure frozen flow: measured 3.2x; the wind-matched
    AR(1), which decorrelates as fast as the wind by construction: 2.7-2.8x), but only about 2x on
    the default slow sky, where 70 % of it boils in place whatever the wind (measured 2.0-2.2x).
    The open loop would not change. The tiny DM's fitting error dominates the true residual,
    which is therefore not a servo-lag measure here."""
    common = {"calibration": {"calibrated_modes": 60}, "controller": {"num_modes": 55}}
    atm = {"mode": mode, "frozen_fraction": frozen_fraction, "evolution": evolution}
    slow = _run({"atmosphere": {**atm, "wind_speed_scale": 0.5}, **common})
    fast = _run({"atmosphere": {**atm, "wind_speed_scale": 3.0}, **common})
    assert low * slow["cl_filt_nm_median"] < fast["cl_filt_nm_median"] < high * slow["cl_filt_nm_median"]


def test_full_residual_is_at_least_the_filtered_one():
    s = _run({"controller": {"num_modes": 20, "ho_gain": 0.3}})
    assert s["cl_full_nm_median"] >= s["cl_filt_nm_median"]


def test_too_high_a_gain_is_reported_as_unstable():
    """g = 3.5 (gain margin 1.43 / 3.5 = 0.41): the residual runs away and the loop stops (at g = 3
    some skies hold it in a limit cycle instead, as at 2.5: two of three seeds diverge). At g = 2.5
    (margin 0.57) the loop is unstable too, but the PyWFS's optical gain drops at residuals of a
    radian, so it settles in a limit cycle at 1.5 times the open-loop residual (measured on the
    KL basis; the Zernike one ran away), below the 3x of the detector: its summary says it (gain
    margin below 1, controlled-loop spectral radius 1.32)."""
    cfg = config_from_dict(tiny_dict(controller={"gain": 3.5}, loop={"seconds": 1.0, "divergence_frames": 100}))
    with pytest.raises(LoopDivergedError, match="diverged"):
        simulate(cfg)
    cfg = config_from_dict(tiny_dict(controller={"gain": 2.5}, loop={"seconds": 0.3, "divergence_frames": 100}))
    summary = simulate(cfg).summary
    assert summary["gain_margin"] == pytest.approx(1 / 0.7 / 2.5, rel=1e-6)
    assert summary["controlled_loop_spectral_radius"] > 1.3


def test_loop_closes_and_corrects():
    """The same sky with the loop closed and open (gain 0): closed, the true residual falls to less
    than a third (measured 245 against 1102 nm) and the H-band Strehl from ~0 to 0.4."""
    closed, open_loop = _run({}), _run({"controller": {"gain": 0.0}})
    assert closed["residual_nm_median"] < open_loop["residual_nm_median"] / 3
    assert closed["strehl_h_median"] > 0.3 > 100 * open_loop["strehl_h_median"]
    assert np.isfinite(closed["cl_filt_nm_median"])


def test_telemetry_records_every_frame(tmp_path):
    cfg = config_from_dict(tiny_dict(loop={"seconds": 0.05, "vector_decimation": 2}))
    result = simulate(cfg)
    tel = result.telemetry
    assert tel.filled == 50
    assert np.all(np.diff(tel.scalars["time_s"]) > 0)
    assert tel.vectors["CL_FILT"].shape == (25, 69)  # 69 of the 9 x 9 actuators within 4.5 pitches
    path = tmp_path / "t.fits"
    tel.write(path)
    from e2e.telemetry import read_telemetry
    scalars, vectors, header = read_telemetry(path)
    np.testing.assert_allclose(scalars["cl_filt_nm"], tel.scalars["cl_filt_nm"])
    assert header["FRAMERAT"] == 1000.0 and vectors["POL"].shape[0] == 25


def test_remove_ptt_takes_piston_tip_and_tilt_out_of_the_turbulence():
    cfg = config_from_dict(tiny_dict(atmosphere={"remove_ptt": True, "mode": "dm"}))
    system = build_system(cfg)
    loop = make_loop(cfg, system)
    x = np.asarray(system.grid.x)[system.support]
    y = np.asarray(system.grid.y)[system.support]
    w = system.weights
    for t in (0.0, 0.05):
        opd = loop.turbulence_opd(t) - system.static_opd_m
        for shape in (np.ones_like(x), x, y):
            assert abs(w @ (opd * shape)) < 1e-9 * np.sqrt(w @ opd ** 2) * np.sqrt(w @ shape ** 2) * 1e3
    raw_cfg = config_from_dict(tiny_dict(atmosphere={"mode": "dm"}))
    raw = make_loop(raw_cfg, build_system(raw_cfg))
    opd = raw.turbulence_opd(0.0)
    assert abs(w @ (opd * x)) > 1e-3 * np.sqrt(w @ opd ** 2) * np.sqrt(w @ x ** 2)
