"""What the sky allows a predictor (e2e.predictability) against the simulated sky and its limits."""
import numpy as np
import pytest

from e2e.atmosphere import Atmosphere
from e2e.config import AtmosphereConfig
from e2e.predictability import perfect_predictor_bound, ring_errors

D_M, CUTOFF = 10.95, 0.5 / 0.56


def ring_power(opd: np.ndarray, width_m: float, low_lod: float, high_lod: float) -> float:
    """Power of ``opd`` (Hann window) in the ring low-high lambda/D of the 10.95 m pupil."""
    n = opd.shape[0]
    w = np.hanning(n)
    f = np.fft.fftfreq(n, width_m / n) * D_M
    r = np.hypot(f[:, None], f[None, :])
    return float(np.sum(np.abs(np.fft.fft2(opd * np.outer(w, w)))[(r >= low_lod) & (r < high_lod)] ** 2))


@pytest.mark.parametrize("evolution, frozen", [("slow", 0.3), ("wind_matched_ar1", 0.3), ("slow", 1.0), ("translating", 0.0)])
def test_hold_error_matches_the_simulated_sky(evolution, frozen):
    """The hold error over 2 ms relative to the phase variance, per ring, as the model computes it
    and as the Atmosphere gives it (KAON 303, winds doubled, a 21.9 m field so that the window's
    leakage stays below the ring's width; measured within 4 % at 5 and 7 lambda/D, 14 % low at
    3 lambda/D where the leakage of the steeper spectrum below the ring dominates)."""
    cfg = AtmosphereConfig(wind_speed_scale=2.0, evolution=evolution, frozen_fraction=frozen)
    n, width = 128, 2 * D_M
    atm = Atmosphere(cfg, n, width, np.random.default_rng(3), control_limit_per_m=CUTOFF)
    seps = (5, 7)
    num, den = np.zeros(2), np.zeros(2)
    for t in np.arange(0.0, 20.0, 0.2):
        a, b = atm.opd_m(t), atm.opd_m(t + 0.002)
        for i, s in enumerate(seps):
            num[i] += ring_power(b - a, width, s - 0.5, s + 0.5)
            den[i] += ring_power(a, width, s - 0.5, s + 0.5)
    e = ring_errors(cfg, D_M, CUTOFF, 0.002, seps)
    np.testing.assert_allclose(num / den, e["hold"] / e["variance"], rtol=0.1)


def test_bound_at_its_limits():
    seps = [3, 5, 9]
    frozen = AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=1.0)
    assert np.all(np.isinf(perfect_predictor_bound(frozen, D_M, CUTOFF, 0.002, seps)))
    # a sky that does not move over the lag: holding is perfect
    still = AtmosphereConfig(frozen_fraction=0.0, evolution="slow", boiling_time_s=1e4)
    np.testing.assert_allclose(perfect_predictor_bound(still, D_M, CUTOFF, 0.002, seps), 1.0, atol=1e-5)
    # translating layers that hardly boil: nearly pure frozen flow, nearly no limit
    moving = AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=0.0, boiling_time_s=1e4)
    assert np.all(perfect_predictor_bound(moving, D_M, CUTOFF, 0.002, seps) > 20)
    assert np.isnan(perfect_predictor_bound(frozen, D_M, CUTOFF, 0.002, [12.0])[0])  # beyond the DM


def test_the_wind_matched_sky_caps_prediction_and_the_slow_sky_does_not():
    """Issue 18's computation on the quickstart's sky (KAON 303 winds doubled, f = 0.3): the
    wind-matched AR(1) lets a perfect predictor cut the temporal error RMS by only 1.20 at
    3 lambda/D; the slow sky by more, and more the slower it boils."""
    old = AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=0.3, evolution="wind_matched_ar1")
    assert perfect_predictor_bound(old, D_M, CUTOFF, 0.0017, [3])[0] == pytest.approx(1.20, abs=0.03)
    bounds = [perfect_predictor_bound(AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=0.3, evolution="slow",
                                                       boiling_time_s=t), D_M, CUTOFF,
                                      0.002, [3])[0] for t in (0.03, 0.3, 3.0)]
    assert bounds[0] < 1.1 < bounds[1] < bounds[2]


def test_summary_reports_the_bound_at_the_predictors_lag():
    from e2e.config import config_from_dict
    from e2e.predictability import bound_summary

    cfg = config_from_dict({"atmosphere": {"wind_speed_scale": 2.0},
                            "predictor": {"kind": "eof", "lag": 2.0, "training_frames": 20_000}})
    out = bound_summary(cfg, D_M)
    assert list(out) == ["2", "3", "4", "5", "7", "9"]
    assert out["3"] == pytest.approx(perfect_predictor_bound(cfg.atmosphere, D_M, 0.5 / cfg.dm.pitch_m, 0.002, [3])[0])
    frozen = config_from_dict({"atmosphere": {"frozen_fraction": 1.0}})
    assert all(v is None for v in bound_summary(frozen, D_M).values())
