"""The intervals checked on the simulator's own data (issue 19, item 4): a tiny paired dataset run
through `pwfc observe` and the production pipeline (4 branches, 2 passes) under 12 seeds; the
seed-to-seed scatter of ln G must match the sd the pipeline quotes, at 3 lambda/D and over
3-7 lambda/D, within [0.7, 1.4]. The coverage tests of test_uncertainty.py draw frames from the
estimator's own model and cannot see a bias of the simulator (unequal halves, too few speckle
realisations, a throughput term that ignores the pairing); this one can, and does: at 3 lambda/D
the intervals are too narrow (marked xfail, strict, until issue 19 finds why). Slow (~6 min on
2 cores): run with --runslow."""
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
        cfg = tiny_observation(target={"dec_deg": 21.0}, observation={"protocol": "paired"})
        e2e.observe(cfg.model_copy(update={"seed": 100 + seed}), d)
        pair = pipelines.contrast_gain(d, **SETTINGS)
        out.append(pair)
    return out


def scatter_over_quoted(estimates) -> float:
    logs = np.array([e.log for e in estimates])
    sds = np.array([e.sd for e in estimates])
    ok = np.isfinite(logs) & np.isfinite(sds)
    assert ok.sum() >= 10, "fewer than 10 seeds gave a gain"
    return float(np.std(logs[ok], ddof=1) / np.mean(sds[ok]))


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "issue 19, open: on 12 seeds the scatter of ln G at 3 lambda/D is 1.74 x the quoted sd (1.19 over "
    "3-7 lambda/D, within range); adding each half's throughput variance instead (the earlier term) "
    "gives 1.71 and 1.10, so the throughput term is not what is missing here"))
def test_the_quoted_sd_matches_the_scatter_between_seeds(pairs):
    at3 = scatter_over_quoted([p.gain_3lod_estimate for p in pairs])
    band = scatter_over_quoted([p.log_gain_range for p in pairs])
    assert 0.7 <= at3 <= 1.4 and 0.7 <= band <= 1.4, (at3, band)
