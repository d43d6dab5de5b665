"""The per-frame reconstruction through the slope subspace equals the direct products."""
import numpy as np

from conftest import tiny_dict
from e2e.config import config_from_dict
from e2e.reconstruction import StackedReconstruction, row_space_basis
from e2e.system import build_system


def test_reconstruction_through_the_subspace_equals_the_direct_products(rng):
    system = build_system(config_from_dict(tiny_dict()))
    cal = system.calibration
    basis = row_space_basis(cal.reconstructor)
    k = basis.shape[0]
    np.testing.assert_allclose(basis @ basis.T, np.eye(k), atol=1e-10)
    pol_cm = system.calibration.command_matrix(system.config.controller, modal_gains=False)
    matrices = [system.cm, system.cm_full, pol_cm]
    rec = StackedReconstruction(basis, matrices)
    assert rec.through_subspace
    slopes = rng.standard_normal(system.wfs.num_slopes).astype(np.float32)
    for got, matrix in zip(rec(slopes), matrices):
        expected = matrix.astype(float) @ slopes
        assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()


def test_a_matrix_outside_the_subspace_is_applied_directly(rng):
    system = build_system(config_from_dict(tiny_dict()))
    basis = row_space_basis(system.calibration.reconstructor)
    own = rng.standard_normal(system.cm.shape).astype(np.float32)  # a user's CM, not from pinv(IM)
    rec = StackedReconstruction(basis, [own, system.cm_full])
    assert not rec.through_subspace
    slopes = rng.standard_normal(system.wfs.num_slopes).astype(np.float32)
    np.testing.assert_allclose(rec(slopes)[0], own @ slopes, rtol=1e-4, atol=1e-4 * np.abs(own @ slopes).max())
