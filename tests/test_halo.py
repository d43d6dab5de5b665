"""The halo per separation from the residual phase (e2e.halo) and what it shows (issue 18, item
5): on pure frozen flow the predictor beats the integrator wherever either controls, at HO gain 0
and 0.4."""
import numpy as np
import pytest

from conftest import tiny_dict
from e2e.config import config_from_dict
from e2e.halo import halo_study, ring_halo


def test_a_sinusoid_lands_in_its_ring():
    """An OPD of 3 cycles per pupil (square pupil): the rings from 0 to beyond the padded grid's
    Nyquist hold Parseval's total, (2n)^2 x n^2 a^2 / 2 (to 1e-9); the 3 lambda/D ring holds the
    most (64 %: the pupil's edge spreads a line over sinc^2 sidelobes, half a cycle apart on the
    2x padded grid), the rings inside it 1.4 %."""
    n, a = 32, 1e-8
    x = np.arange(n) / n
    opd = a * np.cos(2 * np.pi * 3 * x)[None, :] * np.ones((n, 1))
    halo = ring_halo(opd.ravel()[None, :], np.ones(n * n), n, separations_lod=np.arange(0, 24))
    assert halo.sum() == pytest.approx((2 * n) ** 2 * n ** 2 * a ** 2 / 2, rel=1e-9)
    assert np.argmax(halo) == 3 and halo[3] / halo.sum() == pytest.approx(0.64, abs=0.01)
    assert halo[:3].sum() / halo.sum() < 0.02


# A small complete system whose DM reaches 7.5 lambda/D: 48-px pupil, 24-px PyWFS, 15 x 15 DM
# (Keck's pitch scaled), 120 KL modes; one frozen layer at 20 m/s; the LO/HO split at 4 lambda/D.
def small(ho_gain: float):
    split = {"ho_gain": ho_gain, "cutoff_lod": 4.0, "num_modes": 110}
    return config_from_dict(tiny_dict(
        telescope={"pupil_pixels": 48}, wfs={"pixels_across_pupil": 24, "guide_star_mag_h": 5.0, "modulation_steps": 12},
        dm={"actuators_across": 15, "pitch_m": 0.56 * 21 / 15}, calibration={"calibrated_modes": 120},
        atmosphere={"profile": "single", "wind_speed_mps": 20.0, "frozen_fraction": 1.0, "r0_m": 0.2},
        controller={"gain": 0.4, "leak": 0.99, **split},
        predictor={"kind": "eof", "order": 3, "training_frames": 8000, "gain": 0.3, "mixing": 0.5, "lag": 2.0,
                   "alpha": 1.0, **split},
        loop={"settle_s": 0.05, "save_vectors": False}))


@pytest.fixture(scope="module", params=[0.0, 0.4])
def ratios(request):
    """Integrator / predictor halo at 1-9 lambda/D (1 s each, 500 residuals; measured at HO gain 0:
    3.3, 2.1, 1.3, 0.98, 0.93, 0.97, 0.86; at 0.4: 4.9, 3.1, 3.3, 4.1, 4.1, 2.7, 1.14 at 1-7)."""
    halo = halo_study(small(request.param), eval_s=1.0, every=2)
    return request.param, halo["integrator"] / halo["predictor"]


def test_the_predictor_beats_the_integrator_wherever_either_controls(ratios):
    """At HO gain 0.4 every separation of 2-7 lambda/D is controlled and the predictor wins at each;
    at HO gain 0 it wins inside the split (2-3 lambda/D) and beyond it neither controls, so the
    ratio is 1 within the halves' sampling (500 residuals of a different stretch of sky each)."""
    ho_gain, ratio = ratios
    sep = np.arange(1, 10)
    if ho_gain > 0:
        assert np.all(ratio[(sep >= 2) & (sep <= 7)] > 1.05), ratio
    else:
        assert np.all(ratio[(sep >= 2) & (sep <= 3)] > 1.1), ratio
        assert np.all((ratio[(sep >= 5) & (sep <= 7)] > 0.75) & (ratio[(sep >= 5) & (sep <= 7)] < 1.3)), ratio
