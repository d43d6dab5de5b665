"""File reading with validation, atomic writing, noise curves, and the package boundary."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from photutils.aperture import CircularAperture

from pipelines import contrast, io, synthetic
from pipelines.errors import PipelineInputError

REPO = Path(__file__).resolve().parents[1]


def test_atomic_write_replaces_whole_files_and_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "a.fits"
    io.write_fits(path, np.zeros((3, 3)))
    io.write_fits(path, np.ones((5, 5)))
    assert fits.getdata(path).shape == (5, 5)
    with pytest.raises(RuntimeError):
        with io.atomic_path(path) as tmp:
            tmp.write_bytes(b"half a file")
            raise RuntimeError("crash while writing")
    assert fits.getdata(path).shape == (5, 5)  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.fits"]


def test_csv_and_json_round_trip_with_nan(tmp_path):
    io.write_csv(tmp_path / "t.csv", {"a": [1.0, 2.5], "b": [np.nan, 1e-7]})
    t = io.read_csv(tmp_path / "t.csv")
    assert t["a"].tolist() == [1.0, 2.5] and np.isnan(t["b"][0]) and t["b"][1] == 1e-7
    io.write_json(tmp_path / "t.json", {"x": np.float64(np.nan), "n": np.int64(3)})
    assert (tmp_path / "t.json").read_text().split() == ["{", '"x":', "null,", '"n":', "3", "}"]


def test_readers_reject_bad_files_with_one_sentence_naming_them(tmp_path):
    io.write_fits(tmp_path / "c2d.fits", np.zeros((4, 4)))
    io.write_fits(tmp_path / "a2d.fits", np.zeros((2, 3)))
    io.write_fits(tmp_path / "t.fits", np.zeros((3, 4)))
    (tmp_path / "junk.fits").write_text("not a FITS file")
    cases = [(io.read_cube, "c2d.fits", "must be 3-D"),
             (io.read_angles, "a2d.fits", "1-D list of degrees"),
             (io.read_transmission, "t.fits", "shape (2, n)"),
             (io.read_cube, "junk.fits", "not a readable FITS file"),
             (io.read_psf, "nothing.fits", "does not exist")]
    for reader, name, message in cases:
        with pytest.raises(PipelineInputError, match=message.replace("(", r"\(").replace(")", r"\)")) as exc:
            reader(tmp_path / name)
        assert name in str(exc.value) and "\n" not in str(exc.value)


def test_telemetry_without_the_residual_streams_is_rejected(tmp_path):
    path = synthetic.write_telemetry(tmp_path / "tel.fits", {"time_s": np.arange(5.0)},
                                     frame_rate_hz=1000.0, controller="integrator")
    with pytest.raises(PipelineInputError, match="cl_filt_nm"):
        io.read_telemetry(path)


def test_raw_noise_curve_of_white_noise_is_sigma_sqrt_sum_w2():
    """Median over frames of the per-frame aperture-sum std: s sqrt(sum w^2) for white noise
    of per-pixel std s (w: exact-overlap aperture weights); 9 frames x ~10 rings, 10 %."""
    rng = np.random.default_rng(7)
    s, fwhm = 2.0, 4.0
    cube = rng.normal(0.0, s, (9, 81, 81))
    sep, noise, _ = contrast.raw_noise_curve(cube, fwhm, step_px=4.0)
    w = CircularAperture([(40.3, 40.7)], fwhm / 2).to_mask(method="exact")[0].data
    assert np.mean(noise[sep >= 2 * fwhm]) == pytest.approx(s * np.sqrt(np.sum(w ** 2)), rel=0.10)
    np.testing.assert_allclose(np.diff(sep), 4.0)


def _imported_names(path):
    """Every absolute module name an import of ``path`` names, a function's own imports included."""
    import ast

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            yield node.module or ""


#: the layers point one way: pwfc_files (output folders, atomic writers) depends on neither package,
#: the pipelines (analysis of real data) never on the simulator
LAYERS = [("pipelines", ("e2e",), 19), ("pwfc_files", ("e2e", "pipelines"), 3)]


@pytest.mark.parametrize("package, forbidden, at_least", LAYERS)
def test_a_layer_never_imports_the_layers_above_it(package, forbidden, at_least):
    """Every module of ``package``, imported in a fresh process, brings in no module of
    ``forbidden``; and none names one in an import anywhere in its source."""
    code = (f"import importlib, pkgutil, sys, {package};"
            f"[importlib.import_module('{package}.' + m.name) for m in pkgutil.iter_modules({package}.__path__)];"
            f"bad = [m for m in sys.modules if m.split('.')[0] in {forbidden!r}];"
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    sources = sorted((REPO / package).glob("*.py"))
    assert len(sources) >= at_least
    for path in sources:
        names = list(_imported_names(path))
        assert not any(n.split(".")[0] in forbidden for n in names), (path.name, names)


@pytest.mark.parametrize("module", ["io.py", "nirc2_raw.py", "errors.py", "dataset_files.py", "telemetry.py"])
def test_the_simulators_files_are_written_without_the_pipelines(module):
    """The simulator's file writing (atomic writers, output folders, NIRC2 raw files) comes from
    ``pwfc_files``, not from the analysis package."""
    names = list(_imported_names(REPO / "e2e" / module))
    assert not any(n.split(".")[0] == "pipelines" for n in names), names


def test_one_json_writer_writes_valid_json_with_nan_and_numpy(tmp_path):
    """e2e's summaries and the pipelines' tables go through one writer: NaN and infinity become
    null (strict JSON), numpy scalars and arrays plain numbers and lists."""
    import json

    from e2e.io import atomic_write_json

    path = tmp_path / "s.json"
    atomic_write_json(path, {"a": float("nan"), "b": np.float32(1.5), "c": np.arange(3), "d": np.inf,
                             "e": {"f": np.int64(2), "g": tmp_path}})
    data = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert data == {"a": None, "b": 1.5, "c": [0, 1, 2], "d": None, "e": {"f": 2, "g": str(tmp_path)}}
