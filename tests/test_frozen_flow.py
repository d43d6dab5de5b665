"""Frozen flow found in telemetry (pipelines.frozen_flow) on POL-like series of a known sky: the
simulated atmosphere sampled at the actuators (21 x 21, 0.56 m, 349 inside the circle), 10 s at
1 kHz, 2048-frame segments. Each sky is drawn, and searched, once per session (several tests, and
test_layer_model, read the same)."""
import functools

import numpy as np
import pytest

from e2e.atmosphere import Atmosphere
from e2e.config import AtmosphereConfig
from pipelines import frozen_flow
from pipelines.errors import PipelineInputError
from pipelines.frozen_flow import find_frozen_flow

N, PITCH, RATE = 21, 0.56, 1000.0


def actuators() -> tuple[np.ndarray, np.ndarray]:
    ii, jj = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    inside = np.hypot(ii - 10, jj - 10) <= 10.6
    return inside, np.column_stack([ii[inside], jj[inside]])


def sampled_sky(cfg: AtmosphereConfig, seconds: float = 10.0, seed: int = 1) -> np.ndarray:
    """The sky of ``cfg`` at the actuators inside the circle, (frames, 349), m; read only."""
    return _sky(cfg.model_dump_json(), seconds, seed)


@functools.cache
def _sky(cfg_json: str, seconds: float, seed: int) -> np.ndarray:
    inside, _ = actuators()
    atm = Atmosphere(AtmosphereConfig.model_validate_json(cfg_json), N, N * PITCH, np.random.default_rng(seed),
                     control_limit_per_m=0.5 / PITCH)
    sky = np.array([atm.opd_m((k + 0.5) / RATE)[inside] for k in range(int(seconds * RATE))])
    sky.flags.writeable = False
    return sky


def found(cfg: AtmosphereConfig):
    """The frozen flow found in the 10 s of ``cfg``'s sky (searched once)."""
    return _found(cfg.model_dump_json())


@functools.cache
def _found(cfg_json: str):
    return find_frozen_flow(_sky(cfg_json, 10.0, 1), actuators()[1], N, PITCH, RATE)


ONE_LAYER = AtmosphereConfig(profile="single", wind_speed_mps=20.0, wind_direction_deg=30.0, frozen_fraction=1.0)
SLOW_SKY = AtmosphereConfig(wind_speed_scale=2.0, frozen_fraction=0.3, evolution="slow")


@pytest.fixture(scope="module")
def frozen_layer():
    return found(ONE_LAYER)


def test_one_frozen_layer_is_found_with_its_wind(frozen_layer):
    """20 m/s towards 30 deg: one layer, its velocity within 1 m/s and 3 deg (measured: 19.9 m/s,
    30 deg; the velocity grid is 0.25 m/s, a PSD bin 0.49 Hz is 0.9 m/s at 0.56 cycles/m), and no
    false layer along its wind."""
    assert len(frozen_layer.layers) == 1
    layer = frozen_layer.layers[0]
    assert layer["speed_mps"] == pytest.approx(20.0, abs=1.0)
    assert layer["direction_deg"] == pytest.approx(30.0, abs=3.0)
    assert 0.7 < frozen_layer.share < 1.0  # measured 0.85: the unresolved low-k modes hold the rest


def test_narrow_peak_counting_leaves_false_layers_along_the_wind(monkeypatch):
    """The reason for APERTURE_SPREAD: counted and cleared over 1.0 / width, the tails of the
    partly frozen layer's peaks are found again as layers along the same wind (measured: two more,
    19.5 m/s at 26 deg and 20.6 m/s at 39 deg, 0.02 of the power each); at 2.5 they are not."""
    partly = ONE_LAYER.model_copy(update={"frozen_fraction": 0.3, "evolution": "slow"})
    assert len(found(partly).layers) == 1
    monkeypatch.setattr(frozen_flow, "APERTURE_SPREAD", 1.0)
    assert len(find_frozen_flow(sampled_sky(partly), actuators()[1], N, PITCH, RATE).layers) > 1


def test_the_threshold_allows_for_the_overlap_of_segments(monkeypatch):
    """The reason for OVERLAP_CORRELATION: the sign-flipped copies' scores scatter less than the
    excess's own by sqrt(1 + 2 rho (K - 1) / K) = 1.14 over K = 8 half-overlapping segments. On
    slow evolution in place with no frozen flow, the excess's scores, in units of the copies'
    scatter, scatter by 1.21 (measured); with the overlap not allowed for, that sky shows a false
    layer (3.9 m/s, score 6.37 against a threshold of 6.13; 6.97 with it)."""
    sky = sampled_sky(AtmosphereConfig(frozen_fraction=0.0, evolution="slow"), seed=2)
    kx, ky, segments = frozen_flow.mode_segments(sky, actuators()[1], N, PITCH, 2048)
    f_step, power = RATE / 2048, segments.mean(axis=0).sum(axis=0)
    excess = frozen_flow.mirror_excess(segments)
    grid = np.arange(-80.0, 80.5, 1.0)
    vx, vy = (a.ravel() for a in np.meshgrid(grid, grid))
    half = frozen_flow.score_half_widths(vx, vy, f_step, N * PITCH)
    plan = frozen_flow.ScorePlan(2048, f_step, kx, ky, vx, vy, half)
    _, scale = frozen_flow._null_scores(excess, power, plan, half, np.random.default_rng(0))
    spread = np.std(plan(excess.mean(axis=0) / power) / scale)
    assert 1.05 < spread < 1.35
    assert find_frozen_flow(sky, actuators()[1], N, PITCH, RATE).layers == []
    monkeypatch.setattr(frozen_flow, "OVERLAP_CORRELATION", 0.0)
    assert len(find_frozen_flow(sky, actuators()[1], N, PITCH, RATE).layers) == 1


def test_a_partly_frozen_layer_shows_its_share(frozen_layer):
    """Frozen share 0.3 under slow evolution in place: the layer's peak holds 0.3 of what it holds
    on pure frozen flow, within 20 % (measured 0.31 against 0.85 x 0.3 = 0.26)."""
    part = found(ONE_LAYER.model_copy(update={"frozen_fraction": 0.3, "evolution": "slow"}))
    assert part.layers and part.layers[0]["speed_mps"] == pytest.approx(20.0, abs=1.0)
    assert part.layers[0]["power_fraction"] == pytest.approx(0.3 * frozen_layer.share, rel=0.25)


def test_no_frozen_flow_no_layer():
    """Evolution in place, fast (0.1 s at the cutoff) or on the default time scale, is even in f:
    no layer, share 0."""
    for boiling_s in (0.1, 1.0):
        result = found(AtmosphereConfig(frozen_fraction=0.0, evolution="slow", boiling_time_s=boiling_s))
        assert result.layers == [] and result.share == 0.0


def test_local_background_cannot_see_frozen_flow_under_slow_evolution(monkeypatch):
    """The reason for the mirror background: a local one (the mean of the bins 4-12 either side)
    holds the 0-Hz power of the slow evolution in every mode whose peak lies within 12 bins of
    0 Hz, and the slow sky's layers no longer stand out (measured: share 0.03 against 0.17)."""
    sky, mirror = sampled_sky(SLOW_SKY), found(SLOW_SKY)

    def local_excess(psd):  # (segments, bins, modes) or (bins, modes)
        if psd.ndim == 3:
            return np.stack([local_excess(p) for p in psd])
        inner = frozen_flow._circular_sum(psd, 3)
        outer = frozen_flow._circular_sum(psd, 12)
        return psd - (outer - inner) / 18

    monkeypatch.setattr(frozen_flow, "mirror_excess", local_excess)
    local = find_frozen_flow(sky, actuators()[1], N, PITCH, RATE)
    assert local.share < 0.5 * mirror.share


def strongest_layers_found(result) -> bool:
    """Whether KAON 303's ground layer (13.4 m/s at 0 deg, winds doubled) and its second
    (27.8 m/s at 137.5 deg) are among the layers found, within 1.5 m/s and 4 deg."""
    winds = [(layer["speed_mps"], layer["direction_deg"]) for layer in result.layers]
    return all(any(abs(s - speed) < 1.5 and min(abs(d - direction), 360 - abs(d - direction)) < 4
                   for s, d in winds) for speed, direction in ((13.4, 0.0), (27.8, 137.5)))


def test_the_default_sky_shows_its_strongest_layers():
    """The default sky (KAON 303, winds doubled, every layer translating and boiling over 1 s at
    the DM cutoff, golden-angle directions): the two strongest layers are found, and the share
    (measured 0.49) lies between the slow sky's (below) and pure frozen flow's 0.85: all of it
    moves, but what boils within a 2 s segment leaves the peak, and the layers too weak for 10 s of
    telemetry are not counted. Through the loop's POL the same sky measures 0.26 (docs/SCIENCE.md)."""
    result = found(AtmosphereConfig(wind_speed_scale=2.0))
    assert strongest_layers_found(result), result.layers
    assert 0.3 < result.share < 0.6


def test_the_slow_sky_shows_its_strongest_layers():
    """The slow sky of earlier versions (frozen share 0.3, the rest boiling in place): the two
    strongest layers are found; the share found (0.17 in 16.4 s, docs/SCIENCE.md) is below the 0.3
    configured by the unresolved modes and the layers too weak for 10 s of telemetry (0.3 x Cn2 =
    0.03-0.01 each at 58 m/s)."""
    result = found(SLOW_SKY)
    assert strongest_layers_found(result), result.layers
    assert 0.1 < result.share < 0.3


def test_a_candidates_score_is_its_windows_sum():
    """ScorePlan against the score's definition, candidate by candidate: the fraction summed over
    the bins within the half-width of -k.v (periodic), in the modes whose -k.v lies beyond it."""
    rng = np.random.default_rng(3)
    n_bins, f_step = 64, 0.5
    fraction, kx, ky = rng.normal(size=(n_bins, 12)), rng.normal(0, 0.5, 12), rng.normal(0, 0.5, 12)
    vx, vy, half = rng.uniform(-20, 20, 40), rng.uniform(-20, 20, 40), rng.integers(1, 6, 40)
    expected, unresolved = np.zeros(40), 0
    for i in range(40):
        for m in range(12):
            centre = int(np.rint(-(vx[i] * kx[m] + vy[i] * ky[m]) / f_step))
            if abs(centre) > half[i]:
                expected[i] += sum(fraction[(centre + j) % n_bins, m] for j in range(-half[i], half[i] + 1))
            else:
                unresolved += 1
    assert 0 < unresolved < 40 * 12
    np.testing.assert_allclose(frozen_flow.ScorePlan(n_bins, f_step, kx, ky, vx, vy, half)(fraction), expected,
                               rtol=1e-12, atol=1e-12)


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
    with pytest.raises(PipelineInputError, match="does not vary"):
        find_frozen_flow(np.ones((5000, len(ij))), ij, N, PITCH, RATE, segment_frames=512)


def test_the_summary_measures_what_the_pupil_illuminates():
    """summary.json's frozen share: None under 4 segments of telemetry; on the sky it is the share
    found (rounded), and actuators outside the pupil are left out."""
    from e2e.frozen_share import SEGMENT_FRAMES, frozen_share_summary, illuminated_actuators

    ij = actuators()[1]
    assert frozen_share_summary(np.zeros((4 * SEGMENT_FRAMES - 1, len(ij))), ij, N, PITCH, RATE) == \
        {"frozen_share_measured": None, "frozen_flow_layers": []}
    summary = frozen_share_summary(sampled_sky(ONE_LAYER), ij, N, PITCH, RATE)
    assert summary["frozen_share_measured"] == pytest.approx(found(ONE_LAYER).share, abs=1e-4)
    assert summary["frozen_flow_layers"][0]["speed_mps"] == pytest.approx(20.0, abs=1.0)
    influence = np.eye(4)[[0, 0, 1, 2, 3, 3]]  # 6 pixels, actuator 0 on pixels 0-1, ... 3 on 4-5
    lit = illuminated_actuators(influence, np.array([1.0, 1.0, 1.0, 0.0, 1.0, 0.0]))
    assert lit.tolist() == [True, True, False, True]  # half of actuator 3 is lit: kept
