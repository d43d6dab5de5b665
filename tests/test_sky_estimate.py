"""`pwfc sky` (issue 21, item 3): the sky measured back from POL telemetry, with known answers.

- von Karman modal variances against Noll 1976's Kolmogorov values for Zernike modes;
- r0 measured back from a simulated run's AOT file (its modes and M2C), at an r0 that is not the
  default;
- the layers of a simulated frozen-flow sky recovered (full-size system, slow);
- ``atmosphere.toml`` is a section pwfc configs accept."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import tiny_dict
from pipelines.errors import PipelineInputError
from pipelines.sky_estimate import ModalBasis, von_karman_mode_variances


@pytest.mark.parametrize("noll, coefficient", [(4, 0.0232), (5, 0.0232), (7, 0.00619), (11, 0.00245)])
def test_modal_variances_are_nolls_for_kolmogorov(noll, coefficient):
    """Noll 1976, Table IV: the variance of Zernike j is c_j (D / r0)^(5/3) rad^2 (focus and
    astigmatism 0.0232, coma 0.00619, spherical 0.00245); an outer scale of 1e4 m is Kolmogorov
    for these modes."""
    import hcipy

    n, d = 96, 8.0
    grid = hcipy.make_pupil_grid(n, d)
    pupil = np.asarray(hcipy.circular_aperture(d)(grid)).reshape(n, n)
    maps = np.asarray(hcipy.make_zernike_basis(12, d, grid, starting_mode=1).transformation_matrix).T.reshape(-1, n, n)
    basis = ModalBasis(np.eye(12), maps, pupil, d / n)
    var_m2 = von_karman_mode_variances(basis, [noll - 1], 1e4, r0_m=0.2)[0]
    var_rad2 = var_m2 / (500e-9 / (2 * np.pi)) ** 2
    assert var_rad2 == pytest.approx(coefficient * (d / 0.2) ** (5 / 3), rel=0.03)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A tiny run at r0 = 0.15 m, every mode at unit gain (the POL is the turbulence's), as an
    AOT file."""
    import e2e
    from e2e.config import config_from_dict

    cfg = config_from_dict(tiny_dict(atmosphere={"r0_m": 0.15}, controller={"ho_gain": 1.0}))
    run = e2e.simulate(cfg, seconds=8.3, slopes=True)
    folder = tmp_path_factory.mktemp("sky")
    run.write_aot(folder / "run.fits")
    run.telemetry.write(folder / "telemetry.fits")
    return folder


def test_r0_is_measured_back_from_the_modal_variances(simulated):
    from pipelines.sky_estimate import measure_sky

    est = measure_sky(simulated / "run.fits")
    assert est.r0_m == pytest.approx(0.15, rel=0.10), est.r0_per_mode_m
    # from telemetry.fits (no modal basis) r0 is not measured, and says why
    plain = measure_sky(simulated / "telemetry.fits")
    assert plain.r0_m is None and "modal basis" in plain.r0_note


def test_pwfc_sky_writes_a_section_pwfc_accepts_and_checks_its_inputs(simulated, tmp_path, capsys):
    import json

    from e2e.cli import main
    from e2e.config import load_config

    assert main(["sky", str(simulated / "run.fits"), "--out", str(tmp_path / "bad"), "--outer-scale-m", "-1"]) == 2
    assert "outer scale" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    short = tmp_path / "short.npy"
    np.save(short, np.zeros((1000, 69), np.float32))
    assert main(["sky", str(short), "--out", str(tmp_path / "bad"), "--frame-rate-hz", "1000", "--units", "m",
                 "--actuators", str(tmp_path / "none.npy")]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert main(["sky", str(simulated / "run.fits"), "--out", str(tmp_path / "sky")]) == 0
    sky = json.loads((tmp_path / "sky" / "sky.json").read_text())
    for key in ("layers", "frozen_share", "r0_m"):
        assert key in sky
    assert (tmp_path / "sky" / "sky.png").is_file()
    if sky["layers"]:
        cfg = load_config(tmp_path / "sky" / "atmosphere.toml")
        assert cfg.atmosphere.profile == "custom" and cfg.atmosphere.r0_m == pytest.approx(sky["r0_m"], rel=1e-3)
        assert len(cfg.atmosphere.layers) == len(sky["layers"])


def test_too_short_a_record_is_one_sentence(tmp_path):
    from pipelines.sky_estimate import measure_sky

    np.save(tmp_path / "pol.npy", np.zeros((3000, 16), np.float32))
    with pytest.raises(PipelineInputError, match="at least 8192"):
        measure_sky(tmp_path / "pol.npy", frame_rate_hz=1000.0, actuators=np.argwhere(np.ones((4, 4))), units="m")


@pytest.mark.slow
def test_the_layers_of_a_simulated_frozen_flow_sky_are_found(tmp_path):
    """Keck's 21 x 21 DM, two pure frozen-flow layers of known winds (12 m/s to 40 deg, 60 % of
    the Cn2; 25 m/s to 200 deg, 40 %), 12 s: each found within 1 m/s and 10 deg (measured, refined:
    0.19 and 0.31 m/s, 0.3 and 0.4 deg), its Cn2 share within 0.05 (0.574 and 0.426), no boiling
    measured, r0 within 10 % (0.161 m)."""
    import e2e
    from e2e.config import config_from_dict
    from pipelines.sky_estimate import measure_sky

    layers = [{"cn2_fraction": 0.6, "speed_mps": 12.0, "direction_deg": 40.0},
              {"cn2_fraction": 0.4, "speed_mps": 25.0, "direction_deg": 200.0}]
    cfg = config_from_dict({"seed": 5, "atmosphere": {"profile": "custom", "layers": layers, "frozen_fraction": 1.0,
                                                      "r0_m": 0.16},
                            "wfs": {"modulation_steps": 12}, "controller": {"ho_gain": 1.0}})
    run = e2e.simulate(cfg, seconds=12.0, slopes=True)
    run.write_aot(tmp_path / "run.fits")
    est = measure_sky(tmp_path / "run.fits")
    assert est.r0_m == pytest.approx(0.16, rel=0.10)
    for truth in layers:
        near = [lay for lay in est.layers if abs(lay["speed_mps"] - truth["speed_mps"]) < 1.0
                and abs((lay["direction_deg"] - truth["direction_deg"] + 180) % 360 - 180) < 10.0]
        assert near, (truth, est.layers)
        assert near[0]["cn2_fraction"] == pytest.approx(truth["cn2_fraction"], abs=0.05)
    assert est.boiling_time_s is None or est.boiling_time_s > 5.0
