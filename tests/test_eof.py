"""Known-answer tests of the regressors and of the EOF batch predictor (Eqs. 2-4)."""
import numpy as np
import pytest

from e2e.control import eof, regressors as reg
from conftest import frozen_flow, random_walk_series
from e2e.actuators import controlled_actuators


# --------------------------------------------------------------------------- synthetic data
def ar2_process(rng, n_frames, m):
    """Stable vector AR(2) ``w(t) = A1 w(t-1) + A2 w(t-2) + e(t)``, ``e`` unit white noise."""
    q1 = np.linalg.qr(rng.standard_normal((m, m)))[0]
    a1 = 0.9 * q1 @ np.diag(rng.uniform(0.3, 0.9, m)) @ q1.T + 0.1 * rng.standard_normal((m, m))
    a2 = -0.3 * np.eye(m) + 0.1 * rng.standard_normal((m, m))
    companion = np.block([[a1, a2], [np.eye(m), np.zeros((m, m))]])
    assert np.abs(np.linalg.eigvals(companion)).max() < 0.97  # stationary
    return simulate_ar2(a1, a2, n_frames, rng), a1, a2


def simulate_ar2(a1, a2, n_frames, rng, burn_in=200):
    w = np.zeros((n_frames + burn_in, len(a1)))
    noise = rng.standard_normal(w.shape)
    for t in range(2, len(w)):
        w[t] = a1 @ w[t - 1] + a2 @ w[t - 2] + noise[t]
    return w[burn_in:]


def rel_err(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


# --------------------------------------------------------------------------- regressors
def test_history_vector_is_eq3_order():
    history = np.arange(12.0).reshape(3, 4)  # rows t-2, t-1, t (most recent last)
    np.testing.assert_array_equal(reg.history_vector(history), np.r_[history[2], history[1], history[0]])
    w = np.arange(40.0).reshape(10, 4)
    d_t = reg.history_matrix(w, order=3, lag=1)
    assert d_t.shape == (10 - 3 + 1 - 1, 12)
    np.testing.assert_array_equal(d_t[0], reg.history_vector(w[0:3]))
    np.testing.assert_array_equal(d_t[-1], reg.history_vector(w[-4:-1]))


def test_fractional_lag_targets_interpolate():
    w = np.cumsum(np.ones((6, 2)), axis=0) ** 2  # non-linear in time
    out = reg.targets(w, 1.7)
    np.testing.assert_allclose(out[:4], 0.3 * w[1:5] + 0.7 * w[2:6])
    assert np.all(np.isnan(out[4:]))
    np.testing.assert_array_equal(reg.targets(w, 2.0)[:4], w[2:])


def test_neighbourhoods_and_padding():
    ij = controlled_actuators(5, 2.3)
    nb = reg.neighbourhoods(ij, 3)
    assert nb.shape == (len(ij), 9)
    np.testing.assert_array_equal(nb[:, 4], np.arange(len(ij)))  # centre is the actuator itself
    for i in range(len(ij)):
        for q, (di, dj) in enumerate([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]):
            target = ij[i] + (di, dj)
            match = np.nonzero((ij == target).all(1))[0]
            assert nb[i, q] == (match[0] if len(match) else reg.PADDED)
    assert (nb == reg.PADDED).any()  # the edge actuators have padded neighbours
    history_rev = np.random.default_rng(0).standard_normal((2, len(ij)))  # [w(t), w(t-1)]
    local = reg.local_histories(history_rev, nb).reshape(len(ij), 2, 9)
    for k in range(2):
        np.testing.assert_array_equal(local[:, k], np.where(nb == reg.PADDED, 0.0, history_rev[k][nb]))


# --------------------------------------------------------------------------- lagged covariances
@pytest.mark.parametrize("n_frames, n_lags, fft_length", [(997, 6, 30), (1000, 1, 16), (60, 5, 64), (9, 4, 12), (500, 11, None)])
def test_lagged_covariances_equal_explicit_sums(n_frames, n_lags, fft_length):
    rng = np.random.default_rng(1)
    w = random_walk_series(rng, n_frames, 7)
    cov = eof.lagged_covariances(w, n_lags, fft_length)
    for k in range(n_lags):
        explicit = sum(np.outer(w[u], w[u - k]) for u in range(k, n_frames))
        np.testing.assert_allclose(cov[k], explicit, rtol=0, atol=1e-10 * np.abs(explicit).max())


# --------------------------------------------------------------------------- EOF, known answers
def test_ar2_coefficients_recovered_and_beat_persistence():
    """Order 2, lag 1 on a vector AR(2): F = [A1, A2] within 5 standard errors.

    The OLS standard error of every coefficient in row i is sqrt(s_i^2 diag((D D^T)^-1)), with
    s_i^2 the residual variance; 5 sigma over 2 m^2 = 72 coefficients leaves a false-failure
    probability below 1e-4. We also check the tolerance is small against the coefficients."""
    rng = np.random.default_rng(7)
    m, n_frames = 6, 20000
    w, a1, a2 = ar2_process(rng, n_frames, m)
    pred = eof.EOFPredictor(order=2, alpha=0.0, lag=1).fit(w)
    d_t = reg.history_matrix(w, 2, 1)
    resid = reg.target_matrix(w, 2, 1) - d_t @ pred.filters.T
    se = np.sqrt(resid.var(0)[:, None] * np.diag(np.linalg.inv(d_t.T @ d_t))[None, :])
    assert se.max() < 0.02
    truth = np.concatenate([a1, a2], axis=1)
    assert np.all(np.abs(pred.filters - truth) < 5 * se)
    # Optimal one-step error is the innovation variance (1); persistence is much worse.
    test = simulate_ar2(a1, a2, 5000, rng)  # fresh data of the same process
    target = reg.targets(test, 1)
    mse = np.nanmean((pred.predict_series(test) - target) ** 2)
    mse_persistence = np.nanmean((test - target) ** 2)
    assert mse < 1.05  # sampling scatter of the MSE over 30000 samples is ~1 %
    assert mse < 0.6 * mse_persistence


def test_ar2_two_step_prediction():
    """Lag 2 on AR(2): w(t+2) = (A1^2 + A2) w(t) + A1 A2 w(t-1) + noise (MA(1) residual, so 8 s.e.)."""
    rng = np.random.default_rng(11)
    w, a1, a2 = ar2_process(rng, 20000, 4)
    pred = eof.EOFPredictor(order=2, alpha=0.0, lag=2).fit(w)
    d_t = reg.history_matrix(w, 2, 2)
    resid = reg.target_matrix(w, 2, 2) - d_t @ pred.filters.T
    se = np.sqrt(resid.var(0)[:, None] * np.diag(np.linalg.inv(d_t.T @ d_t))[None, :])
    truth = np.concatenate([a1 @ a1 + a2, a1 @ a2], axis=1)
    assert np.all(np.abs(pred.filters - truth) < 8 * se)


@pytest.mark.parametrize(
    "order, lag, alpha, fft_length",
    [(1, 1.0, 0.0, None), (1, 1.0, 0.0, 16), (1, 0.5, 0.1, 20), (3, 1.7, 0.01, 24), (3, 1.7, 0.01, None),
     (2, 0.0, 0.0, 18), (4, 2.0, 1.0, 30), (5, 1.2, 0.0, 40)],
)
def test_fast_path_equals_direct_solve(order, lag, alpha, fft_length):
    rng = np.random.default_rng(2)
    w = random_walk_series(rng, 1500, 12).astype(np.float32)  # float32 input is promoted
    fast = eof.EOFPredictor(order, alpha, lag).fit(w, fft_length=fft_length)
    direct = eof.direct_filter(w, order, lag, alpha)
    assert fast.filters.shape == (12, order * 12)
    assert rel_err(fast.filters, direct) < 1e-6


@pytest.mark.parametrize("order, lag, alpha", [(2, 1.5, 0.0), (3, 1.0, 0.05)])
def test_per_actuator_equals_direct_least_squares(order, lag, alpha):
    rng = np.random.default_rng(4)
    ij = controlled_actuators(5, 2.3)
    m = len(ij)
    w = random_walk_series(rng, 1200, m)
    pred = eof.EOFPredictor(order, alpha, lag, spatial_order=3, actuator_ij=ij).fit(w, fft_length=24)
    nb = reg.neighbourhoods(ij, 3)
    d_t = reg.history_matrix(w, order, lag).reshape(-1, order, m)
    y = reg.target_matrix(w, order, lag)
    for i in range(m):
        valid = nb[i] != reg.PADDED
        x = d_t[:, :, nb[i][valid]].reshape(len(d_t), -1)  # only existing neighbours
        a = np.vstack([x, np.sqrt(alpha) * np.eye(x.shape[1])])
        b = np.r_[y[:, i], np.zeros(x.shape[1])]
        coef = np.linalg.lstsq(a, b, rcond=None)[0]
        expected = np.zeros((order, nb.shape[1]))
        expected[:, valid] = coef.reshape(order, -1)
        np.testing.assert_allclose(pred.filters[i], expected.ravel(), rtol=0, atol=1e-8 * np.abs(coef).max())
    # the local filters, written densely, give the same predictions
    dense = reg.local_to_dense(pred.filters, nb, order)
    history = w[-order:]
    np.testing.assert_allclose(pred.predict(history), dense @ reg.history_vector(history), rtol=1e-12)


def test_predict_matches_predict_series():
    rng = np.random.default_rng(5)
    ij = controlled_actuators(5, 2.3)
    w = random_walk_series(rng, 400, len(ij))
    for s in (0, 3):
        pred = eof.EOFPredictor(3, 0.1, 1.7, spatial_order=s, actuator_ij=ij).fit(w)
        series = pred.predict_series(w)
        assert np.all(np.isnan(series[:2]))
        for t in (2, 100, 399):
            np.testing.assert_allclose(series[t], pred.predict(w[t - 2:t + 1]), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("spatial_order, lag", [(0, 1.0), (0, 1.7), (3, 1.0), (3, 1.7)])
def test_frozen_flow_prediction_beats_persistence(spatial_order, lag):
    """One frozen layer moving 0.37, 0.21 pitch per frame: the prediction error power is at least
    10 times below the 'no prediction' error (measured about 40 to 70 times below)."""
    rng = np.random.default_rng(3)
    ij = controlled_actuators(7, 3.2)
    w = frozen_flow(ij, 2500, (0.37, 0.21), rng)
    train, test = w[:2000], w[2000:]
    pred = eof.EOFPredictor(2, 1e-3, lag, spatial_order=spatial_order, actuator_ij=ij).fit(train)
    target = reg.targets(test, lag)
    mse = np.nanmean((pred.predict_series(test) - target) ** 2)
    mse_persistence = np.nanmean((test - target) ** 2)
    assert mse < 0.1 * mse_persistence


# --------------------------------------------------------------------------- bad settings
def _one_sentence(excinfo):
    msg = str(excinfo.value)
    assert "\n" not in msg and msg.endswith(".") and msg.count(". ") == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(order=0, alpha=0.1, lag=1), "temporal order"),
        (dict(order=2.5, alpha=0.1, lag=1), "temporal order"),
        (dict(order=2, alpha=-1e-3, lag=1), "alpha"),
        (dict(order=2, alpha=0.1, lag=-0.5), "lag"),
        (dict(order=2, alpha=0.1, lag=float("nan")), "lag"),
        (dict(order=2, alpha=0.1, lag=1, spatial_order=2), "spatial order"),
        (dict(order=2, alpha=0.1, lag=1, spatial_order=-1), "spatial order"),
        (dict(order=2, alpha=0.1, lag=1, spatial_order=3), "actuator_ij"),
    ],
)
def test_bad_settings_raise_one_sentence(kwargs, match):
    with pytest.raises(ValueError, match=match) as excinfo:
        eof.EOFPredictor(**kwargs)
    _one_sentence(excinfo)


def test_bad_data_raise_one_sentence():
    pred = eof.EOFPredictor(order=3, alpha=0.0, lag=1.7)
    with pytest.raises(ValueError, match="too short") as excinfo:
        pred.fit(np.zeros((4, 5)))  # needs 3 + ceil(1.7) = 5 frames
    _one_sentence(excinfo)
    # one training pair is enough with a ridge
    eof.EOFPredictor(order=3, alpha=0.1, lag=1.7).fit(np.random.default_rng(0).standard_normal((5, 2)))
    with pytest.raises(ValueError, match="not positive definite") as excinfo:
        eof.EOFPredictor(order=3, alpha=0.0, lag=1).fit(np.ones((50, 4)))  # rank-deficient
    _one_sentence(excinfo)
    with pytest.raises(ValueError, match="fitted") as excinfo:
        eof.EOFPredictor(order=1, alpha=0.0, lag=1).predict(np.zeros((1, 4)))
    _one_sentence(excinfo)
    with pytest.raises(ValueError, match="history") as excinfo:
        eof.EOFPredictor(2, 0.1, 1).fit(np.random.default_rng(0).standard_normal((50, 4))).predict(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="actuator_ij lists"):
        eof.EOFPredictor(2, 0.1, 1, spatial_order=3, actuator_ij=controlled_actuators(5, 2.3)).fit(np.ones((50, 4)))


def test_relative_alpha_follows_the_data_scale(rng):
    """``relative_alpha``: the ridge is alpha x mean(w^2), so scaling the POL by 10 (a stronger
    seeing) leaves the filter unchanged, where an absolute alpha regularises it 100x less; and it
    equals the absolute ridge alpha x mean(w^2)."""
    w = random_walk_series(rng, 400, 6)
    rel = [eof.EOFPredictor(3, 50.0, 1.0, relative_alpha=True).fit(s * w).filters for s in (1.0, 10.0)]
    np.testing.assert_allclose(rel[1], rel[0], rtol=1e-9, atol=1e-12)
    absolute = [eof.EOFPredictor(3, 50.0, 1.0).fit(s * w).filters for s in (1.0, 10.0)]
    assert rel_err(absolute[1], absolute[0]) > 1e-3
    same = eof.EOFPredictor(3, 50.0 * float(np.mean(w * w)), 1.0).fit(w).filters
    np.testing.assert_allclose(rel[0], same, rtol=1e-9, atol=1e-12)
