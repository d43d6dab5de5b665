"""The straightforward HCIPy pipeline, the reference the camera's optics are tested against.

``hcipy.VortexCoronagraph`` with the Lyot stop inside and a ``hcipy.FraunhoferPropagator`` onto
the camera's detector pixels, monochromatic at the band centre: what
:class:`e2e.science.camera.ScienceCamera` computes faster (tests/test_science_optics.py,
bench/science.py).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import hcipy

from .propagation import detector_angles_rad

if TYPE_CHECKING:  # pragma: no cover
    from .camera import ScienceCamera


class HcipyReference:
    """The straightforward HCIPy pipeline, kept as the reference of :class:`ScienceCamera`:
    ``hcipy.VortexCoronagraph`` (default q = 1024, Lyot stop inside) and a
    ``hcipy.FraunhoferPropagator`` onto the camera's detector pixels, monochromatic, at the
    band centre. Images in the camera's units (e-/s/px).

    Parameters
    ----------
    camera : ScienceCamera
        Its pupil, stop, star amplitude, pixels and static aberrations are used.
    q : int
        HCIPy's sampling of the vortex's finest level (pixels per lambda/D).
    """

    def __init__(self, camera: ScienceCamera, q: int = 1024):
        self.camera = camera
        grid = camera.grid
        stop = hcipy.Field(camera.pupil.stop.ravel(), grid)
        self.coronagraph = hcipy.VortexCoronagraph(grid, camera.cfg.vortex_charge, lyot_stop=stop, q=q) \
            if camera.coronagraph else hcipy.Apodizer(stop)
        n = camera.shape[0]
        theta = detector_angles_rad(n, camera.pixel_rad)
        focal_grid = hcipy.CartesianGrid(hcipy.SeparatedCoords((theta, theta)))
        self.wavelength_m = camera.band.wavelength_m
        self.propagator = hcipy.FraunhoferPropagator(grid, focal_grid, focal_length=1.0)
        self.amplitude = hcipy.Field(camera.photometry.amplitude.ravel(), grid)

    def forward(self, residual_opd_m: np.ndarray) -> np.ndarray:
        """Coronagraphic image (e-/s/px, (n, n)) of the star alone (static aberrations included).

        Parameters
        ----------
        residual_opd_m : ndarray
            AO residual OPD (m) on the loop's pupil grid.
        """
        opd = self.camera.pupil.resample(residual_opd_m) + self.camera.static_opd
        phase = hcipy.Field((2 * np.pi / self.wavelength_m * opd).ravel(), self.camera.grid)
        wf = hcipy.Wavefront(self.amplitude * np.exp(1j * phase), self.wavelength_m)
        img = self.propagator(self.coronagraph(wf)).power  # photons/s per unit solid angle x dOmega
        return np.asarray(img).reshape(self.camera.shape)
