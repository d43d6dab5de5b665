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
