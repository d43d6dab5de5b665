"""Frozen flow found in telemetry (pipelines.frozen_flow) on POL-like series of a known sky: the
simulated atmosphere sampled at the actuators (21 x 21, 0.56 m, 349-ish inside the circle)."""
import numpy as np
import pytest

from e2e.atmosphere import Atmosphere
from e2e.config import AtmosphereConfig
from pipelines.errors import PipelineInputError
from pipelines.frozen_flow import find_frozen_flow

N, PITCH, RATE = 21, 0.56, 1000.0


def actuators() -> tuple[np.ndarray, np.ndarray]:
    ii, jj = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    inside = np.hypot(ii - 10, jj - 10) <= 10.6
    return inside, np.column_stack([ii[inside], jj[inside]])


def sampled_sky(cfg: AtmosphereConfig, seconds: float = 10.0, seed: int = 1) -> np.ndarray:
    inside, _ = actuators()
    atm = Atmosphere(cfg, N, N * PITCH, np.random.default_rng(seed), control_limit_per_m=0.5 / PITCH)
    return np.array([atm.opd_m((k + 0.5) / RATE)[inside] for k in range(int(seconds * RATE))])


@pytest.fixture(scope="module")
def frozen_layer():
    cfg = AtmosphereConfig(profile="single", wind_speed_mps=20.0, wind_direction_deg=30.0, frozen_fraction=1.0)
    return find_frozen_flow(sampled_sky(cfg), actuators()[1], N, PITCH, RATE, segment_frames=2048)


def test_one_frozen_layer_is_found_with_its_wind(frozen_layer):
    """20 m/s towards 30 deg: one layer, its velocity within 1 m/s and 3 deg (measured: 19.5 m/s,
    29 deg; the velocity grid is 0.25 m/s, a PSD bin 0.49 Hz is 0.9 m/s at 0.56 cycles/m)."""
    assert len(frozen_layer.layers) == 1
    layer = frozen_layer.layers[0]
    assert layer["speed_mps"] == pytest.approx(20.0, abs=1.0)
    assert layer["direction_deg"] == pytest.approx(30.0, abs=3.0)
    assert frozen_layer.share > 0.5  # measured 0.57: the unresolved low-k modes (|k.v| < 2 Hz) hold the rest


def test_a_partly_frozen_layer_shows_a_smaller_share(frozen_layer):
    cfg = AtmosphereConfig(profile="single", wind_speed_mps=20.0, wind_direction_deg=30.0, frozen_fraction=0.3)
    found = find_frozen_flow(sampled_sky(cfg), actuators()[1], N, PITCH, RATE, segment_frames=2048)
    assert len(found.layers) >= 1 and found.layers[0]["speed_mps"] == pytest.approx(20.0, abs=1.0)
    assert 0.05 < found.share < 0.5 * frozen_layer.share  # measured 0.11 against 0.57


def test_no_frozen_flow_no_layer():
    found = find_frozen_flow(sampled_sky(AtmosphereConfig(frozen_fraction=0.0, boiling_time_s=0.1)),
                             actuators()[1], N, PITCH, RATE, segment_frames=2048)
    assert found.layers == [] and found.share == 0.0


def test_bad_telemetry_is_one_sentence():
    ij = actuators()[1]
    with pytest.raises(PipelineInputError, match="frames x"):
        find_frozen_flow(np.zeros((5000, 3)), ij, N, PITCH, RATE)
    with pytest.raises(PipelineInputError, match="at least"):
        find_frozen_flow(np.zeros((100, len(ij))), ij, N, PITCH, RATE)
    bad = np.zeros((5000, len(ij)))
    bad[3, 4] = np.nan
    with pytest.raises(PipelineInputError, match="non-finite"):
        find_frozen_flow(bad, ij, N, PITCH, RATE, segment_frames=512)
