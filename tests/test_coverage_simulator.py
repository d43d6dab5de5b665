"""The intervals checked on the simulator's own data (issue 19, item 4): a tiny paired dataset run
through `pwfc observe` and the production pipeline (4 branches, 2 passes) under 12 seeds; the
seed-to-seed scatter of ln G must match the sd the pipeline quotes, at 3 lambda/D and over
3-7 lambda/D, within [0.7, 1.4]. The coverage tests of test_uncertainty.py draw frames from the
estimator's own model and cannot see a bias of the simulator (unequal halves, too few speckle
realisations, a throughput term that ignores the pairing); this one can.

Measured (scatter / quoted sd at 3 lambda/D, over 3-7 lambda/D):
- the frames of the whole exposure, EOF trained on 3000 frames (this test): 1.09, 1.11;
- the same with each half's throughput variance added (the term before issue 19): 0.90, 0.76,
  the 3-7 lambda/D interval 45 % wider than the scatter allows (asserted: below 0.8 x the
  paired term's ratio); with the segments as they are it gave 0.86, 0.50 (out of range);
- the segments as they are (frame_statistics = "segments"): 1.11, 1.55;
- an EOF trained on 200 frames (the tiny default; 138 regressors), far from converged: the
  integrator / predictor residual ratio was 0.50 on one seed, against 0.990-1.015 on all 12
  with 3000, so the true gain itself differs between seeds: 1.74, 1.19 with the segments,
  1.18, 1.58 with the exposure frames. An interval covers the measurement of one dataset's
  controllers, not the draw of another predictor.
Slow (~6 min on 2 cores): run with --runslow."""
import numpy as np
import pytest

import e2e
import pipelines
from conftest import tiny_observation

SEEDS = range(12)
#: the production pipeline's settings (pwfc report's defaults)
SETTINGS = {"nbranch": 4, "fc_iterations": 2}


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """(ln G at 3 lambda/D, its sd, mean ln G over 3-7 lambda/D, its sd, the pair) per seed."""
    out = []
    for seed in SEEDS:
        d = tmp_path_factory.mktemp(f"seed{seed}") / "obs"
        # near the zenith (17 deg per half), so the fake companions at 3 lambda/D survive ADI
        cfg = tiny_observation(target={"dec_deg": 21.0}, observation={"protocol": "paired"},
                               predictor={"training_frames": 3000})
        e2e.observe(cfg.model_copy(update={"seed": 100 + seed}), d)
        out.append((d, pipelines.contrast_gain(d, **SETTINGS)))
    return out


def scatter_over_quoted(estimates) -> float:
    logs = np.array([e.log for e in estimates])
    sds = np.array([e.sd for e in estimates])
    ok = np.isfinite(logs) & np.isfinite(sds)
    assert ok.sum() >= 10, "fewer than 10 seeds gave a gain"
    return float(np.std(logs[ok], ddof=1) / np.mean(sds[ok]))


@pytest.mark.slow
def test_the_quoted_sd_matches_the_scatter_between_seeds(pairs, monkeypatch):
    at3 = scatter_over_quoted([p.gain_3lod_estimate for _, p in pairs])
    band = scatter_over_quoted([p.log_gain_range for _, p in pairs])
    assert 0.7 <= at3 <= 1.4 and 0.7 <= band <= 1.4, (at3, band)
    # each half's throughput variance added, as before issue 19: the 3-7 lambda/D interval too wide
    from pipelines import uncertainty

    monkeypatch.setattr(uncertainty, "paired_throughput_log_variance", lambda a, b: None)
    unpaired = [pipelines.contrast_gain(d, **SETTINGS) for d, _ in pairs]
    band_unpaired = scatter_over_quoted([p.log_gain_range for p in unpaired])
    assert band_unpaired < 0.8 * band, (band_unpaired, band)
