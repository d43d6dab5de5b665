"""The loop as a linear system: the model against the loop as it runs, a spectral radius below
1 for every controller setting of the shipped configs, the critical gain and gain margin against
their closed forms, and (slow) every config's controlled modes at their full loop gain
(e2e.stability)."""
from pathlib import Path

import numpy as np
import pytest

from conftest import tiny_dict
from e2e.calibration import fourier_gain_operator
from e2e.config import config_from_dict, load_config
from e2e.config.campaign import load_campaign
from e2e.simulation import make_loop
from e2e.stability import (critical_gain, integrator_stability, loop_matrix, loop_spectral_radius,
                           scalar_loop_radius, spectral_radius, zonal_interaction_matrix)
from e2e.system import build_system

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


class NoTurbulence:
    seeing = staticmethod(lambda t: 1.0)

    def __init__(self, n):
        self.n = n

    def opd_m(self, t):
        return np.zeros((self.n, self.n))


@pytest.mark.parametrize("delay", [1.0, 1.7, 2.4])
def test_linear_model_predicts_the_loop_as_it_runs(delay):
    """Noise-free, no turbulence, a kick of 1 nm per mode on the DM: the commands of the real
    loop (PyWFS, reconstruction, sub-frame delay, integrator) follow x(t+1) = A x(t) of the linear
    model to 2e-3 of the kick (measured 3e-4 to 6e-4, the PyWFS's nonlinearity: it grows with
    the kick); the model with the delay off by 0.3 frame misses by ten times more."""
    cfg = config_from_dict(tiny_dict(wfs={"photon_noise": False, "read_noise_e": 0.0},
                                     controller={"ho_gain": 0.2, "cutoff_lod": 2.0},
                                     loop={"delay_frames": delay}))
    system = build_system(cfg)
    d = zonal_interaction_matrix(system.wfs, system.dm)
    loop = make_loop(cfg, system)
    loop.atmosphere = NoTurbulence(system.n)
    kick = system.calibration.m2c[:, :30] @ np.random.default_rng(1).standard_normal(30) * 1.0
    loop.history.append(kick.astype(np.float32))
    g, k, m = cfg.controller.gain, cfg.controller.leak, system.dm.num_actuators
    models = {"true": loop_matrix(system.cm, d, g, k, delay), "wrong": loop_matrix(system.cm, d, g, k, delay + 0.3)}
    lags = max(a.shape[0] for a in models.values()) // m
    x0 = np.concatenate([loop.history.ago(i + 1) for i in range(lags)]).astype(float)
    x = {name: x0[:a.shape[0]] for name, a in models.items()}
    error = {name: 0.0 for name in models}
    for _ in range(25):
        loop.step()
        for name, a in models.items():
            x[name] = a @ x[name]
            error[name] = max(error[name], np.linalg.norm(loop.command_v - x[name][:m]) / np.linalg.norm(kick))
    assert error["true"] < 2e-3
    assert error["wrong"] > 2e-2
    assert np.linalg.norm(loop.command_v) < 0.2 * np.linalg.norm(kick)  # the loop did act on the kick


def test_modal_gains_keep_cm_im_positive():
    """HO gain 0 at CoF 2 on the tiny system: the eigenvalues of CM D (the loop gain of each
    direction) are real and in [0, 1], as the modal diagonal guarantees (e2e.calibration)."""
    cfg = config_from_dict(tiny_dict(wfs={"photon_noise": False, "read_noise_e": 0.0},
                                     controller={"ho_gain": 0.0, "cutoff_lod": 2.0}))
    system = build_system(cfg)
    d = zonal_interaction_matrix(system.wfs, system.dm)
    ev = np.linalg.eigvals(system.cm.astype(float) @ d)
    assert ev.real.min() > -1e-3 and ev.real.max() < 1.0 + 1e-2 and np.abs(ev.imag).max() < 1e-2
    assert np.sum(ev.real > 0.5) == np.sum(system.calibration.modal_gains(cfg.controller)[:30] > 0.5)


@pytest.mark.parametrize("delay", [1, 2, 3, 4])
def test_critical_gain_of_an_integrator_with_a_whole_frame_delay(delay):
    """V(t) = V(t-1) - g V(t-d): z^d - z^(d-1) + g has a root on the unit circle first at
    g = 2 sin(pi / (2 (2d - 1))): 2 for d = 1, 1 for d = 2, 0.618 for d = 3; with a leak k < 1,
    1 + k for d = 1, still 1 for d = 2 (the product of the two roots is g)."""
    assert critical_gain(1.0, delay) == pytest.approx(2 * np.sin(np.pi / (2 * (2 * delay - 1))), rel=1e-8)
    if delay == 1:
        assert critical_gain(0.99, 1) == pytest.approx(1.99, rel=1e-8)
    if delay == 2:
        assert critical_gain(0.99, 2) == pytest.approx(1.0, rel=1e-8)


def test_critical_gain_with_the_fractional_delay_and_the_loop_matrix():
    """d = 1.7: z^2 - (k - 0.3 g) z + 0.7 g, complex roots of modulus sqrt(0.7 g): g_c = 1 / 0.7
    whatever the leak. The companion matrix of e2e.stability (one mode, CM = D = 1) crosses a
    spectral radius of 1 there, and its radius is that of the scalar polynomial."""
    g_c = critical_gain(0.99, 1.7)
    assert g_c == pytest.approx(1 / 0.7, rel=1e-8)
    one = np.ones((1, 1))
    assert loop_spectral_radius(one, one, 0.999 * g_c, 0.99, 1.7) < 1.0 < loop_spectral_radius(one, one, 1.001 * g_c,
                                                                                                0.99, 1.7)
    for g in (0.1, 0.4, 1.2):
        assert scalar_loop_radius(g, 0.99, 1.7) == pytest.approx(loop_spectral_radius(one, one, g, 0.99, 1.7), rel=1e-9)


@pytest.mark.parametrize("ho_gain, cutoff_lod", [(0.0, 3.0), (0.4, 2.0)])
def test_gain_margin_and_controlled_radius_are_those_of_the_loop(ho_gain, cutoff_lod):
    """Tiny system, 1.7-frame delay: the summary's controlled-loop spectral radius is that of the
    companion matrix of the modal loop on the controlled modes (CM = G_C R_C, D = IM_C), and the
    zonal loop of e2e.stability (the real DM and PyWFS, every direction) goes unstable between
    0.98 and 1.02 times the gain margin (g_c / (g max mu) = 3.57 at g = 0.4)."""
    cfg = config_from_dict(tiny_dict(wfs={"photon_noise": False, "read_noise_e": 0.0},
                                     controller={"ho_gain": ho_gain, "cutoff_lod": cutoff_lod}))
    system = build_system(cfg)
    cal, ctrl = system.calibration, cfg.controller
    stats = integrator_stability(cal, ctrl, 1.7)
    c = cal.controlled_modes(ctrl)
    modal = loop_matrix(cal.modal_gains(ctrl)[c, None] * cal.reconstructor[c], cal.im[:, c], ctrl.gain, ctrl.leak, 1.7)
    assert stats["controlled_loop_spectral_radius"] == pytest.approx(spectral_radius(modal), rel=1e-9)
    assert stats["gain_margin"] == pytest.approx(critical_gain(ctrl.leak, 1.7) / ctrl.gain, rel=1e-6)
    d = zonal_interaction_matrix(system.wfs, system.dm)
    margin = stats["gain_margin"]
    assert loop_spectral_radius(system.cm, d, 0.98 * margin * ctrl.gain, ctrl.leak, 1.7) < 1.0
    assert loop_spectral_radius(system.cm, d, 1.02 * margin * ctrl.gain, ctrl.leak, 1.7) > 1.0
    # the uncontrolled directions decay at the leak: the zonal radius says nothing more
    assert loop_spectral_radius(system.cm, d, ctrl.gain, ctrl.leak, 1.7) == pytest.approx(ctrl.leak, abs=2e-3)


def _cm_settings(path: Path) -> list:
    """Every (CM section, integrator gain, leak) a config runs: [controller] and [predictor] (its
    integrator before the swap) of the config or of each of its datasets."""
    systems = [d.config for d in load_campaign(path).datasets] if "[[dataset]]" in path.read_text() \
        else [load_config(path)]
    out = []
    for cfg in systems:
        for ctrl in (cfg.controller, cfg.predictor):
            if ctrl is not None:
                out.append((ctrl.num_modes, ctrl.lo_gain, ctrl.ho_gain, ctrl.cutoff_lod, ctrl.gain, ctrl.leak))
    return out


@pytest.fixture(scope="module")
def reference_system():
    """The reference Keck system (defaults) and its zonal interaction matrix."""
    system = build_system(config_from_dict({}))
    return system, zonal_interaction_matrix(system.wfs, system.dm)


@pytest.mark.slow
def test_every_config_setting_is_stable(reference_system):
    """Spectral radius below 1 for every controller setting in configs/ (HO gain 0-0.4, CoF 3-5,
    212-350 modes), on the reference system with the 1.7-frame delay."""
    system, d = reference_system
    settings = sorted({s for path in sorted(CONFIGS.glob("*.toml")) for s in _cm_settings(path)})
    assert {s[2] for s in settings} >= {0.0, 0.4} and {s[3] for s in settings} >= {3.0, 5.0}
    assert {s[0] for s in settings} >= {212, 300, 325}
    base = system.config.controller
    for n_modes, lo, ho, cof, gain, leak in settings:
        ctrl = base.model_copy(update=dict(num_modes=n_modes, lo_gain=lo, ho_gain=ho, cutoff_lod=cof))
        radius = loop_spectral_radius(system.calibration.command_matrix(ctrl), d, gain, leak,
                                      system.config.loop.delay_frames)
        assert radius < 1.0, (n_modes, lo, ho, cof, gain, leak, radius)


def _configs_and_controllers(path: Path) -> list:
    """(config, controller section) of every CM a config runs ([controller], [predictor]; of each dataset)."""
    systems = [d.config for d in load_campaign(path).datasets] if "[[dataset]]" in path.read_text() \
        else [load_config(path)]
    return [(cfg, ctrl) for cfg in systems for ctrl in (cfg.controller, cfg.predictor) if ctrl is not None]


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_config_controls_its_modes_at_their_full_gain(path):
    """Full size (80-px pupil, the config's own calibration): for every CM a config runs, the
    eigenvalues of the controlled block of pinv(IM) IM lie in [0.95, 1.05] (measured 1 to 1e-14
    with the KL basis; with the Zernike basis of earlier versions 0.27-1.0 at CoF 3 and 0.011-1.0
    at CoF 5 with HO gain 0, about 0 with HO gain > 0: docs/SOURCES.md), the loop on them decays
    faster than the leak and its gain margin is above 2 (3.57 at g = 0.4)."""
    for cfg, ctrl in _configs_and_controllers(path):
        stats = integrator_stability(build_system(cfg).calibration, ctrl, cfg.loop.delay_frames)
        label = (path.name, ctrl.kind, ctrl.num_modes, ctrl.ho_gain, ctrl.cutoff_lod, stats)
        assert 0.95 <= stats["controlled_mode_gain_min"] and stats["controlled_mode_gain_max"] <= 1.05, label
        assert stats["controlled_loop_spectral_radius"] < ctrl.leak and stats["gain_margin"] > 2.0, label
        print(path.name, ctrl.kind, stats)


def _step_filter_check(calibration, reference_system, unstable: bool) -> None:
    """The literal step filter (CoF 5, HO gain 0, the reference system's integrator) on
    ``calibration``: unstable, or only marginally stable; the modal diagonal stable, and unstable
    at too much gain."""
    system, d = reference_system
    dm = system.dm
    ctrl = system.config.controller.model_copy(update=dict(ho_gain=0.0, cutoff_lod=5.0))
    step = fourier_gain_operator(dm.actuator_ij, 21, dm.cfg.pitch_m, 10.95, 5.0, 1.0, 0.0)
    literal = step @ calibration.command_matrix(ctrl, modal_gains=False).astype(float)
    radius = loop_spectral_radius(literal, d, 0.4, 0.99, 1.7)
    if unstable:
        assert radius > 1.02 and np.linalg.eigvals(literal @ d).real.min() < -0.05
    else:
        assert 0.99 <= radius < 0.995
    cm = calibration.command_matrix(ctrl).astype(float)
    ev = np.linalg.eigvals(cm @ d)
    assert ev.real.min() > -1e-3 and ev.real.max() < 1.01
    assert loop_spectral_radius(cm, d, 0.4, 0.99, 1.7) < 1.0
    assert loop_spectral_radius(cm, d, 2.5, 0.99, 1.7) > 1.0  # too much gain


def test_the_fourier_step_filter_with_ho_gain_0_is_only_marginal_on_kl(reference_system):
    """What the modal diagonal fixes: the paper's literal reading (step filter on the voltage map,
    then the integrator of Table 1) with HO gain 0 is only marginally stable on the KL
    calibration (0.99003, above the leak; at CoF 3, 0.9909 with one eigenvalue at -0.002); the
    modal diagonal is stable."""
    _step_filter_check(reference_system[0].calibration, reference_system, unstable=False)


@pytest.mark.slow
def test_the_fourier_step_filter_with_ho_gain_0_is_unstable_on_zernike(reference_system):
    """On the Zernike calibration of earlier versions (a second full-size calibration, about 15 s) the
    literal reading has a spectral radius above 1 (measured 1.064, 19 eigenvalues of CM D below
    -1e-3, at CoF 5 and 300 modes); the modal diagonal is stable there too."""
    zernike = build_system(config_from_dict({"calibration": {"basis": "zernike"}}))
    _step_filter_check(zernike.calibration, reference_system, unstable=True)


@pytest.mark.slow
def test_ho_gain_0_keeps_a_flat_dm_rms_for_3_s():
    """The reference system (H = 5, the default sky), 3 s: the DM RMS with HO gain 0 follows
    that with HO gain 0.4 on the same turbulence (the DM RMS itself follows the seeing's
    fluctuations): their ratio over the last second is that of the second after the loop closed
    within 10 % (measured 3 %). The issue measured the Fourier step filter with HO gain 0
    creeping from 2.1 V to 3.2 V in 1.5 s."""
    from e2e.simulation import simulate

    ratio = {}
    for ho in (0.0, 0.4):
        cfg = config_from_dict({"controller": {"ho_gain": ho}, "loop": {"seconds": 3.0}, "seed": 11})
        dm_rms = simulate(cfg).telemetry.scalars["dm_rms_v"]
        ratio[ho] = np.array([np.mean(dm_rms[500:1500]), np.mean(dm_rms[2000:3000])])
    early, late = ratio[0.0] / ratio[0.4]
    assert late == pytest.approx(early, rel=0.10)


def _predictive_loop(cfg, system, filters):
    """The real loop driven by an EOF controller with the given filter (enabled at once, its POL
    history zero), and the matching linear operator of e2e.stability."""
    from e2e.control.predictive import PredictiveController
    from e2e.stability import predictive_loop_operator

    pred = cfg.predictor
    ctrl = PredictiveController(pred, system.dm.actuator_ij, cfg.wfs.frame_rate_hz)
    ctrl.strategy.model.filters = filters
    ctrl.strategy.trained = True
    for _ in range(pred.order):
        ctrl.strategy.buffer.append(np.zeros(system.dm.num_actuators))
    loop = make_loop(cfg, system, controller=ctrl, pol_controller=pred)
    cm = system.calibration.command_matrix(pred)
    loop.set_command_matrix(cm)
    loop.atmosphere = NoTurbulence(system.n)
    op = predictive_loop_operator(ctrl.strategy.model.predict, pred.order, pred.lag, pred.law, pred.mixing, pred.gain,
                                  pred.leak, cm, loop.pol_cm, zonal_interaction_matrix(system.wfs, system.dm),
                                  cfg.loop.delay_frames)
    return loop, op


@pytest.mark.parametrize("law", ["mix", "integral"])
def test_predictive_loop_operator_predicts_the_loop_as_it_runs(law):
    """A loop driven by a (random, small) linear predictor: the commands of the real loop follow
    the matrix-free model x(t+1) = A x(t) of e2e.stability to 2e-3 of a 1 nm kick."""
    cfg = config_from_dict(tiny_dict(wfs={"photon_noise": False, "read_noise_e": 0.0},
                                     predictor={"kind": "eof", "num_modes": 30, "order": 3, "lag": 2.0, "law": law, "gain": 0.3,
                                                "mixing": 0.5, "ho_gain": 0.2, "cutoff_lod": 2.0,
                                                "training_frames": 300}))
    system = build_system(cfg)
    m = system.dm.num_actuators
    rng = np.random.default_rng(2)
    filters = np.hstack([0.8 * np.eye(m), np.zeros((m, 2 * m))]) + 0.01 * rng.standard_normal((m, 3 * m))
    loop, op = _predictive_loop(cfg, system, filters)
    kick = system.calibration.m2c[:, :30] @ rng.standard_normal(30) * 1.0
    loop.history.append(kick.astype(np.float32))
    depth = (op.shape[0] // m) - (cfg.predictor.order - 1)
    x = np.concatenate([np.concatenate([loop.history.ago(i + 1) for i in range(depth)]), np.zeros(2 * m)])
    for _ in range(25):
        loop.step()
        x = op.matvec(x)
        assert np.linalg.norm(loop.command_v - x[:m]) < 2e-3 * np.linalg.norm(kick)


def test_predictive_loop_radius_equals_the_dense_eigenvalues_and_flags_an_unstable_filter():
    from e2e.stability import operator_spectral_radius, spectral_radius

    cfg = config_from_dict(tiny_dict(wfs={"photon_noise": False, "read_noise_e": 0.0},
                                     predictor={"kind": "eof", "num_modes": 30, "order": 2, "lag": 2.0, "gain": 0.3, "mixing": 0.5,
                                                "training_frames": 300}))
    system = build_system(cfg)
    m = system.dm.num_actuators
    for scale, stable in ((0.9, True), (1.5, False)):  # persistence x scale (radius 0.96, 1.15)
        filters = np.hstack([scale * np.eye(m), np.zeros((m, m))])
        _, op = _predictive_loop(cfg, system, filters)
        dense = np.column_stack([op.matvec(e) for e in np.eye(op.shape[0])])
        radius = operator_spectral_radius(op)
        assert radius == pytest.approx(spectral_radius(dense), rel=1e-6)
        assert (radius < 1.0) == stable, (scale, radius)
        assert operator_spectral_radius(op) == radius  # reproducible to the last bit (ARPACK's start fixed)
