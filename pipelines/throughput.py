"""Algorithmic throughput of median ADI, measured with fake companions (VIP's method, on VIP's
primitives), on ``nbranch`` azimuths, with the companions' flux brought to the detection limit.

The method is ``vip_hci.metrics.throughput`` with ``noise_sep=None``: companions every FWHM in
separation from ``inner_rad`` FWHM, injected in ``fc_rad_sep`` interleaved patterns (so the
companions of one pattern are ``fc_rad_sep`` FWHM apart and do not overlap), each pattern
reduced by median ADI, the throughput at a separation being the flux recovered in a FWHM
aperture of (frame with companions - frame without) over the flux injected. It is rewritten
here (on ``cube_inject_companions``, ``frame_inject_companion``, ``aperture_flux``) for one
reason: VIP injects a single ``fc_snr`` x noise at every separation, and median ADI is not
linear, so the throughput depends on the flux. :func:`branch_throughput` takes a flux per
separation; :func:`limit_throughput` iterates it to the flux of a companion at the
``sigma``-sigma student-t limit, the companions a contrast curve is about.

Units: separations px, fluxes in the cube's units summed in a FWHM aperture, throughputs
dimensionless.
"""
from __future__ import annotations

import numpy as np

#: the throughput a limit-flux estimate divides by is floored here (a companion fully
#: subtracted on the first pass would otherwise be given an infinite flux)
MIN_THROUGHPUT = 0.05


def template(psf: np.ndarray, fwhm_px: float) -> np.ndarray:
    """The off-axis PSF cropped to about 3 FWHM (odd) and normalised to 1 in a FWHM aperture,
    as VIP's throughput normalises it."""
    import vip_hci as vip

    size = int(round(3 * fwhm_px))
    size += 1 - size % 2
    return vip.fm.normalize_psf(np.asarray(psf, dtype=float), fwhm=fwhm_px, size=min(size, psf.shape[1]),
                                verbose=False)


def branch_throughput(cube: np.ndarray, angles: np.ndarray, psf_n: np.ndarray, fwhm_px: float,
                      sep_px: np.ndarray, flux: np.ndarray, frame_nofc: np.ndarray, *, nbranch: int,
                      theta_deg: float, fc_rad_sep: int, adi_kw: dict) -> np.ndarray:
    """Throughput per branch and separation, shape ``(nbranch, len(sep_px))``: companions of
    ``flux[i]`` at ``sep_px[i]``, branch b at position angle ``theta_deg + 360 b / nbranch``
    (ccw from +x); negative recoveries count as 0 (VIP)."""
    import vip_hci as vip

    cy, cx = vip.var.frame_center(cube[0])
    out = np.zeros((nbranch, len(sep_px)))
    for br in range(nbranch):
        pa = np.deg2rad(theta_deg + br * 360.0 / nbranch)
        for first in range(fc_rad_sep):
            idx = np.arange(first, len(sep_px), fc_rad_sep)
            cube_fc = np.array(cube, dtype=float)
            fc_map = np.full(cube.shape[1:], 1e-6)
            ys, xs = cy + sep_px[idx] * np.sin(pa), cx + sep_px[idx] * np.cos(pa)
            for i, y, x in zip(idx, ys, xs):
                cube_fc = vip.fm.cube_inject_companions(
                    cube_fc, psf_n, angles, float(flux[i]), rad_dists=[float(sep_px[i])],
                    theta=float(np.rad2deg(pa)), imlib=adi_kw["imlib"], interpolation=adi_kw["interpolation"],
                    nproc=adi_kw["nproc"], copy_array=False, verbose=False)
                fc_map = vip.fm.frame_inject_companion(fc_map, psf_n, y, x, float(flux[i]),
                                                       adi_kw["imlib"], adi_kw["interpolation"])
            frame_fc = vip.psfsub.median_sub(cube=cube_fc, angle_list=angles, fwhm=fwhm_px, verbose=False, **adi_kw)
            injected = vip.metrics.aperture_flux(fc_map, ys, xs, fwhm_px)
            recovered = vip.metrics.aperture_flux(frame_fc - frame_nofc, ys, xs, fwhm_px)
            out[br, idx] = np.maximum(recovered / injected, 0.0)
    return out


def limit_throughput(cube, angles, psf_n, fwhm_px, sep_px, noise, frame_nofc, threshold, *, fc_snr: float,
                     iterations: int, **kw) -> np.ndarray:
    """Throughput per branch and separation for companions at the detection limit.

    Pass 1 injects ``fc_snr`` x ``noise`` (VIP's choice); each further pass injects the limit
    flux ``threshold x noise / throughput`` of the previous pass's mean throughput (floored at
    :data:`MIN_THROUGHPUT`), so that with ``iterations = 2`` the throughput is that of a
    companion near the limit. ``iterations = 1`` is VIP's fixed-S/N throughput."""
    flux = fc_snr * np.asarray(noise, dtype=float)
    thr = None
    for _ in range(iterations):
        thr = branch_throughput(cube, angles, psf_n, fwhm_px, sep_px, flux, frame_nofc, **kw)
        flux = np.asarray(threshold) * noise / np.maximum(np.mean(thr, axis=0), MIN_THROUGHPUT)
    return thr
