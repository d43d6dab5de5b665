"""A fuzz test of our own (issue 20, item 5): every leaf setting of a whole config, in turn, set to
a value of the wrong kind or out of any range, through `pwfc validate` and `pwfc observe` in
process. The promise: an absurd value is exit 2 with one sentence naming the setting, an odd one
exit 0 or that sentence, never a traceback; and observe refuses before its folder exists."""
import json
import math
import random

import pytest

from e2e.cli import main
from e2e.config import Config

ABSURD = (-1e300, 1e300, float("nan"), float("inf"), {}, 10 ** 18)
"""Values no setting may take: each must be refused (before: 1e300 passed for 34 settings, a
pointing offset of -1e300 mas, a read noise of 1e18 e- among them)."""
ODD = ("text", [], True, -1, 0)
"""Values some settings may take (a name, a flag, a signed offset): fine or one sentence."""


def toml_value(v) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


def leaves() -> list[tuple[str, str]]:
    """(section, key) of every scalar setting of a default config with a [predictor]."""
    out = set()
    for kind in ("eof", "rlmmse"):  # the predictor's keys of either kind
        data = Config(predictor={"kind": kind}).model_dump(mode="json")
        out |= {(section, key) for section, values in data.items() if isinstance(values, dict)
                for key, value in values.items() if not isinstance(value, (dict, list)) or value == []}
    return sorted(out)


def _predictor_kind(key: str) -> str:
    """The predictor kind that has ``key`` (EOF where both have it)."""
    from e2e.config import EOFConfig

    return "eof" if key in EOFConfig.model_fields else "rlmmse"


def cases() -> list[tuple[str, str, object]]:
    return [(s, k, v) for s, k in leaves() for v in ABSURD + ODD]


def _check(section: str, key: str, value, tmp_path, capsys) -> int:
    config = tmp_path / "c.toml"
    config.write_text(f"[{section}]\n{key} = {toml_value(value)}\n[predictor]\nkind = \"eof\"\n"
                      if section != "predictor" else
                      f"[predictor]\n{key} = {toml_value(value)}\n" + ("" if key == "kind" else
                                                                         f"kind = \"{_predictor_kind(key)}\"\n"))
    code = main(["validate", str(config)])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("pwfc: warning:")]
    assert code in (0, 2)
    if code == 0:
        assert not err, err
    else:
        # one sentence naming the setting (or, for target.mag_h, its twin wfs.guide_star_mag_h)
        assert len(err) == 1 and err[0].startswith("pwfc: error: ") and (key in err[0] or "mag_h" in err[0]), err
    return code


@pytest.mark.parametrize("section", sorted({s for s, _ in leaves()}))
def test_every_setting_refuses_absurd_values_in_one_sentence(section, tmp_path, capsys):
    """Each leaf of the section, each absurd value: exit 2, one sentence naming the setting; each
    odd value: exit 0 or that sentence; never a traceback."""
    accepted = []
    for s, key, value in cases():
        if s == section and _check(s, key, value, tmp_path, capsys) == 0 and value in ABSURD:
            accepted.append((key, value))
    assert not accepted, accepted


@pytest.mark.parametrize("section, key, value", random.Random(20).sample(
    [(s, k, v) for s, k in leaves() for v in ABSURD], 12))
def test_observe_refuses_them_before_its_folder_exists(section, key, value, tmp_path, capsys):
    assert _check(section, key, value, tmp_path, capsys) == 2
    out = tmp_path / "out"
    config = tmp_path / "c.toml"
    assert main(["observe", str(config), "--out", str(out)]) == 2
    assert not out.exists()
