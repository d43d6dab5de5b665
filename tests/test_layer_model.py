"""The forward model of a translating layer's POL modes (pipelines.layer_model), with known
answers: the simulated atmosphere sampled at the actuators (test_frozen_flow's 21 x 21 grid),
whose layers are known.

- one frozen layer's counted power, predicted by the model (no fitted number);
- the quickstart's sky (KAON 303, winds doubled), pure frozen flow: the 58 m/s layers found only
  with the speed-wide score; the winds refined back to the truth, which the wind-peak search
  misses by up to 1.5 m/s; the layers' Cn2 shares (the boiling time: tests/test_boiling.py)."""
from __future__ import annotations

import numpy as np
import pytest

from e2e.atmosphere import layer_specs
from e2e.config import AtmosphereConfig
from pipelines import frozen_flow
from pipelines import layer_model as lm
from pipelines.frozen_flow import find_frozen_flow
from test_frozen_flow import N, ONE_LAYER, PITCH, RATE, actuators, found, sampled_sky

IJ = actuators()[1]
KAON_FROZEN = AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=1.0)


@pytest.fixture(scope="module")
def model():
    return lm.LayerModel(IJ, N, PITCH, 20.0)


@pytest.fixture(scope="module")
def kaon_frozen():
    sky = sampled_sky(KAON_FROZEN, 12.0)
    return sky, find_frozen_flow(sky, IJ, N, PITCH, RATE)


@pytest.fixture(scope="module")
def refined(kaon_frozen, model):
    """The winds found in the frozen KAON sky, refined against the model."""
    sky, result = kaon_frozen
    first = [(x["vx_mps"], x["vy_mps"]) for x in result.layers]
    return lm.refine_winds(model, correlations(sky, "REFINE_LAGS_S"), lags("REFINE_LAGS_S") / RATE, first)


def lags(name: str) -> np.ndarray:
    return lm.lags_in_frames(getattr(lm, name), RATE)


def correlations(sky, name: str) -> np.ndarray:
    return lm.mode_correlations(lm.mode_coefficients(sky, IJ, N, PITCH), lags(name))


def true_layer(v, tolerance_mps: float, tolerance_deg: float):
    """The KAON 303 layer (winds doubled) within the tolerances of velocity ``v``, or None."""
    speed, direction = np.hypot(*v), np.degrees(np.arctan2(v[1], v[0])) % 360
    for spec in layer_specs(KAON_FROZEN):
        gap = abs(direction - spec.direction_deg) % 360
        if abs(speed - spec.speed_mps) < tolerance_mps and min(gap, 360 - gap) < tolerance_deg:
            return spec
    return None


def test_one_frozen_layers_counted_power_is_the_models(model):
    """20 m/s towards 30 deg, pure frozen flow: the search counts 0.848 of the modes' power in its
    peaks (the rest in the modes whose peak is not resolved from 0 Hz, and beyond the counted
    window); the model, with no number fitted, predicts 0.843 (within 2 %). Without the taper's
    mixing (each mode's power all at its own -k_m.v) it would predict 0.886, 4.5 % too many."""
    layer = found(ONE_LAYER).layers[0]
    predicted = lm.counted_matrix(model, [(layer["vx_mps"], layer["vy_mps"])], RATE / 2048, 2048, N * PITCH)[0, 0]
    assert predicted == pytest.approx(layer["power_fraction"], rel=0.02)


def test_fast_layers_are_found_with_the_speed_wide_score(kaon_frozen, monkeypatch):
    """The 58 m/s layers of 11 % and 10 % of the Cn2 (towards 327.5 and 52.5 deg) spread their peaks
    over +-5 Hz: scored over the speed's share of the taper's lobe (SCORE_SPREAD) both are found,
    within 2 m/s and 3 deg before refinement; scored over +-3 bins (1.5 Hz) alone, one is missed
    here, and both in the loop's POL of the same sky (bench/results/offline_predict_resim.json)."""
    sky, found = kaon_frozen
    fast = lambda result: sum(1 for x in result.layers if x["speed_mps"] > 50
                              and true_layer((x["vx_mps"], x["vy_mps"]), 2.0, 3.0) is not None)
    assert fast(found) == 2
    monkeypatch.setattr(frozen_flow, "SCORE_SPREAD", 0.0)
    assert fast(find_frozen_flow(sky, IJ, N, PITCH, RATE)) < 2


def test_the_winds_are_refined_back_to_the_truth(kaon_frozen, refined):
    """The search finds the 13.4 m/s ground layer at 12.75 m/s and the 58 m/s layers at 59-59.5
    (the taper mixes slower-turning spatial frequencies into each peak); refined against the
    model, every layer of at least 10 % of the Cn2 comes back within 0.6 m/s and 2.5 deg
    (measured: 0.07-0.36 m/s, 0.1-1.9 deg)."""
    first = kaon_frozen[1].layers[0]
    assert true_layer((first["vx_mps"], first["vy_mps"]), 0.6, 2.5) is None  # the ground layer, as found, is too slow
    strong = [s for s in layer_specs(KAON_FROZEN) if s.cn2_fraction >= 0.1]
    truths = [true_layer(v, 0.6, 2.5) for v in refined]
    assert all(s in truths for s in strong), (refined, strong)


def test_the_layers_cn2_shares(kaon_frozen, model, refined):
    """Each layer's share of the power, fitted to the modes' correlations at 2-200 ms and
    normalised over the layers found, against its Cn2 share normalised the same way: within 0.04
    for each (measured: 0.01-0.03 high; the 190 and 105 deg layers, 4.6 and 2.7 %, are not found,
    and their power goes to the others)."""
    shares = lm.layer_shares(model, correlations(kaon_frozen[0], "FRACTION_LAGS_S"), lags("FRACTION_LAGS_S") / RATE,
                             refined)
    truth = [true_layer(v, 1.0, 3.0) for v in refined]
    assert all(t is not None for t in truth)
    true_shares = np.array([t.cn2_fraction for t in truth])
    assert np.allclose(shares / shares.sum(), true_shares / true_shares.sum(), atol=0.04)
