"""`pwfc predict` (issue 21, item 2): a predictor evaluated offline on POL telemetry, with known
answers.

AR(1) POL, ``w(t + 1) = a w(t) + n`` per actuator, unit variance, prediction lag L (frames):
holding the last value leaves ``2 (1 - a^L)``, the best predictor ``a^L w(t)`` leaves
``1 - a^(2L)``, so the gain is ``sqrt(2 / (1 + a^L))``. A predictor trained on ``a1`` and tested on
``a2`` leaves ``1 - 2 (a1 a2)^L + a1^(2L)``: the test that it never learns from the test frames."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from pipelines.errors import PipelineInputError
from pipelines.pol_input import PolTelemetry

LAYOUT = np.argwhere(np.ones((4, 4), bool))  # 16 actuators on a 4 x 4 grid


def ar1(n: int, a: float, m: int = len(LAYOUT), seed: int = 0) -> np.ndarray:
    """Unit-variance AR(1) series (frames, m), started in its stationary state."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(n, m)) * np.sqrt(1 - a * a)
    noise[0] = rng.normal(size=m)
    return signal.lfilter([1.0], [1.0, -a], noise, axis=0)


def pol_of(w_v: np.ndarray, rate: float = 1000.0) -> PolTelemetry:
    return PolTelemetry((w_v * 0.6e-6).astype(np.float32), rate, 1, LAYOUT, 4, 0.5, None, "array", "synthetic")


def predictor(**keys):
    from e2e.api import predictor_config

    return predictor_config(overrides=[f"predictor.{k}={v}" for k, v in keys.items()], actuators_across=4)


@pytest.mark.parametrize("kind, a, lag", [("eof", 0.5, 2.0), ("eof", 0.8, 1.0), ("rlmmse", 0.5, 2.0)])
def test_the_gain_of_an_ar1_is_sqrt_2_over_1_plus_a_to_the_lag(kind, a, lag):
    from e2e.offline import evaluate

    keys = dict(kind=f"'{kind}'", order=2, lag=lag, training_frames=4000)
    if kind == "rlmmse":
        keys.update(spatial_order=1, delta=1e-3)
    res = evaluate(pol_of(ar1(24000, a)), predictor(**keys)).summary
    # the least-squares fit's excess error, p / (l - p) of the optimum's variance (p regressors:
    # EOF all 16 actuators x order 2; RLMMSE one actuator's 2, refitted as it runs)
    p, l = (32, 4000) if kind == "eof" else (2, 4000)
    expected = np.log(np.sqrt(2 / (1 + a ** lag))) - 0.5 * np.log(1 + p / (l - p))
    hold_expected = np.sqrt(2 * (1 - a ** lag)) * 600  # nm: 1 V of unit variance = 600 nm
    sd = np.log(res["gain_hi"] / res["gain"])
    assert res["rms_hold_nm"] == pytest.approx(hold_expected, rel=0.02)
    assert abs(np.log(res["gain"]) - expected) < 4 * sd, (res["gain"], np.exp(expected), sd)
    # measured over 12 seeds (EOF): the claimed sd 0.00084 and 0.00035, the spread 0.0010 and 0.0004
    assert 0.0002 < sd < 0.003


def test_the_predictor_never_learns_from_the_test_frames():
    """Trained on a1 = 0.5, tested on a2 = 0.9: the mismatch formula, not the test's optimum."""
    from e2e.offline import evaluate

    a1, a2, lag, n_train = 0.5, 0.9, 2, 6000
    w = np.concatenate([ar1(n_train, a1, seed=1), ar1(20000, a2, seed=2)])
    res = evaluate(pol_of(w), predictor(order=1, lag=lag, training_frames=n_train)).summary
    assert res["first_test_frame"] == n_train and res["train_frames"] == n_train
    hold, pred = 2 * (1 - a2 ** lag), 1 - 2 * (a1 * a2) ** lag + a1 ** (2 * lag)
    assert res["gain"] == pytest.approx(np.sqrt(hold / pred), rel=0.02)  # 0.760; trained on a2: 1.051
    assert res["gain"] < 0.85


def test_the_bands_add_up_to_the_total():
    from e2e.offline import evaluate

    res = evaluate(pol_of(ar1(12000, 0.7)), predictor(order=2, training_frames=4000)).summary
    m, n = 16, res["test_frames"]
    for err in ("rms_hold_nm", "rms_pred_nm"):
        temporal = sum(r[err] ** 2 for r in res["temporal_bands"])
        assert temporal == pytest.approx(res[err] ** 2, rel=0.03)  # Hann-windowed periodograms
        spatial = sum(r[err] ** 2 for r in res["spatial_bands"])
        assert spatial < res[err] ** 2  # k = 0 (the mean over the grid) is in no band
        assert spatial > 0.8 * res[err] ** 2  # 16 independent actuators: 1/16 of it is the mean
    assert res["spatial_bands"][0]["lo_lod"] == 0.0 and len(res["spatial_bands"]) >= 2
    assert n > 0 and m == res["actuators"]


def test_too_few_test_frames_and_decimated_pol_are_one_sentence():
    from e2e.offline import evaluate

    with pytest.raises(PipelineInputError, match="leaves .* to test on"):
        evaluate(pol_of(ar1(4100, 0.5)), predictor(order=2, training_frames=4000))
    pol = pol_of(ar1(9000, 0.5))
    pol.decimation = 2
    with pytest.raises(PipelineInputError, match="every loop frame"):
        evaluate(pol, predictor(order=2, training_frames=4000))


def test_pwfc_predict_writes_predict_json_and_checks_its_inputs_first(tmp_path, capsys):
    from e2e.cli import main

    np.save(tmp_path / "pol.npy", (ar1(6000, 0.6) * 0.6e-6).astype(np.float32))
    np.save(tmp_path / "layout.npy", LAYOUT)
    base = ["predict", str(tmp_path / "pol.npy"), "--set", "predictor.training_frames=3000", "--set",
            "predictor.order=2"]
    plain = ["--frame-rate-hz", "1000", "--actuators", str(tmp_path / "layout.npy"), "--units", "m"]
    assert main(base + ["--out", str(tmp_path / "bad")] + plain[2:]) == 2  # no frame rate
    assert "frame rate" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(base + ["--out", str(tmp_path / "bad")] + plain + ["--set", "predictor.kind='integrator'"]) == 2
    assert "predictor.kind" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(base + ["--out", str(tmp_path / "ok")] + plain) == 0
    out = json.loads((tmp_path / "ok" / "predict.json").read_text())
    for key in ("rms_hold_nm", "rms_pred_nm", "gain", "gain_lo", "gain_hi", "train_frames", "test_frames",
                "spatial_bands", "temporal_bands"):
        assert key in out
    assert out["gain_lo"] < out["gain"] < out["gain_hi"] and out["train_frames"] == 3000
    assert (tmp_path / "ok" / "predict_psd.png").is_file()
    assert "gain" in capsys.readouterr().out


def test_the_errors_are_the_keck_filter_tools_explicit_least_squares():
    """The Keck tool's way (explicit D and P, one solve, the test frames' D times the filter)
    gives the same two RMS errors: ours is its batch solution, evaluated on the same frames."""
    from e2e.control import regressors as reg
    from e2e.offline import evaluate

    w = ar1(5000, 0.9, seed=4) + 0.3 * np.roll(ar1(5000, 0.6, seed=6), 1, axis=1)  # correlated actuators
    res = evaluate(pol_of(w), predictor(order=3, lag=2, alpha=0.5, training_frames=2500)).summary
    train, test = w[:2500], w[2500:]
    d_t, p_t = reg.history_matrix(train, 3, 2), reg.target_matrix(train, 3, 2)
    gram = d_t.T @ d_t
    gram.flat[::gram.shape[0] + 1] += 0.5 * np.mean(train ** 2)
    filt = np.linalg.solve(gram, d_t.T @ p_t).T
    p_test = reg.target_matrix(test, 3, 2)
    hold = p_test - test[2:2 + len(p_test)]
    pred = p_test - reg.history_matrix(test, 3, 2) @ filt.T
    assert res["test_frames"] == len(p_test)
    assert res["rms_hold_nm"] == pytest.approx(600 * np.sqrt(np.mean(hold ** 2)), rel=1e-6)
    assert res["rms_pred_nm"] == pytest.approx(600 * np.sqrt(np.mean(pred ** 2)), rel=1e-6)


@pytest.mark.slow
def test_the_jackknife_interval_covers_the_spread_between_test_stretches_of_a_simulated_sky(tmp_path):
    """On the simulator's own POL (the tiny system, default sky, 24 s): one EOF trained on the
    first 4000 frames, tested on 8 disjoint stretches of 2500 frames. If the claimed sd of each
    stretch's ln gain is right, Q = sum (ln g_i - mean)^2 / sd_i^2 follows chi-square with 7 dof;
    sds half as large as the truth give Q ~ 28, twice as large Q ~ 1.75 (the 0.1 % tails: 0.60
    and 24.3). Measured: Q = 9.3, gains 0.97-1.00 (4 s of training, order 4), sd 0.010-0.016; with
    the sd halved on purpose the test fails."""
    from scipy import stats

    import e2e
    from conftest import tiny_dict
    from e2e.config import config_from_dict
    from e2e.offline import evaluate
    from pipelines.pol_input import read_pol

    cfg = config_from_dict(tiny_dict())
    e2e.simulate(cfg, seconds=24.0).telemetry.write(tmp_path / "telemetry.fits")
    pol = read_pol(tmp_path / "telemetry.fits")
    ctrl = predictor(order=4, training_frames=4000)
    logs, sds = [], []
    for i in range(8):
        part = PolTelemetry(np.concatenate([pol.pol_m[:4000], pol.pol_m[4000 + 2500 * i:4000 + 2500 * (i + 1)]]),
                            pol.frame_rate_hz, 1, pol.actuator_ij, pol.actuators_across, pol.pitch_m, pol.lag_frames,
                            "telemetry", "stretch")
        s = evaluate(part, ctrl).summary
        logs.append(np.log(s["gain"]))
        sds.append(np.log(s["gain_hi"] / s["gain"]))
    logs, sds = np.array(logs), np.array(sds)
    q = float(np.sum((logs - np.average(logs, weights=sds ** -2)) ** 2 / sds ** 2))
    assert stats.chi2.ppf(0.001, 7) < q < stats.chi2.ppf(0.999, 7), (q, np.exp(logs), sds)
    print(f"Q = {q:.2f} (7 dof), gains {np.round(np.exp(logs), 3)}, sd {np.round(sds, 4)}")


def test_the_predictor_of_a_campaign_config_is_its_shared_predictor(tmp_path):
    from pathlib import Path

    from e2e.api import predictor_config
    from e2e.config import ConfigError

    root = Path(__file__).resolve().parents[1] / "configs"
    ctrl = predictor_config(root / "quickstart.toml", ["predictor.order=4"], actuators_across=21)
    assert (ctrl.kind, ctrl.order, ctrl.training_frames, ctrl.lag) == ("eof", 4, 17500, 2.0)
    with pytest.raises(ConfigError, match="no \\[predictor\\]"):
        predictor_config(_integrator_only(tmp_path), actuators_across=21)


def _integrator_only(folder):
    path = folder / "integrator.toml"
    path.write_text("[controller]\ngain = 0.4\n")
    return path
