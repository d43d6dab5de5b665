"""NIRC2 science path: AO residual OPD -> vortex coronagraph -> Lyot stop -> narrow camera frames.

Optics (monochromatic at the band centre, or ``n_wavelengths`` equal-photon samples across it)
    pupil field  E = A exp(2 pi i [OPD_AO + OPD_NCPA + OPD_quasistatic + tilt] / lambda)
    vortex       HCIPy's multi-scale ``VortexCoronagraph`` (charge 2), precomputed once as the
                 exact pupil-plane convolution it performs (see :class:`VortexFilter`)
    Lyot stop    ``e2e.lyot``
    detector     a matrix Fourier transform straight onto NIRC2 pixels (9.971 mas), the star on
                 pixel (n/2, n/2) as VIP expects (``vip_hci.var.frame_center``).
    Off-axis sources (companions) are tilted copies of the same field, added in intensity.

Detector
    e-/s/px images (star + companions) are averaged over a frame's snapshots by
    :class:`FrameAccumulator`, scaled to the frame's integration ``itime_s x coadds``, the sky +
    thermal background and the dark added, then photon noise (Poisson), read noise (Gaussian, per
    coadd) and the gain give DN summed over the coadds, as NIRC2 writes them.

Modules, one physical idea each: ``pupil`` (science grid, aperture, Lyot stop), ``coronagraph``
(the vortex), ``propagation`` (wavelengths and the transform to the pixels), ``aberrations``
(NCPA, quasi-statics, pointing), ``detector`` (photometry, background, noise, DN), ``schedule``
(frame synthesis in time), ``psf`` (PSFs, Strehl, FWHM, transmission), ``camera`` (the camera
composing them, companions) and ``reference`` (the straightforward HCIPy pipeline). Frame
synthesis and its approximation are described in ``docs/SCIENCE.md``.
"""
from .aberrations import Pointing, PowerLawScreen, QuasiStaticAberrations, StaticAberrations
from .camera import Companion, ScienceCamera
from .coronagraph import VortexFilter
from .detector import Detector, FrameAccumulator, Photometry
from .propagation import FocalPlane, ScienceOptics, band_wavelengths, detector_angles_rad
from .pupil import SciencePupil
from .reference import HcipyReference
from .schedule import FrameSchedule, segment_schedule, snapshot_times_s

__all__ = [
    "Companion", "Detector", "FocalPlane", "FrameSchedule", "FrameAccumulator", "HcipyReference", "Photometry", "Pointing",
    "PowerLawScreen", "QuasiStaticAberrations", "ScienceCamera", "ScienceOptics", "SciencePupil",
    "StaticAberrations", "VortexFilter", "band_wavelengths", "detector_angles_rad", "segment_schedule",
    "snapshot_times_s",
]
