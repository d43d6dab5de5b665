"""The layers the wind-peak search missed (pipelines.missed_layers), with known answers: the
quickstart's sky (KAON 303, winds doubled, boiling over 1 s) sampled at Keck's actuators, 10 s.

``find_frozen_flow`` finds five of its seven layers there, as it does in the loop's POL: the two
58 m/s layers to 190 and 105 deg (4.6 % and 2.7 % of the Cn2) are cleared with the stronger
layers' peaks. Against two runs of a sky that holds only the five found (other seeds), the
search must find those two and no other; a third run of that five-layer sky searched so, nothing."""
from __future__ import annotations

import numpy as np
import pytest

from e2e.config import AtmosphereConfig
from test_frozen_flow import N, PITCH, RATE, actuators, sampled_sky

SECONDS = 10.0
DEFAULT_SKY = AtmosphereConfig(wind_speed_scale=2.0)


def residual(sky):
    from pipelines.missed_layers import Residual

    return Residual(sky, actuators()[1], N, PITCH, RATE, 20.0)


@pytest.fixture(scope="module")
def found():
    """(the five found layers' winds (m/s, refined), the sky of only those five (their shares
    measured), the original's Residual)."""
    from pipelines.frozen_flow import find_frozen_flow
    from pipelines.layer_model import LayerModel, mode_coefficients
    from pipelines.sky_estimate import _model_layers

    ij = actuators()[1]
    sky = sampled_sky(DEFAULT_SKY, SECONDS)
    first = find_frozen_flow(sky, ij, N, PITCH, RATE)
    layers = _model_layers(mode_coefficients(sky, ij, N, PITCH), LayerModel(ij, N, PITCH, 20.0), RATE, first.layers)
    assert len(layers) == 5, layers
    five = AtmosphereConfig(profile="custom", layers=[
        {key: lay[key] for key in ("cn2_fraction", "speed_mps", "direction_deg")} for lay in layers])
    return [np.array([lay["vx_mps"], lay["vy_mps"]]) for lay in layers], five, residual(sky)


@pytest.fixture(scope="module")
def runs(found):
    """The five-layer sky's Residual on seeds 2, 3 and 4."""
    return {seed: residual(sampled_sky(found[1], SECONDS, seed=seed)) for seed in (2, 3, 4)}


def test_the_layers_the_search_cleared_are_found(found, runs):
    """58 m/s to 190 deg (4.6 % of the Cn2) within 1 m/s and 3 deg (measured 58.55 m/s, 188.9
    deg, score 10.0 for a threshold of 5.5), and 58 m/s to 105 deg (2.7 %) within 2.5 m/s and
    5 deg (55.9 m/s, 100.8 deg, score 5.75); nothing else."""
    from pipelines.missed_layers import find_missed_layers

    winds, _, original = found
    missed = find_missed_layers(original, [runs[2], runs[3]], winds)  # two runs, as pwfc sky-loop's
    got = sorted((x["speed_mps"], x["direction_deg"]) for x in missed.layers)
    assert len(got) == 2, missed.layers
    assert got[0][1] == pytest.approx(105.0, abs=5.0) and got[0][0] == pytest.approx(58.0, abs=2.5)
    assert got[1][1] == pytest.approx(190.0, abs=3.0) and got[1][0] == pytest.approx(58.0, abs=1.0)
    assert missed.best_remaining < missed.threshold


def test_a_sky_of_only_the_found_layers_gives_none(found, runs):
    """The null on the simulator's own data: the five-layer sky (seed 4) searched against two runs
    of it (seeds 2 and 3) adds no layer."""
    from pipelines.missed_layers import find_missed_layers

    missed = find_missed_layers(runs[4], [runs[2], runs[3]], found[0])
    assert missed.layers == [], missed.layers
    assert missed.best_remaining < missed.threshold


def test_the_threshold_holds_its_false_alarm_rate_on_noise():
    """The null's p < 0.05 per search, where the truth is known to be nothing: 100 draws of white
    noise (a 6 x 6 grid at 0.3 m, 2048 frames in segments of 256), each searched with two winds
    given against two runs of noise. 1 to 10 alarms (binomial, p = 0.05: 5 expected; outside
    at 1.7 %); measured 6. A null that left the runs' noise out (a lower threshold) gives 15."""
    from pipelines.missed_layers import Residual, find_missed_layers

    rng = np.random.default_rng(11)
    ij = np.argwhere(np.ones((6, 6), bool))
    winds = [np.array([5.0, 0.0]), np.array([0.0, 10.0])]

    def noise():
        return Residual(rng.standard_normal((2048, len(ij))), ij, 6, 0.3, 1000.0, 20.0, segment_frames=256)

    alarms = sum(bool(find_missed_layers(noise(), [noise(), noise()], winds, max_speed_mps=20.0,
                                         max_layers=1, seed=k).layers) for k in range(100))
    assert 1 <= alarms <= 10
