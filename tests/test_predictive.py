"""Predictive control in the loop: POL reconstruction, the control laws, training and the swap."""
import numpy as np
import pytest

from conftest import tiny_dict
from e2e.config import ConfigError, config_from_dict
from e2e.control import LeakyIntegrator, LoopFrame
from e2e.control.eof import EOFPredictor
from e2e.control.predictive import PredictiveController
from e2e.control.regressors import targets
from e2e.simulation import make_loop, simulate
from e2e.system import build_system


def pol_config(delay, **extra):
    sections = dict(atmosphere={"mode": "dm", "profile": "single", "r0_m": 2.0, "wind_speed_mps": 20.0,
                                "frozen_fraction": 1.0},
                    wfs={"photon_noise": False, "read_noise_e": 0.0},
                    controller={"lo_gain": 1.0, "ho_gain": 1.0, "num_modes": 30, "lag": delay},
                    loop={"delay_frames": delay})
    for k, v in extra.items():
        sections[k] = {**sections.get(k, {}), **v}
    return config_from_dict(tiny_dict(**sections))


def run_pol(cfg, n_frames, lag, in_controlled_modes=False):
    """POL commands and the true turbulence's command, projected on the controlled modes
    (optionally with the turbulence restricted to them, so nothing else aliases into the WFS)."""
    from test_loop import InControlledModes

    system = build_system(cfg)
    loop = make_loop(cfg, system,
                     pol_controller=cfg.controller.model_copy(update={"lag": lag}))
    m2c = system.calibration.m2c
    n = cfg.controller.num_modes
    if in_controlled_modes:
        loop.atmosphere = InControlledModes(system.dm.opd_m(m2c[:, :n]).astype(float), system.n, loop.atmosphere)
    modal = np.linalg.pinv(m2c)[:n]
    pols, truth = [], []
    for _ in range(n_frames):
        loop.step()
        pols.append(modal @ loop.pol_v)
        truth.append(modal @ loop.turbulence_v)
    return np.array(pols)[100:], np.array(truth)[100:]


def pol_fit(pol, truth):
    """Per-mode regression slopes of the POL on the truth, and the relative error."""
    return np.sum(pol * truth, 0) / np.sum(truth * truth, 0), np.linalg.norm(pol - truth) / np.linalg.norm(truth)


@pytest.mark.parametrize("delay", [2.0, 1.7])
@pytest.mark.parametrize("gains", [{"ho_gain": 1.0}, {"ho_gain": 0.3, "cutoff_lod": 2.0}], ids=["unit", "ho0.3"])
def test_pol_reconstructs_the_true_turbulence_mode_by_mode(delay, gains):
    """The unbiased POL (``pol_modal_gains = false``, unit modal gains), the lag equal to the delay,
    in the controlled modes (the turbulence restricted to them, nothing aliases): every mode's
    regression slope is 1 within 1 % and the relative error below 2e-3 (measured 1e-4 with unit
    gains, 3e-4 with HO gain 0.3 at CoF 2, which makes 21 of the 30 controlled modes HO); a wrong
    lag is 30x worse (measured 0.011). With the whole turbulence, the uncontrolled modes alias
    into the controlled ones: median slope 0.95, error 0.25 (measured)."""
    cfg = pol_config(delay, controller={**gains, "pol_modal_gains": False})
    slopes, err = pol_fit(*run_pol(cfg, 800, delay, in_controlled_modes=True))
    assert np.all(np.abs(slopes - 1) < 0.01) and err < 2e-3
    wrong = 1.0 if delay == 2.0 else 2.7
    _, err_wrong = pol_fit(*run_pol(cfg, 800, wrong, in_controlled_modes=True))
    assert err_wrong > 30 * err
    slopes, err = pol_fit(*run_pol(cfg, 800, delay))
    assert 0.9 < np.median(slopes) < 1.0 and err < 0.3


def test_the_filtered_pol_carries_the_modal_gains():
    """The paper's POL (``pol_modal_gains``, the default): the LO modes are the turbulence as above,
    the HO modes (HO gain 0.3) are not: they miss 1 - 0.3 of the residual (measured relative errors
    3e-4 in the LO modes, 0.10 in the HO modes)."""
    cfg = pol_config(2.0, controller={"ho_gain": 0.3, "cutoff_lod": 2.0})
    assert cfg.controller.pol_modal_gains
    pol, truth = run_pol(cfg, 800, 2.0, in_controlled_modes=True)
    ho = build_system(cfg).calibration.modal_gains(cfg.controller)[:30] < 1
    lo_err = np.linalg.norm(pol[:, ~ho] - truth[:, ~ho]) / np.linalg.norm(truth[:, ~ho])
    ho_err = np.linalg.norm(pol[:, ho] - truth[:, ho]) / np.linalg.norm(truth[:, ho])
    assert lo_err < 2e-3 and ho_err > 30 * lo_err


def test_eof_on_one_frozen_layer_beats_no_prediction():
    """POL telemetry of one frozen-flow layer: EOF's prediction of w(t + 2) is much better than
    persistence (predicting w(t))."""
    pol, _ = run_pol(pol_config(2.0, atmosphere={"wind_speed_mps": 30.0}), 4000, 2.0)
    train, test = pol[:2500], pol[2500:]
    eof = EOFPredictor(order=4, alpha=1e-3, lag=2.0).fit(train)
    predicted = eof.predict_series(test)
    truth = targets(test, 2.0)
    ok = np.isfinite(predicted[:, 0]) & np.isfinite(truth[:, 0])
    err_pred = np.mean((predicted[ok] - truth[ok]) ** 2)
    err_none = np.mean((test[ok] - truth[ok]) ** 2)
    assert err_pred < 0.3 * err_none


class FixedPredictor:
    def __init__(self, value):
        self.value = value

    def predict(self, history=None):
        return self.value


def test_control_laws_follow_eqs_8_and_11():
    """The laws (e2e.control.law, which the loop and its linear model in e2e.stability both call)
    against the paper's equations written out, with the numbers of one frame: Eq. 8, m = 0.4,
    g = 0.3, k = 0.99; Eq. 11; pure prediction; and the controller that uses them."""
    from e2e.config import EOFConfig
    from e2e.control.law import integrator_command, predictive_command

    ij = np.array([[0, 0], [0, 1], [1, 0]])
    r, pol, prev = np.array([0.1, -0.2, 0.3]), np.zeros(3), np.array([1.0, 2.0, -1.0])
    v_pred = np.array([0.5, 0.4, 0.3])
    np.testing.assert_allclose(integrator_command(prev, r, 0.3, 0.99), [0.96, 2.04, -1.08])
    for law, expected in (
            ("mix", [0.4 * 0.5 + 0.6 * 0.96, 0.4 * 0.4 + 0.6 * 2.04, 0.4 * 0.3 + 0.6 * -1.08]),
            ("integral", [0.69 * 1.0 + 0.3 * 0.5, 0.69 * 2.0 + 0.3 * 0.4, 0.69 * -1.0 + 0.3 * 0.3]),
            ("open", v_pred)):
        np.testing.assert_allclose(predictive_command(law, v_pred, prev, r, 0.3, 0.99, 0.4), expected)
        cfg = EOFConfig(law=law, mixing=0.4, gain=0.3, leak=0.99, order=2, training_frames=10)
        ctrl = PredictiveController(cfg, ij, 1000.0)
        ctrl.strategy.trained, ctrl.strategy.model = True, FixedPredictor(v_pred)
        ctrl.strategy.buffer.append(np.zeros(3))
        np.testing.assert_allclose(ctrl.step(LoopFrame(0.0, r, pol, pol, prev)), expected)
    # trained on closed-loop residuals: the predicted residual is cancelled from the register
    cfg = EOFConfig(law="open", train_on="closed_loop", order=2, training_frames=10)
    ctrl = PredictiveController(cfg, ij, 1000.0)
    ctrl.strategy.trained, ctrl.strategy.model = True, FixedPredictor(np.array([0.1, 0.1, 0.1]))
    np.testing.assert_allclose(ctrl.step(LoopFrame(0.0, r, pol, pol, prev)), prev - 0.1)


def test_untrained_predictor_runs_its_integrator():
    from e2e.config import EOFConfig

    cfg = EOFConfig(gain=0.3, leak=0.99, order=2, training_frames=100)
    ctrl = PredictiveController(cfg, np.array([[0, 0], [0, 1]]), 1000.0)
    r, prev = np.array([0.1, 0.2]), np.array([1.0, -1.0])
    frame = LoopFrame(0.0, r, np.zeros(2), np.zeros(2), prev)
    np.testing.assert_allclose(ctrl.step(frame), LeakyIntegrator(0.3, 0.99).step(frame))
    assert not ctrl.predictor_on


@pytest.mark.parametrize("kind", ["eof", "rlmmse"])
def test_simulate_trains_then_switches_and_reports_both_parts(kind):
    spatial = 0 if kind == "eof" else 1
    cfg = config_from_dict(tiny_dict(
        controller={"kind": kind, "order": 2, "spatial_order": spatial, "training_frames": 150, "gain": 0.3},
        loop={"seconds": 0.4, "settle_s": 0.02}))
    result = simulate(cfg)
    s = result.summary
    on = result.telemetry.scalars["predictor_on"]
    settle = s["settle_frames"]  # the closing transient is not training data
    assert not on[:150 + settle].any() and on[-50:].all()
    assert 150 + settle <= s["switch_frame"] <= 160 + settle
    assert s["integrator"]["n_frames"] > 0 and s["predictor"]["n_frames"] > 0
    for name, key in (("filt", "cl_filt_nm"), ("ref", "cl_ref_nm"), ("residual", "residual_nm")):
        assert s["ratios"][f"{name}_median_ratio"] == pytest.approx(
            s["integrator"][f"{key}_median"] / s["predictor"][f"{key}_median"], rel=1e-12)


def test_swap_in_the_middle_of_a_run_changes_the_command_matrix():
    cfg = config_from_dict(tiny_dict(loop={"seconds": 0.2}))
    system = build_system(cfg)
    loop = make_loop(cfg, system)
    for _ in range(50):
        loop.step()
    before = loop.reconstruction.effective_matrix
    # CoF 2 lambda/D: the tiny system's 30 modes (up to radial order 7) are then partly HO
    other = system.calibration.command_matrix(cfg.controller.model_copy(update={"ho_gain": 0.0, "cutoff_lod": 2.0}))
    loop.set_controller(LeakyIntegrator(0.2, 0.99), other)
    for _ in range(50):
        loop.step()
    assert loop.controller.gain == 0.2
    after = loop.reconstruction.effective_matrix
    m = system.dm.num_actuators
    assert not np.allclose(after[:m], before[:m])
    np.testing.assert_array_equal(after[m:], before[m:])  # CM_full, the POL and reference CMs stay


@pytest.mark.parametrize("bad", [
    {"order": 0}, {"alpha": -1.0}, {"mixing": 1.5}, {"mixing": -0.1}, {"lag": -1.0}, {"lag": 0.5},
    {"training_frames": 120_001}, {"forgetting": 0.0}, {"law": "pid"}, {"train_on": "slopes"},
])
def test_bad_predictor_settings_are_config_errors(bad):
    with pytest.raises(ConfigError, match="controller"):
        config_from_dict({"controller": {"kind": "eof", **bad}})


def test_simulate_with_predictor_trains_on_the_integrator_then_swaps():
    cfg = config_from_dict(tiny_dict(
        controller={"gain": 0.4},
        predictor={"kind": "eof", "order": 2, "training_frames": 150, "gain": 0.25, "num_modes": 30, "ho_gain": 0.0},
        loop={"seconds": 0.35, "settle_s": 0.02}))
    result = simulate(cfg, with_predictor=True)
    s = result.summary
    assert s["controller"] == "eof" and 150 + s["settle_frames"] <= s["switch_frame"] <= 160 + s["settle_frames"]
    assert s["predictor"]["n_frames"] > 100
    with pytest.raises(ConfigError, match="predictor"):
        simulate(config_from_dict(tiny_dict()), with_predictor=True)


def test_an_eof_fit_that_cannot_be_made_is_a_user_error():
    """alpha = 0 on degenerate telemetry (an actuator that never moves): Eq. 4 has no solution; the
    run stops with one sentence (exit 2, not retried by a campaign), not a LinAlgError."""
    from e2e.config import EOFConfig
    from e2e.control.predictive import PredictiveController
    from e2e.errors import UserError

    ij = np.array([[0, 0], [0, 1], [1, 0]])
    cfg = EOFConfig(order=2, alpha=0.0, lag=1.0, training_frames=50)
    ctrl = PredictiveController(cfg, ij, 1000.0)
    rng = np.random.default_rng(0)
    with pytest.raises(UserError, match="cannot be fitted on its .* training frames with alpha = 0"):
        for _ in range(60):
            pol = np.array([rng.standard_normal(), rng.standard_normal(), 0.0])
            ctrl.observe(LoopFrame(0.0, np.zeros(3), pol, pol, np.zeros(3)))


def test_simulate_reports_the_stability_of_the_loop_with_the_fitted_predictor():
    cfg = config_from_dict(tiny_dict(
        controller={"kind": "eof", "order": 2, "training_frames": 150, "gain": 0.3},
        wfs={"photon_noise": False, "read_noise_e": 0.0}, loop={"seconds": 0.3, "settle_s": 0.02}))
    s = simulate(cfg).summary
    radius = s["predictor_loop_spectral_radius"]
    # stable; at least (1 - m) k = 0.495, the decay of the commands in the directions the POL of
    # the 30 controlled modes does not see (measured 0.495: the controlled ones decay faster)
    assert (1 - 0.5) * 0.99 - 1e-6 <= radius < 1.0


def test_a_predictor_learns_from_each_frame_once_before_and_after_the_swap():
    """One protocol: the loop hands each frame once to its listeners and to a controller that
    learns, so a predictor that listens, is swapped in and goes on listening (retraining) has
    seen every frame once; a recorder beside it too, until it stops listening."""
    from e2e.control.predictive import make_controller
    from e2e.frozen_share import PolRecorder

    cfg = config_from_dict(tiny_dict(predictor={"kind": "eof", "order": 2, "training_frames": 200, "num_modes": 30,
                                                "retrain_every_s": 0.05}))
    system = build_system(cfg)
    loop = make_loop(cfg, system, pol_controller=cfg.predictor)
    trainee = make_controller(cfg.predictor, system.dm.actuator_ij, cfg.wfs.frame_rate_hz, skip_frames=5)
    recorder = PolRecorder(system.dm.num_actuators, capacity=1000)
    loop.listen(trainee)
    loop.listen(recorder)
    loop.listen(trainee)  # listed once however often it is asked
    cm = system.calibration.command_matrix(cfg.predictor)
    while not loop.swap_when_trained(trainee, cm):
        loop.step()
    swapped_at = loop.k
    loop.run(120)
    assert loop.controller is trainee and swapped_at < loop.k
    assert trainee.strategy.frames_seen == loop.k - 5
    assert recorder.buffer.count == loop.k
    assert len(trainee.fit_seconds) == 1 + 120 // 50  # trained, then retrained every 50 frames
    loop.stop_listening(recorder)
    loop.run(10)
    assert recorder.buffer.count == loop.k - 10 and trainee.strategy.frames_seen == loop.k - 5
