"""Known-answer tests of the recursive LMMSE predictor (Eqs. 5-7)."""
import numpy as np
import pytest
from scipy import signal

from e2e.control import eof, regressors as reg
from e2e.control.rlmmse import RLMMSEPredictor
from conftest import frozen_flow, random_walk_series
from e2e.actuators import controlled_actuators


IJ = controlled_actuators(5, 2.3)  # 21 actuators, the edge ones with padded neighbours


def batch_solution(w, order, spatial_order, lag, delta, forgetting, ij=IJ, prior=True):
    """Independent batch reference: explicit regressors per training pair, weighted normal equations.

    ``F_i = (lambda^N delta I + sum_s lambda^(N-s) h_s h_s^T)^-1 sum_s lambda^(N-s) h_s w_s``
    (without the prior term when ``prior`` is False)."""
    nb = reg.neighbourhoods(ij, spatial_order)
    k0, frac = int(np.floor(lag)), lag - np.floor(lag)
    lag_ceil = int(np.ceil(lag))
    times = np.arange(order - 1, len(w) - lag_ceil)
    wp = np.concatenate([w, np.zeros((len(w), 1))], axis=1)
    idx = np.where(nb == reg.PADDED, w.shape[1], nb)
    h = np.stack([np.concatenate([wp[t - k][idx] for k in range(order)], axis=1) for t in times])  # (N, m, p)
    y = np.stack([(1 - frac) * w[t + k0] + (frac * w[t + k0 + 1] if frac else 0) for t in times])
    weights = forgetting ** (len(times) - 1 - np.arange(len(times)))
    auto = np.einsum("s,sip,siq->ipq", weights, h, h)
    if prior:
        auto += forgetting ** len(times) * delta * np.eye(h.shape[2])
    else:  # padded regressors: unit diagonal, zero coefficient
        pad = np.tile(nb == reg.PADDED, (1, order))
        auto[np.nonzero(pad)[0], np.nonzero(pad)[1], np.nonzero(pad)[1]] = 1.0
    cross = np.einsum("s,sip,si->ip", weights, h, y)
    return np.linalg.solve(auto, cross[..., None])[..., 0], auto, cross


def feed(predictor, w):
    for frame in w:
        predictor.update(frame)
    return predictor


def rel_err(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


# --------------------------------------------------------------------------- convergence to batch
@pytest.mark.parametrize("order, spatial_order, lag", [(2, 3, 1.0), (3, 3, 1.7), (1, 5, 2.0), (2, 1, 0.4)])
def test_converges_to_batch_lmmse(order, spatial_order, lag):
    """forgetting = 1: after N pairs RLMMSE IS the batch solution with the ridge delta (to rounding),
    and with a tiny delta it equals the unregularised C_hh^-1 c_hw (difference ~ delta ||C_hh^-1||)."""
    w = random_walk_series(np.random.default_rng(0), 900, len(IJ))  # 900 frames: > 100 deferred flushes
    rl = feed(RLMMSEPredictor(order, spatial_order, lag, IJ, delta=0.5), w)
    assert rl.n_updates == 900 - order + 1 - int(np.ceil(lag))
    expected, auto, cross = batch_solution(w, order, spatial_order, lag, 0.5, 1.0)
    assert rel_err(rl.filters, expected) < 1e-9
    assert rel_err(rl.filters_from_covariances(), expected) < 1e-9
    np.testing.assert_allclose(rl.cross_covariance, cross, rtol=1e-12, atol=1e-9)
    inverse = rl.inverse_covariance
    np.testing.assert_array_equal(inverse, inverse.transpose(0, 2, 1))  # exactly symmetric
    assert rel_err(inverse, np.linalg.inv(auto)) < 1e-8
    # delta = 1e-7 V^2: bias ~ delta / (N var w) ~ 1e-10, rounding ~ eps |h|^2 / delta ~ 1e-9
    tiny = feed(RLMMSEPredictor(order, spatial_order, lag, IJ, delta=1e-7), w)
    unregularised, _, _ = batch_solution(w, order, spatial_order, lag, 0.0, 1.0, prior=False)
    assert rel_err(tiny.filters, unregularised) < 1e-7


@pytest.mark.parametrize("forgetting, lag", [(0.97, 1.0), (0.995, 1.7)])
def test_forgetting_equals_weighted_batch(forgetting, lag):
    w = random_walk_series(np.random.default_rng(1), 700, len(IJ))
    rl = feed(RLMMSEPredictor(2, 3, lag, IJ, forgetting=forgetting, delta=0.2), w)
    expected, auto, _ = batch_solution(w, 2, 3, lag, 0.2, forgetting)
    assert rel_err(rl.filters, expected) < 1e-9
    assert rel_err(rl.filters_from_covariances(), expected) < 1e-9
    # the valid (non-padded) part of C_hh^+ is the inverse of the weighted covariance
    valid = np.tile(reg.neighbourhoods(IJ, 3) != reg.PADDED, (1, 2))
    inverse, reference = rl.inverse_covariance, np.linalg.inv(auto)
    for i in range(len(IJ)):
        sel = np.ix_(valid[i], valid[i])
        assert rel_err(inverse[i][sel], reference[i][sel]) < 1e-8


def test_forgetting_tracks_a_change():
    """AR(1) coefficient jumps from 0.9 to -0.5: lambda = 0.98 (memory ~50 frames) follows it, lambda = 1 does not."""
    rng = np.random.default_rng(2)
    ij = controlled_actuators(3, 1.0)  # 5 actuators
    kicks = np.vstack([np.zeros(len(ij)), rng.standard_normal((3999, len(ij)))])
    w = signal.lfilter([1.0], [1.0, -0.9], kicks[:2000], axis=0)
    w = np.vstack([w, signal.lfilter([1.0], [1.0, 0.5], kicks[2000:], axis=0, zi=-0.5 * w[-1:])[0]])
    forget = feed(RLMMSEPredictor(1, 1, 1.0, ij, forgetting=0.98), w)
    keep = feed(RLMMSEPredictor(1, 1, 1.0, ij, forgetting=1.0), w)
    assert np.all(np.abs(forget.filters[:, 0] + 0.5) < 0.25)  # ~50 effective pairs: s.e. ~0.12
    assert np.all(keep.filters[:, 0] > 0.2)  # dominated by the 2000 frames at 0.9


def test_long_run_with_forgetting_stays_finite():
    """lambda = 0.9 over 9000 updates: lambda^-N overflows float64 after ~6700, so the padded
    (never excited) diagonal of C_hh^+ must be held at 1/delta; the filters stay finite and exact."""
    rng = np.random.default_rng(9)
    ij = controlled_actuators(3, 1.0)  # plus shape: every actuator has padded neighbours
    w = rng.standard_normal((9000, len(ij)))
    rl = feed(RLMMSEPredictor(1, 3, 1.0, ij, forgetting=0.9, delta=1.0), w)
    assert np.all(np.isfinite(rl.filters)) and np.all(np.isfinite(rl.predict()))
    expected, _, _ = batch_solution(w[-400:], 1, 3, 1.0, 1.0, 0.9, ij=ij)  # 0.9^400: the rest is forgotten
    assert rel_err(rl.filters, expected) < 1e-9


# --------------------------------------------------------------------------- s1t1 = optimal gain
@pytest.mark.parametrize("lag", [1.0, 2.0, 1.7])
def test_s1t1_is_the_optimal_scalar_gain(lag):
    """s1t1: a_i = <w_i(t+lag) w_i(t)> / <w_i(t)^2> per actuator (one-tap LMMSE), the optimal
    leaky-integrator gain (see the RLMMSEPredictor notes)."""
    rng = np.random.default_rng(3)
    ij = controlled_actuators(5, 2.3)
    phi = np.linspace(-0.6, 0.95, len(ij))  # very different temporal correlation per actuator
    kicks = np.vstack([np.zeros(len(ij)), rng.standard_normal((2999, len(ij)))])
    w = np.column_stack([signal.lfilter([1.0], [1.0, -p], kicks[:, i]) for i, p in enumerate(phi)])
    rl = feed(RLMMSEPredictor(1, 1, lag, ij, delta=1e-7), w)  # bias and rounding ~1e-10, see above
    target = reg.targets(w, lag)
    ok = ~np.isnan(target[:, 0])
    gain = (target[ok] * w[ok]).sum(0) / (w[ok] ** 2).sum(0)
    np.testing.assert_allclose(rl.filters[:, 0], gain, rtol=1e-8, atol=1e-9)
    if lag == 1.0:  # and, statistically, the AR(1) coefficient itself (s.e. ~ 0.02)
        assert np.all(np.abs(rl.filters[:, 0] - phi) < 0.08)


def test_equals_per_actuator_eof_with_alpha_delta():
    """The recursion with lambda = 1 and delta = alpha reproduces the per-actuator batch EOF (Eq. 4)."""
    w = random_walk_series(np.random.default_rng(4), 800, len(IJ))
    rl = feed(RLMMSEPredictor(3, 3, 1.7, IJ, delta=0.3), w)
    batch = eof.EOFPredictor(3, 0.3, 1.7, spatial_order=3, actuator_ij=IJ).fit(w)
    assert rel_err(rl.filters, batch.filters) < 1e-9


# --------------------------------------------------------------------------- regressors and prediction
def test_predict_uses_latest_regressors_and_padding():
    w = random_walk_series(np.random.default_rng(5), 300, len(IJ))
    rl = feed(RLMMSEPredictor(2, 3, 1.0, IJ, forgetting=0.99, delta=0.1), w)
    nb = reg.neighbourhoods(IJ, 3)
    h_now = reg.local_histories(w[-2:][::-1], nb)  # [w(t), w(t-1)] -> (m, p)
    np.testing.assert_allclose(rl.predict(), np.einsum("ip,ip->i", rl.filters, h_now), rtol=1e-12)
    pad = np.tile(nb == reg.PADDED, (1, 2))
    assert np.all(rl.filters[pad] == 0.0)  # padded regressors never get a coefficient
    inverse = rl.inverse_covariance
    for a, c in zip(*np.nonzero(pad)):  # padded row: held at the prior 1/delta, decoupled
        assert inverse[a, c, c] == 1 / 0.1
        assert np.all(np.delete(inverse[a, c], c) == 0)


def test_run_series_and_warm_up():
    w = random_walk_series(np.random.default_rng(6), 50, len(IJ))
    rl = RLMMSEPredictor(3, 1, 2.0, IJ)
    for t in range(4):  # the first pair needs order + ceil(lag) = 5 frames
        rl.update(w[t])
        assert rl.n_updates == 0 and np.all(rl.predict() == 0)
    rl.update(w[4])
    assert rl.n_updates == 1
    online = RLMMSEPredictor(3, 1, 2.0, IJ).run_series(w)
    np.testing.assert_allclose(online[-1], feed(RLMMSEPredictor(3, 1, 2.0, IJ), w).predict())


@pytest.mark.parametrize("lag", [1.0, 1.7])
def test_frozen_flow_prediction_beats_persistence(lag):
    """s3t2 trained online on 2000 frames of one frozen layer: error power at least 10 times below persistence."""
    rng = np.random.default_rng(3)
    ij = controlled_actuators(7, 3.2)
    w = frozen_flow(ij, 2500, (0.37, 0.21), rng)
    rl = feed(RLMMSEPredictor(2, 3, lag, ij, delta=1e-3), w[:2000])
    test = w[2000:]
    online = rl.run_series(test)
    target = reg.targets(test, lag)
    mse = np.nanmean((online - target) ** 2)
    assert mse < 0.1 * np.nanmean((test - target) ** 2)


# --------------------------------------------------------------------------- bad settings
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(order=0), "temporal order"),
        (dict(spatial_order=0), "spatial order"),
        (dict(spatial_order=4), "spatial order"),
        (dict(spatial_order=-3), "spatial order"),
        (dict(lag=-1.0), "lag"),
        (dict(forgetting=0.0), "forgetting"),
        (dict(forgetting=1.01), "forgetting"),
        (dict(forgetting=float("nan")), "forgetting"),
        (dict(delta=0.0), "delta"),
        (dict(actuator_ij=np.array([[0, 0], [0, 0]])), "twice"),
        (dict(actuator_ij=np.zeros((3, 3))), "shape"),
    ],
)
def test_bad_settings_raise_one_sentence(kwargs, match):
    settings = dict(order=2, spatial_order=3, lag=1.0, actuator_ij=IJ) | kwargs
    with pytest.raises(ValueError, match=match) as excinfo:
        RLMMSEPredictor(**settings)
    msg = str(excinfo.value)
    assert "\n" not in msg and msg.endswith(".") and msg.count(". ") == 0


def test_bad_vectors_raise():
    rl = RLMMSEPredictor(2, 3, 1.0, IJ)
    with pytest.raises(ValueError, match="shape"):
        rl.update(np.zeros(len(IJ) + 1))
    with pytest.raises(ValueError, match="NaN"):
        rl.update(np.full(len(IJ), np.nan))
    assert rl.n_frames == 0
