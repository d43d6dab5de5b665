"""Validated configuration of a pwfc run: one pydantic model per physical component.

``load_config(path, overrides)`` reads a TOML file, applies ``--set section.key=value`` overrides
and validates everything at once; every problem becomes a one-sentence :class:`ConfigError`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import Field, model_validator

from ..actuators import controlled_actuators

from .base import ConfigError, Section, apply_overrides, parse_override, read_toml, validate_model
from .science import CompanionConfig, ObservationConfig, ScienceConfig, TargetConfig
from .system import (CONTROLLER_KINDS, POL_BUFFER_FRAMES, AtmosphereConfig, CalibrationConfig, ControllerConfig, DMConfig,
                     EOFConfig, IntegratorConfig, PredictorConfig, RLMMSEConfig, foreign_key_problem,
                     LoopConfig, TelescopeConfig, VibrationConfig, WFSConfig)

__all__ = [
    "burn_in_frames", "require_observable",
    "Config", "ConfigError", "load_config", "config_from_dict", "config_warnings", "distinct_warnings", "eof_regressors", "AtmosphereConfig", "CalibrationConfig",
    "ControllerConfig", "IntegratorConfig", "EOFConfig", "RLMMSEConfig", "PredictorConfig", "DMConfig", "LoopConfig", "TelescopeConfig", "VibrationConfig", "WFSConfig",
    "POL_BUFFER_FRAMES", "ObservationConfig", "ScienceConfig", "TargetConfig", "CompanionConfig",
]


class Config(Section):
    """A whole system: the Keck II AO loop, NIRC2 and the target.

    ``[controller]`` is the controller of ``pwfc simulate`` and the integrator half of ``pwfc
    observe``; ``[predictor]`` (EOF or RLMMSE) is the controller swapped in after it. Each takes
    the keys of its ``kind`` only (:data:`CONTROLLER_KINDS`). The target
    is the guide star: ``target.mag_h`` and ``wfs.guide_star_mag_h`` are one number.
    """

    seed: int = Field(1, ge=0, le=2**63 - 1, description="seed of every random draw of the run")
    telescope: TelescopeConfig = Field(default_factory=TelescopeConfig)
    atmosphere: AtmosphereConfig = Field(default_factory=AtmosphereConfig)
    vibration: VibrationConfig = Field(default_factory=VibrationConfig)
    wfs: WFSConfig = Field(default_factory=WFSConfig)
    dm: DMConfig = Field(default_factory=DMConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    controller: ControllerConfig = Field(default_factory=IntegratorConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    predictor: PredictorConfig | None = Field(None, description=(
        "controller swapped in after [controller] (pwfc observe; pwfc simulate when given)"))
    observation: ObservationConfig = Field(default_factory=ObservationConfig)
    science: ScienceConfig = Field(default_factory=ScienceConfig)
    target: TargetConfig = Field(default_factory=TargetConfig)

    @model_validator(mode="before")
    @classmethod
    def _controller_kinds(cls, data):
        """Each controller section has a kind ([controller] the integrator unless it says) and only
        that kind's keys: one sentence naming the key otherwise."""
        if not isinstance(data, dict):
            return data
        for section, kinds in (("controller", tuple(CONTROLLER_KINDS)), ("predictor", ("eof", "rlmmse"))):
            value = data.get(section)
            if isinstance(value, dict):
                problem = foreign_key_problem(section, value, kinds)
                if problem:
                    raise ValueError(problem)
                if "kind" not in value:
                    data = {**data, section: {**value, "kind": "integrator"}}
        return data

    @model_validator(mode="before")
    @classmethod
    def _one_guide_star(cls, data):
        if not isinstance(data, dict):
            return data
        target, wfs = data.get("target"), data.get("wfs")
        t_mag = target.get("mag_h") if isinstance(target, dict) else None
        w_mag = wfs.get("guide_star_mag_h") if isinstance(wfs, dict) else None
        if t_mag is not None and w_mag is not None and t_mag != w_mag:
            raise ValueError(f"target.mag_h ({t_mag}) and wfs.guide_star_mag_h ({w_mag}) disagree: the target "
                             "is the guide star, give its H magnitude once")
        mag = t_mag if t_mag is not None else w_mag
        if mag is not None:
            data = dict(data)
            data["target"] = {**(target if isinstance(target, dict) else {}), "mag_h": mag}
            data["wfs"] = {**(wfs if isinstance(wfs, dict) else {}), "guide_star_mag_h": mag}
        return data

    @model_validator(mode="after")
    def _consistent(self):
        if self.telescope.pupil_pixels % self.wfs.pixels_across_pupil:
            raise ValueError(
                f"telescope.pupil_pixels ({self.telescope.pupil_pixels}) must be a multiple of "
                f"wfs.pixels_across_pupil ({self.wfs.pixels_across_pupil})")
        for name in ("controller", "predictor"):
            ctrl = getattr(self, name)
            if ctrl is not None and ctrl.num_modes > self.calibration.calibrated_modes:
                raise ValueError(
                    f"{name}.num_modes ({ctrl.num_modes}) cannot exceed "
                    f"calibration.calibrated_modes ({self.calibration.calibrated_modes})")
            regressors = eof_regressors(ctrl, self.dm.actuators_across) if ctrl is not None else 0
            if regressors and ctrl.training_frames <= regressors:
                raise ValueError(
                    f"{name}.training_frames ({ctrl.training_frames}) must exceed the EOF's {regressors} regressors "
                    f"(order {ctrl.order} x {regressors // ctrl.order}): with fewer the fit of Eq. 4 is "
                    f"underdetermined and the predictor makes the loop worse than the integrator; train longer "
                    f"or lower {name}.order")
        try:
            self.science.check_segments(self.wfs.frame_rate_hz)
        except ValueError as exc:
            raise ValueError(f"science.{exc}") from None
        self._check_target_up()
        return self

    def _check_target_up(self) -> None:
        """The target above the horizon from the first frame to the last (with field rotation)."""
        from ..sky import elevation_azimuth_deg, hour_angle_h

        obs = self.observation
        if not obs.field_rotation:
            return
        span_s = (2 * obs.frames_per_controller + obs.drop_frames) * self.science.frame_period_s
        hours = hour_angle_h(self.target.hour_angle_start_h, np.linspace(0.0, span_s, 50))
        elevation, _ = elevation_azimuth_deg(self.target.dec_deg, hours)
        if np.min(elevation) <= MIN_ELEVATION_DEG:
            raise ValueError(
                f"target.dec_deg = {self.target.dec_deg:g} with target.hour_angle_start_h = "
                f"{self.target.hour_angle_start_h:g} puts the target at {np.min(elevation):.1f} deg elevation "
                f"during the sequence, below Keck's {MIN_ELEVATION_DEG:g} deg: choose a declination and hour "
                "angle the telescope can reach")
        if obs.protocol == "sequential":
            self._check_halves_match()

    def _check_halves_match(self) -> None:
        """A sequential dataset's halves must be comparable: runs of as many frames rotating alike
        (pipelines.adi.match_rotation), from the planned parallactic angles of the frames."""
        from pipelines.adi import match_rotation
        from pipelines.errors import PipelineInputError

        from ..sky import parallactic_angles_deg

        obs, sc, t = self.observation, self.science, self.target
        n, drop = obs.frames_per_controller, obs.drop_frames
        angles = parallactic_angles_deg(t.dec_deg, t.hour_angle_start_h,
                                        np.arange(2 * n + drop) * sc.frame_period_s + sc.exposure_span_s / 2)
        try:
            match_rotation(angles[:n], angles[n + drop:])
        except PipelineInputError as exc:
            raise ValueError(f"target.hour_angle_start_h = {t.hour_angle_start_h:g}: {exc} Plan the swap at "
                             "transit, or use observation.protocol = \"paired\"") from None


MIN_ELEVATION_DEG = 18.0
"""Lowest elevation of the sequence (deg): Keck's lower elevation limit, about 18 deg (choice,
docs/SOURCES.md; the physical limit is the horizon)."""

HISTORY_MARGIN_FRAMES = 10
"""Frames run after a predictor's history (order + lag) has refilled in a burn-in: the loop's own
transient ((1 - g)^10 = 6e-3 at g = 0.4)."""


def require_observable(cfg: Config, where: str = "pwfc observe") -> None:
    """Raise a ConfigError unless ``cfg`` can be observed (``pwfc observe``, every dataset of
    ``pwfc run``): a ``[predictor]`` to swap in after an integrator ``[controller]``."""
    if cfg.predictor is None:
        raise ConfigError(f"{where} needs a [predictor] section (the controller swapped in).")
    if cfg.controller.kind != "integrator":
        raise ConfigError(f"{where} runs [controller] first: it must be the integrator (kind = \"integrator\").")


def burn_in_frames(cfg: Config) -> int:
    """AO frames run after each jump of the AO clock: ``science.burn_in_frames``, and at least a
    predictor's history (order + lag frames) plus :data:`HISTORY_MARGIN_FRAMES`, so that no
    snapshot uses a regressor from before the jump (issue 18)."""
    history = [ctrl.order + math.ceil(ctrl.lag) + HISTORY_MARGIN_FRAMES
               for ctrl in (cfg.controller, cfg.predictor) if ctrl is not None and ctrl.kind != "integrator"]
    return max([cfg.science.burn_in_frames, *history])


def eof_regressors(ctrl: ControllerConfig, actuators_across: int) -> int:
    """Regressors of one EOF filter (0 if ``ctrl`` is not EOF): ``order`` x the actuators (all of
    them, or the ``spatial_order`` x ``spatial_order`` neighbourhood)."""
    if ctrl.kind != "eof":
        return 0
    per_frame = len(controlled_actuators(actuators_across)) if ctrl.spatial_order == 0 else ctrl.spatial_order ** 2
    return ctrl.order * per_frame


def config_warnings(cfg: Config) -> list[str]:
    """Settings that are allowed but not fit for science, one sentence each (the command line
    prints them)."""
    out = []
    need = math.ceil(2 * math.pi * cfg.wfs.modulation_lod)
    if cfg.wfs.modulation_steps < need:
        out.append(f"wfs.modulation_steps = {cfg.wfs.modulation_steps} undersamples the "
                   f"{cfg.wfs.modulation_lod:g} lambda/D modulation circle (fewer than 2 pi r = {need} points, "
                   "the minimum of SPECULA and OOPAO): the PyWFS then senses the low orders too strongly "
                   "(tip/tilt 2.3x at 12 points); fine for tests and benchmarks, not for science.")
    for name in ("controller", "predictor"):
        ctrl = getattr(cfg, name)
        p = eof_regressors(ctrl, cfg.dm.actuators_across) if ctrl is not None else 0
        if p and ctrl.training_frames < 10 * p:
            out.append(f"{name}.training_frames ({ctrl.training_frames}) gives fewer than 10 frames per EOF "
                       f"regressor ({p}): expect the prediction error to exceed its optimum by about "
                       f"p / (l - p) = {p / (ctrl.training_frames - p):.0%} (overfitting).")
    return out


def distinct_warnings(configs) -> list[str]:
    """The :func:`config_warnings` of several configs (a campaign's datasets), each once, in order."""
    seen: list[str] = []
    for cfg in configs:
        seen += [w for w in config_warnings(cfg) if w not in seen]
    return seen



def config_from_dict(data: dict, source: str = "", overrides: list[str] | tuple[str, ...] = (),
                     settings: dict | None = None) -> Config:
    """Validate a config given as a dict (e.g. read from TOML), after applying overrides
    (``--set`` texts) and settings (``{"section.key": value}``)."""
    return validate_model(Config, switch_kinds(apply_overrides(data, overrides, settings), overrides, settings), source)


def switch_kinds(data: dict, overrides=(), settings: dict | None = None) -> dict:
    """``data`` with the keys of its other kind dropped from a controller section whose ``kind``
    an override or a setting changes (``--set predictor.kind=rlmmse`` on a file written for EOF
    drops its ``alpha`` and ``retrain_every_s``), but no key an override or a setting gives."""
    given = [parse_override(text)[0] for text in overrides or ()] + [key.split(".") for key in settings or {}]
    for path in given:
        if len(path) != 2 or path[1] != "kind" or path[0] not in ("controller", "predictor"):
            continue
        section = data.get(path[0])
        model = CONTROLLER_KINDS.get(section.get("kind")) if isinstance(section, dict) else None
        if model is None:
            continue
        keep = {p[1] for p in given if len(p) == 2 and p[0] == path[0]}
        data = {**data, path[0]: {k: v for k, v in section.items() if k in model.model_fields or k in keep}}
    return data


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = (), settings: dict | None = None) -> Config:
    """Read, override and validate the TOML config at ``path``."""
    return config_from_dict(read_toml(path), str(path), overrides, settings)
