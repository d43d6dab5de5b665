"""``pwfc sky-loop``: the boiling time through the loop (e2e.sky_loop), with known answers.

- the line's inversion against its formula;
- a sky whose POL reads exactly what the probe run reads is the probe's rate (the tiny system,
  the same seed: the calibration's runs are the system's own);
- bad inputs: one sentence, exit 2, no output folder."""
from __future__ import annotations

import json

import pytest

from conftest import tiny_dict, to_toml
from e2e.cli import main
from e2e.sky_loop import line_through


def test_the_line_is_inverted():
    """reading = a + b rate: a = 0.1, b = 0.5 (the probe boiling at 1/s reads 0.6): a reading of
    0.35 is a rate of 0.5; its sd is the reading's over b when the runs have none."""
    rate, sd = line_through((0.35, 0.02), (0.1, 0.0), (0.6, 0.0), 1.0)
    assert rate == pytest.approx(0.5)
    assert sd == pytest.approx(0.04)
    rate_plus, _ = line_through((0.35, 0.0), (0.1 + 1e-6, 0.0), (0.6, 0.0), 1.0)
    _, sd_a = line_through((0.35, 0.0), (0.1, 1.0), (0.6, 0.0), 1.0)
    assert sd_a == pytest.approx(abs(rate_plus - rate) / 1e-6, rel=1e-3)  # first order in a


def test_a_loop_that_shows_no_boiling_is_refused():
    from e2e.config.base import ConfigError

    with pytest.raises(ConfigError, match="does not measure boiling"):
        line_through((0.3, 0.0), (0.2, 0.0), (0.2, 0.0), 0.6)


def sky_folder(path, rate_hz: float, frames: int = 8400):
    """A folder as pwfc sky writes it: sky.json with the POL's boiling reading, atmosphere.toml."""
    path.mkdir()
    (path / "sky.json").write_text(json.dumps({
        "layers": [], "frozen_share": 0.3, "r0_m": 0.15, "boiling_rate_hz": rate_hz, "boiling_rate_sd_hz": 0.0,
        "boiling_time_s": 1 / rate_hz, "boiling_time_68_s": [1 / rate_hz, 1 / rate_hz], "frames": frames,
        "frame_rate_hz": 1000.0, "outer_scale_m": 20.0}))
    (path / "atmosphere.toml").write_text('[atmosphere]\nprofile = "single"\nr0_m = 0.15\nwind_speed_mps = 15.0\n')
    return path


@pytest.fixture(scope="module")
def tiny_system(tmp_path_factory):
    path = tmp_path_factory.mktemp("system") / "tiny.toml"
    path.write_text(to_toml(tiny_dict(controller={"ho_gain": 1.0})))
    return path


def test_the_probes_own_reading_is_the_probes_rate(tmp_path, tiny_system):
    """The tiny system: a POL reading 0.6/s puts the probe at 1.2/s. A second sky whose POL reads
    what that probe read is then measured against a new line (its probe at twice the reading,
    0.8/s) and must be given back as 1.2/s: the loop's line is straight (measured: slope 0.372 at
    1.2/s, 0.359 at 0.8/s; 1.243/s given back, within the 0.096/s of its sd)."""
    from e2e.sky_loop import calibrate_boiling

    first = calibrate_boiling(sky_folder(tmp_path / "sky", 0.6), tiny_system, tmp_path / "out")
    assert first["probe_boiling_rate_hz"] == pytest.approx(1.2)
    assert first["slope"] > 0
    again = calibrate_boiling(sky_folder(tmp_path / "sky2", first["probe_rate_hz"][0]), tiny_system, tmp_path / "out2")
    assert again["frozen_rate_hz"] == first["frozen_rate_hz"]  # the system's seed: the same frozen run
    assert again["boiling_rate_hz"] == pytest.approx(1.2, abs=2 * again["boiling_rate_sd_hz"])
    text = (tmp_path / "out" / "atmosphere.toml").read_text()
    assert f"boiling_time_s = {first['boiling_time_s']}" in text
    from e2e.config.base import read_toml

    assert read_toml(tmp_path / "out" / "atmosphere.toml")["atmosphere"]["boiling_time_s"] == pytest.approx(
        first["boiling_time_s"], abs=1e-3)


@pytest.mark.parametrize("damage, message", [
    ("no_record", "cannot be read as pwfc sky's record"),
    ("old_record", "has no boiling_rate_hz"),
    ("no_toml", "atmosphere.toml does not exist"),
    ("short", "too short"),
])
def test_bad_inputs_are_one_sentence_and_no_folder(tmp_path, tiny_system, capsys, damage, message):
    sky = sky_folder(tmp_path / "sky", 0.5)
    args = ["sky-loop", str(sky), "--config", str(tiny_system), "--out", str(tmp_path / "out")]
    if damage == "no_record":
        (sky / "sky.json").write_text("{not json")
    elif damage == "old_record":
        (sky / "sky.json").write_text(json.dumps({"frame_rate_hz": 1000.0}))
    elif damage == "no_toml":
        (sky / "atmosphere.toml").unlink()
    else:
        args += ["--seconds", "2"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()
