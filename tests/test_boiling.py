"""The boiling rate from the modes' roughness at 1-8 ms (pipelines.boiling), with known answers:
the quickstart's sky (KAON 303, winds doubled, translating and boiling as the simulator's
default) sampled at the actuators (test_frozen_flow's 21 x 21 grid), boiling at a known time,
and pure frozen flow, which boils not at all."""
from __future__ import annotations

import numpy as np
import pytest

from e2e.config import AtmosphereConfig
from pipelines import boiling
from pipelines import layer_model as lm
from test_frozen_flow import N, PITCH, RATE, actuators, sampled_sky

IJ = actuators()[1]
SECONDS = 12.0


@pytest.fixture(scope="module")
def moment():
    model = lm.LayerModel(IJ, N, PITCH, 20.0)
    return boiling.k_moment(model.weights, model.kx_fine, model.ky_fine, PITCH)


def boiling_time_s(cfg: AtmosphereConfig, moment, seed: int = 1) -> tuple[float, float]:
    """(boiling time s, the rate's jackknife sd over the rate) of ``cfg``'s sky at the actuators."""
    c = lm.mode_coefficients(sampled_sky(cfg, SECONDS, seed), IJ, N, PITCH)
    rate, sd = boiling.boiling_rate(c, RATE, moment)
    return 1 / rate, sd / rate


def boiling_sky(boiling_s: float) -> AtmosphereConfig:
    return AtmosphereConfig(wind_speed_scale=2.0, boiling_time_s=boiling_s)


def test_the_boiling_time_is_measured(moment):
    """1 s at the DM's cutoff (the default): read within 10 % (measured 1.015 s; the jackknife's
    sd of the rate 6 %). The fit of the correlations' decay at 0.05-0.6 s against frozen layers
    that this replaced read 0.81 s here."""
    tau, _ = boiling_time_s(boiling_sky(1.0), moment)
    assert tau == pytest.approx(1.0, rel=0.1)


def test_frozen_flow_is_read_as_no_boiling(moment):
    """Pure frozen flow of the same winds: a rate below pwfc sky's floor for "none", 1 / (100 s)
    (measured: 1 / (215 s)); the decay fit that this replaced read 0.63 s. Translation at up to
    58 m/s puts nothing in the linear term."""
    from pipelines.sky_estimate import NO_BOILING_RATE_HZ

    tau, _ = boiling_time_s(AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=1.0), moment)
    assert 1 / tau < NO_BOILING_RATE_HZ


def test_the_translation_is_not_read_as_boiling(moment, monkeypatch):
    """The series must hold the translation's tau^2 term: without it, the 1 s sky's translation
    is read as boiling six times too fast (measured 0.16 s)."""
    monkeypatch.setattr(boiling, "SERIES_POWERS", (0, 1, 4))
    tau, _ = boiling_time_s(boiling_sky(1.0), moment)
    assert tau < 0.3


def test_the_boiling_law_is_scaled_by_each_modes_frequency(moment):
    """The rate is per ``(|k| / k_c)^(2/3)``: with every mode given the cutoff's time (no scaling)
    the 1 s sky reads 4.0 s."""
    tau, _ = boiling_time_s(boiling_sky(1.0), np.ones_like(moment))
    assert tau > 2.0


@pytest.mark.slow
@pytest.mark.parametrize("boiling_s, tolerance", [(0.3, 0.1), (3.0, 0.2)])
def test_fast_and_slow_boiling(moment, boiling_s, tolerance):
    """0.3 s within 10 % (measured 0.283 s), 3 s within 20 % (measured 3.46 s: +15 %, where the
    jackknife says 5 %; a slow boiling's linear term is small beside the translation's higher
    orders, the fit's bias at 1 / (215 s) for frozen flow is 1.5 % of it)."""
    tau, sd = boiling_time_s(boiling_sky(boiling_s), moment)
    assert tau == pytest.approx(boiling_s, rel=tolerance)
    assert sd < 0.1


def test_white_noise_adds_a_constant_and_no_boiling(moment):
    """White noise of 5 % of the sky's rms on every actuator (the constant of each mode's
    structure function): the 1 s sky is still read within 10 % (measured 1.006 s)."""
    sky = sampled_sky(boiling_sky(1.0), SECONDS)
    noisy = sky + 0.05 * sky.std() * np.random.default_rng(0).standard_normal(sky.shape)
    rate, _ = boiling.boiling_rate(lm.mode_coefficients(noisy, IJ, N, PITCH), RATE, moment)
    assert 1 / rate == pytest.approx(1.0, rel=0.1)


def test_too_few_lags_are_refused(moment):
    """At 500 Hz the 1-8 ms hold four lags, fewer than the fit's five."""
    with pytest.raises(ValueError, match="needs 5"):
        boiling.boiling_rate(np.zeros((1000, len(moment)), complex), 500.0, moment)
