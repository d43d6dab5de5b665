"""The Xinetics DM's fast OPD against its dense influence matrix."""
import hcipy
import numpy as np

from e2e.config.system import DMConfig
from e2e.dm import DeformableMirror, SparseInfluence


def test_sparse_influence_equals_the_dense_product(rng):
    """The loop's sparse DM equals the dense influence-matrix product."""
    n = 48
    grid = hcipy.make_pupil_grid(n, 10.95)
    dm = DeformableMirror(DMConfig(), grid, np.ones(n * n))
    sparse = SparseInfluence(dm.influence)
    assert sparse.value.size < 0.4 * dm.influence.size  # the functions have a finite support
    volts = rng.standard_normal(dm.num_actuators).astype(np.float32)
    out = sparse.opd(volts, 0.6e-6)
    expected = dm.influence.astype(float) @ volts * 0.6e-6
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-6 * np.abs(expected).max())
