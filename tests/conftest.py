"""Shared fixtures: a private calibration cache, tiny system configs that run in seconds, small
science cameras; the ``slow`` marker (skipped unless ``--runslow``, as HCIPy's tests do); the
groups in which pytest-xdist hands the modules to its workers (pyproject's ``-n auto --dist
loadgroup``)."""
from __future__ import annotations

import copy
import os

import numpy as np
import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one worker per core: each runs BLAS on one thread, or the workers' spinning BLAS threads
    # outnumber the cores (the simulation itself runs BLAS on one thread whatever this says)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)

# A small but complete system: 32-px pupil, 16-px PyWFS, 9 x 9 DM (pitch scaled so 9 actuators
# span the pupil as 21 do at Keck), 40 calibrated KL modes (of the 68 the DM makes on the pupil).
TINY = {
    "seed": 3,
    "telescope": {"pupil_pixels": 32},
    "atmosphere": {"r0_m": 0.2},
    "wfs": {"pixels_across_pupil": 16, "guide_star_mag_h": 5.0, "modulation_steps": 12},  # 12: fast (warns)
    "dm": {"actuators_across": 9, "pitch_m": 0.56 * 21 / 9},
    "calibration": {"calibrated_modes": 40},  # the basis's own rcond (KL: no truncation, condition number 4.5)
    "controller": {"num_modes": 30, "gain": 0.4, "leak": 0.99},
    "loop": {"seconds": 0.2, "settle_s": 0.02},
}


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="also run the tests marked slow (full-size calibrations, minutes)")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: a full-size test of minutes, run with --runslow")


#: modules whose tests read the same session data, run on one worker: the tiny datasets
#: (:func:`tiny_dataset`), the skies sampled and searched once (test_frozen_flow)
SHARED_DATA = {"test_observe": "tiny_datasets", "test_regression": "tiny_datasets",
               "test_frozen_flow": "skies", "test_layer_model": "skies", "test_boiling": "skies",
               "test_missed_layers": "skies"}


#: seconds of the default suite's largest groups on the 2-core development machine (two xdist
#: workers, 2026-12-23): the longest are handed out first (pyproject's ``--no-loadscope-reorder``),
#: so that no worker is left with one at the end. A stale figure costs only balance.
GROUP_SECONDS = {"skies": 160, "test_sky_loop": 150, "tiny_datasets": 82, "test_folder_safety": 48,
                 "test_uncertainty": 47, "test_loop": 34, "test_pipelines_contrast": 33, "test_halo": 31,
                 "test_predictive": 26, "test_calibration": 24, "test_pipelines_cli": 17, "test_api": 15,
                 "test_stability": 14, "test_campaign": 14, "test_sky_estimate": 12}


def pytest_collection_modifyitems(config, items):
    """Each module's tests on one xdist worker (its module fixtures made once), the modules of
    :data:`SHARED_DATA` together, the longest groups first (:data:`GROUP_SECONDS`); the slow
    tests skipped unless ``--runslow``."""
    skip = None if config.getoption("--runslow") else pytest.mark.skip(reason="slow: run with --runslow")
    group = {}
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        group[item.nodeid] = SHARED_DATA.get(module, module)
        item.add_marker(pytest.mark.xdist_group(group[item.nodeid]))
        if skip is not None and item.get_closest_marker("slow") is not None:
            item.add_marker(skip)
    items.sort(key=lambda item: -GROUP_SECONDS.get(group[item.nodeid], 0))  # stable: each module's order kept


def tiny_dict(**sections) -> dict:
    """The tiny config with some sections updated, e.g. tiny_dict(loop={"seconds": 1})."""
    out = copy.deepcopy(TINY)
    for name, values in sections.items():
        if isinstance(values, dict):
            out.setdefault(name, {}).update(values)
        else:
            out[name] = values
    return out


def to_toml(data: dict) -> str:
    """A config dict (top-level keys, then one table per section) as TOML text."""
    import json

    lines = [f"{key} = {json.dumps(value)}" for key, value in data.items() if not isinstance(value, dict)]
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"[{key}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in value.items()]
    return "\n".join(lines) + "\n"


#: science settings for a dataset whose test reads its geometry, files or pipeline, not its frames'
#: speckle statistics: the snapshots averaged as they are, so no speckle probe (2 x 2000 AO frames
#: imaged, most of a tiny dataset's time) is run
GEOMETRY_ONLY = {"frame_statistics": "segments"}


def tiny_observation(**extra):
    """The tiny config of a ``pwfc observe`` dataset (a 2nd-order EOF predictor, 3 frames per
    half of 0.05 s of AO), sections updated by ``extra``."""
    from e2e.config import config_from_dict

    sections = dict(
        predictor={"kind": "eof", "order": 2, "training_frames": 200, "gain": 0.3, "num_modes": 30,
                   "ho_gain": 0.0},
        observation={"frames_per_controller": 3, "drop_frames": 1},
        science={"subarray_px": 128, "ao_seconds_per_frame": 0.05, "snapshot_every": 10},
        target={"dec_deg": 25.0, "hour_angle_start_h": -0.05})
    for k, v in extra.items():
        sections[k] = {**sections.get(k, {}), **v}
    return config_from_dict(tiny_dict(**sections))


#: the AO frames each session dataset reported to its progress callback, by fixture name
PROGRESS_FRAMES: dict[str, int] = {}


def _observed(tmp_path_factory, name: str, **extra):
    """A tiny observation (:func:`tiny_observation` with ``extra``) observed once per session:
    ``(folder, summary)``, the AO frames it reported in :data:`PROGRESS_FRAMES`. Read only: a
    test that writes into a dataset observes its own."""
    from e2e.observation import observe

    out, calls = tmp_path_factory.mktemp(name), []
    summary = observe(tiny_observation(**extra), out, progress=calls.append)
    PROGRESS_FRAMES[name] = sum(calls)
    return out, summary


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The tiny sequential dataset, observed once for every test that reads it."""
    return _observed(tmp_path_factory, "tiny_sequential")


@pytest.fixture(scope="session")
def tiny_paired_dataset(tmp_path_factory):
    """The tiny paired dataset, observed once for every test that reads it."""
    return _observed(tmp_path_factory, "tiny_paired", observation={"protocol": "paired"})


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    """The run's own calibration cache, shared by its xdist workers (their common base folder;
    the cache's writes are atomic, so two workers calibrating the same system both write whole
    files)."""
    mp = pytest.MonkeyPatch()
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    (shared / "pwfc-cache").mkdir(exist_ok=True)
    mp.setenv("PWFC_CACHE", str(shared / "pwfc-cache"))
    yield
    mp.undo()


#: science-path aberrations off (no NCPA, no quasi-statics)
CLEAN = dict(ncpa_rms_nm=0.0, quasistatic_rms_nm=0.0)


def science_camera(grid, aperture, target=None, rng=0, **cfg):
    """A ScienceCamera of ``ScienceConfig(**cfg)`` on the loop grid ``grid``, seeded ``rng``."""
    from e2e.config.science import ScienceConfig, TargetConfig
    from e2e.science import ScienceCamera

    return ScienceCamera.from_config(ScienceConfig(**cfg), target or TargetConfig(), grid, aperture,
                                     np.random.default_rng(rng))


def radius_lod(cam):
    """Distance from the star (lambda/D) and angle (deg) of every pixel of the camera's frames."""
    n = cam.shape[0]
    yy, xx = np.mgrid[:n, :n] - n // 2
    return np.hypot(xx, yy) / cam.lambda_over_d_px, np.degrees(np.arctan2(yy, xx))


@pytest.fixture(scope="session")
def grid48():
    """A 48-pixel pupil grid across the Keck primary."""
    from e2e.telescope import make_pupil_grid

    return make_pupil_grid(48)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_walk_series(rng, n_frames, m):
    """Correlated, non-white test series (V): random walk plus white noise."""
    return 0.1 * rng.standard_normal((n_frames, m)).cumsum(0) + rng.standard_normal((n_frames, m))


def frozen_flow(ij, n_frames, velocity, rng, period=24, kmax=6, noise=0.02):
    """One frozen-flow layer: a smooth periodic random field translating by ``velocity``
    (actuator pitches per frame, sub-pixel) sampled exactly (Fourier series) at the actuators,
    unit RMS, plus white measurement noise of RMS ``noise``."""
    k = np.arange(-kmax, kmax + 1)
    spectrum = (1.0 + k[:, None] ** 2 + k[None, :] ** 2) ** (-11 / 12)
    amp = spectrum * (rng.standard_normal(spectrum.shape) + 1j * rng.standard_normal(spectrum.shape))
    t = np.arange(n_frames)[:, None]
    ex = np.exp(2j * np.pi * k * (ij[:, 0] - velocity[0] * t)[..., None] / period)
    ey = np.exp(2j * np.pi * k * (ij[:, 1] - velocity[1] * t)[..., None] / period)
    field = np.einsum("tia,ab,tib->ti", ex, amp, ey).real
    field /= field.std()
    return field + noise * rng.standard_normal(field.shape)
