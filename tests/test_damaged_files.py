"""Every file read defensively (issue 20, item 4): `pwfc report` on a dataset with one damaged
file says so in one sentence naming the file, exits 2, and writes nothing (the report folder is
made only once every input has been read and checked). Before: a truncated cube and a wrong JSON
type gave tracebacks, a truncated angles file printed astropy's warnings too, a PSF off centre
was accepted, a truncated telemetry file left a half-made report folder."""
import json
import shutil

import numpy as np
import pytest
from astropy.io import fits

from e2e.cli import main
from pipelines import synthetic


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic.write_dataset(tmp_path_factory.mktemp("data") / "dataset", n_frames=10, size=56)


def _truncate(rel: str, keep: int):
    def damage(d):
        (d / rel).write_bytes((d / rel).read_bytes()[:keep])
    return damage


def _json(key: str, value=None, drop: bool = False):
    def damage(d):
        data = json.loads((d / "summary.json").read_text())
        if drop:
            data.pop(key)
        else:
            data[key] = value
        (d / "summary.json").write_text(json.dumps(data))
    return damage


def _psf_off_centre(d):
    fits.writeto(d / "psf.fits", np.roll(fits.getdata(d / "psf.fits"), 5, axis=-1), overwrite=True)


def _empty_cube(d):
    fits.writeto(d / "integrator" / "cube.fits", np.zeros((0, 56, 56), np.float32), overwrite=True)


DAMAGE = {  # case: (damage, the file named, a phrase of the sentence)
    "truncated cube data": (_truncate("integrator/cube.fits", 3000), "cube.fits", "not a readable FITS"),
    "truncated angles header": (_truncate("integrator/angles.fits", 2000), "angles.fits", "not a readable FITS"),
    "truncated telemetry": (_truncate("predictor/telemetry.fits", 5000), "telemetry.fits", "telemetry"),
    "truncated summary": (_truncate("summary.json", 20), "summary.json", "not valid JSON"),
    "summary of the wrong JSON type": (lambda d: (d / "summary.json").write_text("[1, 2]"), "summary.json", "JSON object"),
    "a number that is a string": (_json("starphot", "bright"), "summary.json", "starphot"),
    "a missing key": (_json("pxscale_arcsec", drop=True), "summary.json", "pxscale_arcsec"),
    "frame counts of the wrong type": (_json("n_frames", {"integrator": "ten"}), "summary.json", "n_frames"),
    "a PSF off centre": (_psf_off_centre, "psf.fits", "centre"),
    "an empty cube": (_empty_cube, "cube.fits", "no data"),
    "a FWHM too small to fit": (_json("fwhm_px", 1e-300), "summary.json", "fwhm_px"),
    "a lambda/D that overflows": (_json("lambda_over_d_px", 1e300), "summary.json", "lod_px"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_a_damaged_file_is_one_sentence_and_nothing_written(case, dataset, tmp_path, capsys):
    damage, name, phrase = DAMAGE[case]
    d = tmp_path / "dataset"
    shutil.copytree(dataset, d)
    damage(d)
    out = tmp_path / "report"
    assert main(["report", str(d), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert not captured.out.strip() and len(captured.err.strip().splitlines()) == 1, captured.err
    err = captured.err.strip()
    assert err.startswith("pwfc: error: ") and name in err and phrase in err, err
    assert not out.exists()
