"""Campaign configs: the shared system (every section of a system config) and a list of
``[[dataset]]`` entries, each overriding some sections for one ADI dataset.

    [[dataset]]
    name = "ds2"                        # folder name of the dataset's outputs (DIR/ds2; not a name
                                        # the run uses for its own files, e.g. summary.csv)
    frames_per_controller = 10          # NIRC2 frames per controller
    seed = 12                           # optional; default: derived from the campaign seed
    replicas = 4                        # optional: the dataset under 4 independent seeds, combined
    [dataset.controller]                # the integrator's settings (keys of [controller])
    gain = 0.4
    [dataset.predictor]                 # the predictor's settings (keys of [predictor])
    gain = 0.3
    mixing = 0.5
    [dataset.atmosphere]                # the conditions (keys of [atmosphere])
    r0_m = 0.16

Every dataset is validated at load time as a whole system; an error names the dataset.

A ``[sweep]`` table maps dotted settings to lists of values; each ``[[dataset]]`` is then run
once per value of each swept setting, the others at the dataset's own values (one setting at a
time, a sensitivity study), on the dataset's seeds, so every point of a sweep sees the same random
draws and differs only by the setting (common random numbers):

    [sweep]
    "atmosphere.frozen_fraction" = [0.1, 0.3, 0.5, 1.0]
    "atmosphere.boiling_time_s" = [0.03, 0.3, 3.0]

names the datasets ``NAME-frozen_fraction-0.1`` ... ``NAME-boiling_time_s-3`` (``Dataset.sweep``
holds the setting and its value; the campaign draws the gain against each swept setting).

``replicas = N`` runs the dataset N times, replica 0 with the dataset's seed and replica r > 0
with a seed derived from it (new turbulence, quasi-statics and noise), each a task of its own
(``DIR/NAME/r00`` ...), and the campaign combines them (``pipelines.uncertainty.combine``).
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass

import numpy as np

from pwfc_files.folders import campaign_names

from . import Config, config_from_dict, require_observable
from .base import ConfigError, apply_overrides, read_toml

DATASET_KEYS = {"name", "frames_per_controller", "seed", "replicas"}
MAX_REPLICAS = 64
DATASET_SECTIONS = {"telescope", "atmosphere", "vibration", "wfs", "dm", "calibration", "controller", "predictor",
                    "loop", "observation", "science", "target"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class Dataset:
    """One dataset of a campaign: its name and its fully validated system config."""

    name: str
    index: int
    config: Config
    replicas: int = 1
    sweep: tuple[str, object] | None = None  # (dotted setting, value) of a [sweep] point

    def tasks(self) -> list[tuple[str, Config]]:
        """The runs of this dataset: ``[(name, config)]``, or one ``("NAME/rNN", config)`` per
        replica with its own seed (replica 0 keeps the dataset's)."""
        if self.replicas == 1:
            return [(self.name, self.config)]
        return [(f"{self.name}/r{r:02d}", self.config if r == 0 else
                 self.config.model_copy(update={"seed": replica_seed(self.config.seed, r)}))
                for r in range(self.replicas)]


@dataclass(frozen=True)
class Campaign:
    base: Config
    datasets: tuple[Dataset, ...]
    source: str


def dataset_seed(campaign_seed: int, index: int) -> int:
    """A dataset's default seed: independent of the other datasets and of the scheduling."""
    return int(np.random.SeedSequence([campaign_seed, index]).generate_state(1, dtype=np.uint32)[0])


#: a constant in the seed sequence of replicas, so that they never share a seed with a dataset
_REPLICA_KEY = 7919


def replica_seed(dataset_seed_: int, replica: int) -> int:
    """The seed of replica ``replica`` > 0 of a dataset: independent of the dataset's and of
    every dataset's default seed."""
    return int(np.random.SeedSequence([dataset_seed_, _REPLICA_KEY, replica]).generate_state(1, dtype=np.uint32)[0])


def _merge(base: dict, spec: dict) -> dict:
    merged = copy.deepcopy(base)
    for section in DATASET_SECTIONS & spec.keys():
        values = spec[section]
        if section == "predictor" and merged.get("predictor") is None:
            merged["predictor"] = {}
        merged.setdefault(section, {}).update(values)
    return merged


def _dataset(base_dict: dict, base: Config, spec, index: int, source: str, seen: set) -> Dataset:
    where = f"{source}: dataset[{index}]"
    if not isinstance(spec, dict):
        raise ConfigError(f"{where} must be a table ([[dataset]]).")
    name = spec.get("name")
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise ConfigError(f"{where}.name = {name!r} is invalid: give a short name of letters, digits, '_', '-' or '.' "
                          "(not '..'), which names the dataset's folder.")
    if name.lower() in campaign_names():
        raise ConfigError(f"{where}.name = {name!r} is invalid: the run writes a file of its own under that name "
                          f"({', '.join(sorted(campaign_names()))}).")
    if name.lower().startswith("sweep_"):
        raise ConfigError(f"{where}.name = {name!r} is invalid: names starting with 'sweep_' are the figures of a "
                          "[sweep].")
    where = f"{source}: dataset[{index}] '{name}'"
    if name.lower() in seen:  # one folder each, on case-insensitive file systems too
        raise ConfigError(f"{where}: the name is used by another dataset.")
    seen.add(name.lower())
    for key, value in spec.items():
        if key not in DATASET_KEYS | DATASET_SECTIONS:
            raise ConfigError(f"{where}: unknown key '{key}' (a dataset takes name, frames_per_controller, seed, replicas "
                              f"and the sections {', '.join(sorted(DATASET_SECTIONS))}).")
        if key in DATASET_SECTIONS and not isinstance(value, dict):
            raise ConfigError(f"{where}.{key} must be a table of keys of [{key}].")
    merged = _merge(base_dict, spec)
    if "frames_per_controller" in spec:
        merged.setdefault("observation", {})["frames_per_controller"] = spec["frames_per_controller"]
    merged["seed"] = spec["seed"] if "seed" in spec else dataset_seed(base.seed, index)
    replicas = spec.get("replicas", 1)
    if isinstance(replicas, bool) or not isinstance(replicas, int) or not 1 <= replicas <= MAX_REPLICAS:
        raise ConfigError(f"{where}.replicas = {replicas!r} is invalid: it must be a whole number from 1 to {MAX_REPLICAS}.")
    cfg = config_from_dict(merged, where)
    require_observable(cfg, f"{where}: pwfc run")
    return Dataset(name, index, cfg, replicas)


MAX_SWEEP_VALUES = 32


def sweep_points(sweep, source: str) -> list[tuple[str, object]]:
    """The points of a ``[sweep]`` table: (dotted setting, value), one setting at a time, in the
    order written."""
    if not isinstance(sweep, dict) or not sweep:
        raise ConfigError(f"{source}: [sweep] must be a table of dotted settings, each with a list of values.")
    points = []
    for key, values in sweep.items():
        section = key.split(".", 1)[0]
        if key.count(".") != 1 or section not in DATASET_SECTIONS:
            raise ConfigError(f"{source}: sweep key '{key}' must be SECTION.KEY with a section of "
                              f"{', '.join(sorted(DATASET_SECTIONS))}.")
        if not isinstance(values, list) or not 1 <= len(values) <= MAX_SWEEP_VALUES:
            raise ConfigError(f"{source}: sweep.{key} must be a list of 1 to {MAX_SWEEP_VALUES} values.")
        if any(isinstance(v, (dict, list)) for v in values) or len({repr(v) for v in values}) != len(values):
            raise ConfigError(f"{source}: sweep.{key} must list distinct numbers, strings or booleans.")
        points += [(key, v) for v in values]
    return points


def _value_label(value) -> str:
    """A value as it goes into a dataset's name: 0.3, 1e-05, true, kaon303."""
    return str(value).lower() if isinstance(value, bool) else (f"{value:g}" if isinstance(value, float) else str(value))


def _swept(spec: dict, key: str, value) -> dict:
    """A copy of a dataset spec with the dotted setting ``key`` at ``value``, renamed after it."""
    section, leaf = key.split(".")
    out = copy.deepcopy(spec)
    if not isinstance(out.get(section, {}), dict):
        return out  # the dataset's own check names the bad section
    out.setdefault(section, {})[leaf] = value
    if isinstance(spec.get("name"), str):
        out["name"] = f"{spec['name']}-{leaf}-{_value_label(value)}"
    return out


def load_campaign(path, overrides: list[str] | tuple[str, ...] = (), settings: dict | None = None) -> Campaign:
    """Read and validate a campaign TOML file; ``overrides`` (``--set`` texts) and ``settings``
    (``{"section.key": value}``) apply to the shared system."""
    data = read_toml(path)
    specs = data.pop("dataset", None)
    source = str(path)
    if not specs or not isinstance(specs, list):
        raise ConfigError(f"{source}: a campaign needs at least one [[dataset]] entry.")
    base_dict = apply_overrides(data, overrides, settings)
    sweep = base_dict.pop("sweep", None)
    base = config_from_dict(base_dict, source)
    seen: set = set()
    if sweep is None:
        datasets = tuple(_dataset(base_dict, base, spec, i, source, seen) for i, spec in enumerate(specs))
        return Campaign(base, datasets, source)
    points = sweep_points(sweep, source)
    datasets = []
    for i, spec in enumerate(specs):
        if isinstance(spec, dict) and "seed" not in spec:
            spec = {**spec, "seed": dataset_seed(base.seed, i)}  # one seed for every point of the sweep
        for key, value in points:
            ds = _dataset(base_dict, base, _swept(spec, key, value) if isinstance(spec, dict) else spec,
                          len(datasets), source, seen)
            datasets.append(Dataset(ds.name, ds.index, ds.config, ds.replicas, (key, value)))
    return Campaign(base, tuple(datasets), source)
