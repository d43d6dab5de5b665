"""Nothing is written before the inputs are known good (issue 20, item 2): every check that can
be made from the config, the options and the input files runs before the output folder exists;
each refusal is one sentence and exit 2."""
import copy

import pytest

from e2e.cli import main
from test_folder_safety import SYSTEM, one_error, toml, write


def refused(argv: list[str], out, capsys) -> str:
    assert main(argv) == 2
    assert not out.exists(), "the output folder was created before the inputs were checked"
    return one_error(capsys)


@pytest.fixture()
def no_predictor(tmp_path):
    data = copy.deepcopy(SYSTEM)
    data.pop("predictor")
    return {"campaign": write(tmp_path, "c.toml", toml(data, ("a",))), "system": write(tmp_path, "s.toml", toml(data))}


def test_a_campaign_without_a_predictor_is_refused_at_load(no_predictor, tmp_path, capsys):
    """Before: `pwfc validate` accepted it and `pwfc run` created the folder, then crashed with
    an AttributeError."""
    out = tmp_path / "out"
    assert "[predictor]" in refused(["run", str(no_predictor["campaign"]), "--out", str(out), "--workers", "1"], out, capsys)
    assert main(["validate", str(no_predictor["campaign"])]) == 2
    assert "dataset[0] 'a'" in one_error(capsys)


def test_simulate_with_predictor_but_none_in_the_config(no_predictor, tmp_path, capsys):
    out = tmp_path / "out"
    err = refused(["simulate", str(no_predictor["system"]), "--out", str(out), "--predictor"], out, capsys)
    assert "--predictor needs a [predictor]" in err


def test_seconds_within_the_closing_transient(tmp_path, capsys):
    """Before: a TypeError traceback after the folder was made (no settled frame to summarise)."""
    config, out = write(tmp_path, "s.toml", toml(SYSTEM)), tmp_path / "out"
    err = refused(["simulate", str(config), "--out", str(out), "--seconds", "0.01"], out, capsys)
    assert "--seconds 0.01" in err and "loop.settle_s" in err


@pytest.mark.parametrize("address", ["nonsense:::", "tcp://"])
def test_a_malformed_scheduler_address(address, tmp_path, capsys):
    """Before: a ValueError traceback, and the folder, its manifest and its log written first."""
    config, out = write(tmp_path, "c.toml", toml(SYSTEM, ("a",))), tmp_path / "out"
    err = refused(["run", str(config), "--out", str(out), "--scheduler", address], out, capsys)
    assert "Dask scheduler" in err and address in err


# -- validate knows what simulate, observe and run know (issue 20, item 3) -------------------------
def _set(section: str, **values):
    def apply(data: dict) -> None:
        data.setdefault(section, {}).update(values)
    return apply


LOAD_TIME = {  # before: each was accepted by `pwfc validate`, and failed later or never
    "a per-layer list of the wrong length": (_set("atmosphere", wind_direction_deg=[0.0, 10.0]), "has 2 values"),
    "a declination Keck cannot reach": (_set("target", dec_deg=-89.0), "elevation"),
    "an exposure that overflows": (_set("science", itime_s=1e300), "science.itime_s"),
    "coadds beyond any frame": (_set("science", coadds=10**15), "science.coadds"),
    "frame counts of 10^18": (_set("observation", frames_per_controller=10**18), "frames_per_controller"),
    "a date where the sky clock overflows": (_set("observation", date_obs="9999-12-31"), "date_obs"),
    "a target name FITS cannot hold": (_set("target", name="\u00c9toile\u2605"), "printable ASCII"),
    "an r0 that only fails inside NumPy": (_set("atmosphere", r0_m=1e-300), "atmosphere.r0_m"),
    "an r0 series with one such value": (_set("atmosphere", r0_m=[[0.0, 0.2], [10.0, 1e-300]]), "atmosphere.r0_m"),
}


@pytest.mark.parametrize("case", sorted(LOAD_TIME))
def test_validate_refuses_what_would_fail_later(case, tmp_path, capsys):
    mutate, phrase = LOAD_TIME[case]
    data = copy.deepcopy(SYSTEM)
    mutate(data)
    config = write(tmp_path, "s.toml", toml(data))
    assert main(["validate", str(config)]) == 2
    assert phrase in one_error(capsys)
    out = tmp_path / "out"
    assert phrase in refused(["observe", str(config), "--out", str(out)], out, capsys)
