"""Stored regression arrays, as VIP's tests keep them: a tiny sequential and a tiny paired
dataset against the numbers this code wrote when they were stored
(``tests/data/regression/tiny_datasets.npz``; rewrite it with ``python tests/test_regression.py``
only after a change meant to move the outputs, and say so in the commit). These are regressions,
not physics: the physics tests have their known answers elsewhere. On a machine like the one
that stored them (the same CPU model and versions of numpy, scipy and hcipy) they must agree to
1e-5 (there the datasets are the same bit for bit, ``bench/identical.py``). Elsewhere another
rounding of the FFTs can flip one photon-noise draw and with it the rest of the random stream,
so they are held to 0.5 only, a gross change."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

STORED = Path(__file__).resolve().parent / "data" / "regression" / "tiny_datasets.npz"
PROTOCOLS = ("sequential", "paired")
RTOL = 1e-5  # on the machine that stored them
RTOL_ELSEWHERE = 0.5  # another machine: another noise realisation


def machine() -> str:
    """What decides the rounding: the CPU model and the numerical libraries' versions."""
    import platform

    import hcipy
    import scipy

    cpu = ""
    try:
        cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "")
    except OSError:
        pass
    return f"{platform.machine()} {cpu} numpy {np.__version__} scipy {scipy.__version__} hcipy {hcipy.__version__}"


def radial_profiles(cube: np.ndarray, max_px: int = 60) -> np.ndarray:
    """Each frame's mean in 1-px annuli about the centre, out to ``max_px`` (DN)."""
    n = cube.shape[-1]
    yy, xx = np.mgrid[:n, :n] - n // 2
    ring = np.hypot(xx, yy).astype(int).ravel()
    keep = ring < max_px
    counts = np.bincount(ring[keep], minlength=max_px)
    return np.array([np.bincount(ring[keep], frame.ravel()[keep].astype(float), minlength=max_px) / counts
                     for frame in cube])


def dataset_numbers(folder: Path, protocol: str) -> dict[str, np.ndarray]:
    """The numbers of one dataset that are stored: per half its angles, its frames' radial
    profiles and its telemetry's RMS streams; the summary's photometry and ratios."""
    import json

    from astropy.io import fits

    out = {}
    for half in ("integrator", "predictor"):
        out[f"{protocol}/{half}/angles"] = fits.getdata(folder / half / "angles.fits").astype(float)
        out[f"{protocol}/{half}/profiles"] = radial_profiles(fits.getdata(folder / half / "cube.fits"))
        streams = fits.getdata(folder / half / "telemetry.fits", "STREAMS")
        out[f"{protocol}/{half}/rms_nm"] = np.array([streams[k] for k in ("cl_filt_nm", "cl_full_nm", "residual_nm")],
                                                     dtype=float)
    s = json.loads((folder / "summary.json").read_text())
    out[f"{protocol}/summary"] = np.array([s["starphot"], s["fwhm_px"], s["strehl_offaxis_psf"],
                                           *(s["ratios"][k] for k in sorted(s["ratios"]))], dtype=float)
    return out


def tiny_datasets(root: Path) -> dict[str, np.ndarray]:
    """The tiny observation (conftest.tiny_observation) under both protocols, observed into
    ``root``, as :func:`dataset_numbers`."""
    from conftest import tiny_observation

    import e2e

    numbers = {}
    for protocol in PROTOCOLS:
        e2e.observe(tiny_observation(observation={"protocol": protocol}), root / protocol)
        numbers.update(dataset_numbers(root / protocol, protocol))
    return numbers


@pytest.fixture(scope="module")
def numbers(tiny_dataset, tiny_paired_dataset):
    """The session's tiny datasets (conftest), as :func:`dataset_numbers`."""
    return {**dataset_numbers(tiny_dataset[0], "sequential"), **dataset_numbers(tiny_paired_dataset[0], "paired")}


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_the_tiny_datasets_are_those_stored(numbers, protocol):
    with np.load(STORED) as stored:
        rtol = RTOL if str(stored["machine"]) == machine() else RTOL_ELSEWHERE
        keys = [k for k in stored.files if k.startswith(protocol + "/")]
        assert sorted(keys) == sorted(k for k in numbers if k.startswith(protocol + "/"))
        for key in keys:
            np.testing.assert_allclose(numbers[key], stored[key], rtol=rtol, atol=0, err_msg=key)


if __name__ == "__main__":  # store the arrays again (a change meant to move the outputs)
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    with tempfile.TemporaryDirectory() as tmp:
        np.savez_compressed(STORED, machine=np.array(machine()), **tiny_datasets(Path(tmp)))
    print(f"wrote {STORED}")
