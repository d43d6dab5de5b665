"""The layout of the controlled actuators of the Xinetics DM (no optics, so the config can count
them without importing HCIPy)."""
from __future__ import annotations

import numpy as np


def controlled_actuators(actuators_across: int, radius_pitch: float | None = None) -> np.ndarray:
    """Grid indices (i, j) of the controlled actuators, shape (m, 2): the points within
    ``radius_pitch`` pitches of the grid centre, ``actuators_across / 2`` by default (349 of
    21 x 21, as at Keck)."""
    c = (actuators_across - 1) / 2
    ij = np.indices((actuators_across, actuators_across)).reshape(2, -1).T
    r = np.hypot(ij[:, 0] - c, ij[:, 1] - c)
    return ij[r <= (actuators_across / 2 if radius_pitch is None else radius_pitch)]
