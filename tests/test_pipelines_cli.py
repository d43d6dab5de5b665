"""``pwfc contrast`` and ``pwfc report``: outputs, and one clear error with exit status 2 for each
kind of bad input (through e2e/cli.py, which owns the terminal)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from e2e.cli import main
from pipelines import contrast, io, synthetic

REPO = Path(__file__).resolve().parents[1]
LOD = 4.0
FWHM = synthetic.AIRY_FWHM_LOD * LOD


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small synthetic coronagraphic ADI sequence, its angles and PSF, as FITS files."""
    d = tmp_path_factory.mktemp("inputs")
    cube, starphot = synthetic.coronagraphic_cube(12, 48, LOD, seed=5)
    angles = synthetic.parallactic_angles(12, 60.0)
    psf = synthetic.centred_crop(synthetic.perfect_psf(48, LOD), 10)
    psf *= starphot / contrast.starphot(psf, FWHM)
    paths = {"cube": io.write_fits(d / "cube.fits", cube),
             "angles": io.write_fits(d / "angles.fits", angles),
             "psf": io.write_fits(d / "psf.fits", psf),
             "psf_even": io.write_fits(d / "psf_even.fits", psf[:-1, :-1]),
             "angles_short": io.write_fits(d / "angles_short.fits", angles[:-1])}
    bad = cube.copy()
    bad[3, 10, 10] = np.nan
    paths["cube_nan"] = io.write_fits(d / "cube_nan.fits", bad)
    paths["starphot"] = starphot
    return paths


def _args(files, out, **over):
    opts = {"--cube": files["cube"], "--angles": files["angles"], "--psf": files["psf"],
            "--pxscale": 0.0178, "--starphot": files["starphot"], "--fwhm": FWHM,
            "--out": out}
    opts.update(over)
    argv = ["contrast"]
    for k, v in opts.items():
        if v is not None:
            argv += [k, str(v)]
    return argv


def test_contrast_writes_csv_final_frame_and_figure(files, tmp_path):
    assert main(_args(files, tmp_path, **{"--wavelength": 3.776e-6, "--diameter": 10.95})) == 0
    table = io.read_csv(tmp_path / "contrast.csv")
    assert list(table) == ["sep_px", "sep_arcsec", "sep_lod", "noise", "throughput",
                           "contrast_gaussian", "contrast_student", "sigma_student"]
    np.testing.assert_allclose(table["sep_arcsec"], table["sep_px"] * 0.0178, rtol=1e-8)
    lod_px = 3.776e-6 / 10.95 * 206264.806 / 0.0178
    np.testing.assert_allclose(table["sep_lod"], table["sep_px"] / lod_px, rtol=1e-6)
    assert np.all(table["contrast_student"] > table["contrast_gaussian"])
    frame = fits.getdata(tmp_path / "final_frame.fits")
    assert frame.ndim == 2 and frame.shape[0] % 2 == 1
    for ext in ("png", "pdf"):
        assert (tmp_path / f"contrast.{ext}").stat().st_size > 1000
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary file


def test_contrast_pair_writes_the_gain(files, tmp_path):
    argv = _args(files, tmp_path, **{"--cube": None, "--angles": None,
                                     "--cube-int": files["cube"], "--angles-int": files["angles"],
                                     "--cube-pred": files["cube"], "--angles-pred": files["angles"]})
    assert main(argv) == 0
    table = io.read_csv(tmp_path / "contrast.csv")
    assert list(table)[:7] == ["sep_px", "sep_arcsec", "noise_integrator", "noise_predictor",
                               "contrast_integrator", "contrast_predictor", "gain"]
    np.testing.assert_allclose(table["gain"], 1.0, rtol=1e-9)  # same cube twice: no gain
    assert (tmp_path / "contrast_gain.png").is_file()
    assert (tmp_path / "final_frame_predictor.fits").is_file()


def test_contrast_pair_takes_the_predictor_s_own_psf(files, tmp_path):
    """--psf-pred: the same cube twice, the predictor's PSF twice as bright, gain 2 (its
    starphot doubles, its throughput does not change); with --cube alone it is refused."""
    psf2 = io.write_fits(tmp_path / "psf2.fits", 2.0 * fits.getdata(files["psf"]))
    argv = _args(files, tmp_path / "out", **{"--cube": None, "--angles": None,
                                             "--cube-int": files["cube"], "--angles-int": files["angles"],
                                             "--cube-pred": files["cube"], "--angles-pred": files["angles"],
                                             "--psf-pred": psf2})
    assert main(argv) == 0
    np.testing.assert_allclose(io.read_csv(tmp_path / "out" / "contrast.csv")["gain"], 2.0, rtol=1e-4)
    assert main(_args(files, tmp_path / "single", **{"--psf-pred": psf2})) == 2
    assert not (tmp_path / "single").exists()


@pytest.mark.parametrize("bad, message", [
    ({"--angles": "angles_short"}, "12 frames but its angle list has 11"),
    ({"--psf": "psf_even"}, "must be odd-sized"),
    ({"--cube": "missing"}, "does not exist"),
    ({"--cube": "cube_nan"}, "NaN"),
    ({"--starphot": 1.0}, "starphot = 1 is probably not the star's flux"),
    ({"--wavelength": 3.8e-6}, "both --wavelength and --diameter"),
    ({"--fwhm": 0.0, "--wavelength": 3.8e-6, "--diameter": 10.95}, "fwhm_px (--fwhm) = 0.0 is invalid"),
    ({"--fwhm": "nan"}, "fwhm_px (--fwhm) = nan is invalid"),
    ({"--outer-lod": "nan", "--wavelength": 3.8e-6, "--diameter": 10.95}, "outer_lod (--outer-lod) = nan"),
    ({"--wavelength": 0.0, "--diameter": 10.95}, "wavelength (--wavelength) = 0.0 is invalid"),
    ({"--sigma": -1.0}, "sigma (--sigma) = -1.0 is invalid"),
    ({"--nbranch": 0}, "nbranch (--nbranch) = 0 is invalid"),
    ({"--fc-snr": "nan"}, "fc_snr (--fc-snr) = nan is invalid"),
    ({"--nproc": 0}, "nproc (--nproc) = 0 is invalid"),
    ({"--pxscale": "inf"}, "pxscale_arcsec (--pxscale) = inf is invalid"),
])
def test_bad_inputs_give_one_clear_line_and_exit_status_2(files, tmp_path, capsys, bad, message):
    over = {k: (files[v] if isinstance(v, str) and v in files else
                tmp_path / "missing.fits" if v == "missing" else v) for k, v in bad.items()}
    assert main(_args(files, tmp_path, **over)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pwfc: error: ") and message in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "contrast.csv").exists()


def test_bad_input_exit_status_2_from_a_real_process(files, tmp_path):
    argv = _args(files, tmp_path, **{"--psf": files["psf_even"]})
    proc = subprocess.run([sys.executable, "-m", "e2e.cli", *argv], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("pwfc: error: The PSF") and "odd-sized" in lines[-1]


def test_report_rebuilds_tables_and_figures_of_a_dataset(tmp_path):
    root = synthetic.write_dataset(tmp_path / "run", n_frames=10, size=56)
    assert main(["report", str(root)]) == 0
    out = root / "report"
    table = io.read_csv(out / "contrast.csv")
    assert list(table)[:8] == ["sep_px", "sep_lod", "sep_arcsec", "noise_integrator",
                               "noise_predictor", "contrast_integrator", "contrast_predictor",
                               "gain"]
    np.testing.assert_allclose(table["gain"],
                               table["contrast_integrator"] / table["contrast_predictor"])
    t1 = io.read_csv(out / "table1.csv")
    # write_dataset: CL_filt medians 120 / 100 nm, stds 12 / 8 nm (CL_full 1.5x both)
    assert t1["filt_median_ratio"][0] == pytest.approx(1.2)
    assert t1["filt_std_ratio"][0] == pytest.approx(1.5)
    assert t1["full_median_ratio"][0] == pytest.approx(1.2)
    assert t1["full_std_ratio"][0] == pytest.approx(1.5)
    assert np.isfinite(t1["contrast_gain_3lod"][0])
    for name in ("contrast", "contrast_gain", "noise_curves", "images", "rms_histograms",
                 "rms_timeseries", "psd", "seeing_vs_cl_filt", "strehl_histograms"):
        for ext in ("png", "pdf"):
            assert (out / "figures" / f"{name}.{ext}").is_file(), name
    assert (out / "final_frame_integrator.fits").is_file()
    assert (out / "table1.json").is_file()
    report = json.loads((out / "report.json").read_text())  # the dataset named from the report: true if both move
    assert report["dataset"] == ".." and report["outputs"] == "."


def test_report_of_a_missing_directory_is_exit_status_2(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
