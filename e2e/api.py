"""The Python API: the functions ``pwfc`` calls, for notebooks and scripts.

>>> import e2e
>>> cfg = e2e.load_config("configs/keck_pywfs.toml", **{"atmosphere.r0_m": 0.15})
>>> run = e2e.simulate(cfg, seconds=2.0, predictor=True)
>>> run.summary["ratios"]["filt_median_ratio"]          # integrator / predictor median CL_filt
>>> f_hz, psd_nm2_hz = run.psd("CL_FILT", part="integrator")
>>> summary = e2e.observe(cfg, "runs/one", raw=True)   # NIRC2 cubes (and raw files)
>>> import pipelines
>>> pair = pipelines.contrast_gain("runs/one")          # curves, gain and its intervals
>>> manifest = e2e.run_campaign("configs/quickstart.toml", "runs/quickstart", workers=1)

Every function checks its input as the CLI does: a bad value raises
:class:`e2e.config.ConfigError` with one sentence naming it, an output folder pwfc may not
write into :class:`e2e.errors.FolderError` (``pipelines.outputs``: pwfc never deletes or
overwrites a file it did not write).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .config import Config, ConfigError, require_observable
from .config import load_config as _load_config
from .telemetry import Telemetry

#: the vector streams of the telemetry (docs/FORMATS.md)
STREAMS = ("CL_FILT", "POL", "DM")


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = (), **settings) -> Config:
    """Read and validate a TOML config, with overrides.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    overrides : list of str, optional
        ``"section.key=value"`` strings, exactly as ``--set`` takes them.
    **settings
        The same with Python values, keyed by the dotted name:
        ``load_config(path, **{"atmosphere.r0_m": 0.15, "controller.gain": 0.4})``.

    Returns
    -------
    Config
        The validated config (immutable sections; ``cfg.atmosphere.r0_m`` in m, ...).
    """
    return _load_config(path, overrides, settings)


@dataclass
class Run:
    """A closed-loop run: its telemetry (``telemetry.scalars`` per frame, ``telemetry.vectors``
    per actuator in volts), its summary (medians in nm, ratios) and the sampling to read them."""

    telemetry: Telemetry
    summary: dict
    frame_rate_hz: float
    volts_to_opd_um: float

    @property
    def scalars(self) -> dict[str, np.ndarray]:
        """Per-frame streams (``time_s``, ``cl_filt_nm``, ``residual_nm``, ``strehl_h``, ...)."""
        return {k: v[:self.telemetry.filled] for k, v in self.telemetry.scalars.items()}

    def part(self, name: str | None) -> np.ndarray:
        """Frames of one part, ``"integrator"`` or ``"predictor"`` (before / after the swap),
        each without its first ``settle_frames`` (the frames the summary's statistics use);
        ``None``: all frames after the first settling."""
        from .simulation import settled

        if name not in (None, "integrator", "predictor"):
            raise ConfigError(f"part must be 'integrator', 'predictor' or None, not {name!r}.")
        on = self.scalars["predictor_on"].astype(bool)
        mask = np.ones(len(on), bool) if name is None else (on if name == "predictor" else ~on)
        return settled(mask, self.summary["settle_frames"])

    def psd(self, stream: str = "CL_FILT", part: str | None = None, nperseg: int = 1024
            ) -> tuple[np.ndarray, np.ndarray]:
        """Temporal PSD of a vector stream, mean over actuators.

        Parameters
        ----------
        stream : {"CL_FILT", "POL", "DM"}
            Closed-loop filtered residual, pseudo-open-loop, or DM commands.
        part : {"integrator", "predictor", None}
            Frames before or after the swap (settled), or all settled frames.
        nperseg : int
            Welch segment length (frames); at most the number of frames.

        Returns
        -------
        frequency_hz, psd_nm2_per_hz : ndarray
            One-sided Welch PSD of the OPD (nm^2/Hz); its integral is the mean square per
            actuator.
        """
        from pipelines.telemetry import vector_psd_nm

        if stream not in STREAMS:
            raise ConfigError(f"stream must be one of {', '.join(STREAMS)}, not {stream!r}.")
        if not self.telemetry.save_vectors:
            raise ConfigError("the run kept no vector streams (loop.save_vectors = false).")
        step = self.telemetry.decimation
        rows = self.part(part)[::step][:len(self.telemetry.vectors[stream])]
        return vector_psd_nm(self.telemetry.vectors[stream][rows], self.frame_rate_hz, self.volts_to_opd_um,
                             decimate=step, nperseg=nperseg)


def check_simulation(cfg: Config, seconds: float, predictor: bool, label: str) -> None:
    """What ``pwfc simulate`` needs, checked before anything runs or is written: a simulated time
    (``label`` names it) finite, in (0, 3600] s and longer than the loop's closing transient
    (``loop.settle_s``, left out of every statistic), and for ``predictor`` a ``[predictor]``
    after an integrator ``[controller]``."""
    if not (np.isfinite(seconds) and 0 < seconds <= 3600):
        raise ConfigError(f"{label} is invalid: it must be a finite number of seconds in (0, 3600].")
    if seconds <= cfg.loop.settle_s:
        raise ConfigError(f"{label} is invalid: it must be longer than loop.settle_s = {cfg.loop.settle_s:g} s, "
                          "the closing transient every statistic leaves out.")
    if predictor:
        require_observable(cfg, "--predictor")


def simulate(cfg: Config, seconds: float | None = None, predictor: bool = False,
             progress: Callable[[int], None] | None = None) -> Run:
    """Run the closed loop, as ``pwfc simulate``.

    Parameters
    ----------
    cfg : Config
        From :func:`load_config`.
    seconds : float, optional
        Simulated time (s); ``cfg.loop.seconds`` by default.
    predictor : bool
        Run ``[controller]`` (the integrator) while ``[predictor]`` trains on its POL
        telemetry, then swap to the predictor (the paper's protocol on sky).
    progress : callable, optional
        Called with the number of AO frames done since the last call.

    Returns
    -------
    Run
        Telemetry, summary (with ``integrator``, ``predictor`` and ``ratios`` when
        ``predictor``), and :meth:`Run.psd`.
    """
    from .simulation import simulate as _simulate

    check_simulation(cfg, cfg.loop.seconds if seconds is None else seconds, predictor,
                     f"seconds = {seconds}" if seconds is not None else f"loop.seconds = {cfg.loop.seconds}")
    result = _simulate(cfg, seconds, progress=progress, with_predictor=predictor)
    return Run(result.telemetry, result.summary, cfg.wfs.frame_rate_hz, cfg.dm.volts_to_opd_um)


def observe(cfg: Config, out: str | Path, raw: bool = False,
            progress: Callable[[int], None] | None = None, overwrite: bool = False, _labels: dict | None = None) -> dict:
    """Observe one ADI dataset into ``out``, as ``pwfc observe``: the integrator's and the
    predictor's NIRC2 cubes, angles, telemetry, PSFs (docs/FORMATS.md).

    Parameters
    ----------
    cfg : Config
        With ``[predictor]`` and ``[observation]``.
    out : str or Path
        Output folder: new or empty (created), or the output of an earlier ``observe`` with
        ``overwrite``; anything else raises :class:`e2e.errors.FolderError` before any work.
    raw : bool
        Also write one NIRC2 raw file per frame, ``raw/n0001.fits``... (pyKLIP reads them).
    progress : callable, optional
        Called with the number of AO frames done since the last call.
    overwrite : bool
        Replace an earlier ``observe`` output in ``out``: the files its ``manifest.json``
        lists are removed first (none of them stays beside the new ones), no other file.

    Returns
    -------
    dict
        The dataset's summary (also ``out/summary.json``; ``out/manifest.json`` lists the files).
    """
    from pipelines.outputs import API

    from .io import OutputFolder
    from .observation import observe as _observe

    folder = OutputFolder(out, "observe", overwrite=overwrite, labels=_labels or API)
    with folder.writing():
        summary = _observe(cfg, folder.root, progress)
        if raw:
            from .nirc2_raw import write_raw

            write_raw(folder.root, cfg)
    return summary


def run_campaign(path: str | Path, out: str | Path, workers: int | None = None, resume: bool = False,
                 overrides: list[str] | tuple[str, ...] = (), overwrite: bool = False, **settings) -> dict:
    """Run an observing campaign, as ``pwfc run``: every ``[[dataset]]`` (and replica) as a
    Dask task, then ``summary.csv``, each dataset's ``contrast.csv`` and the figures.

    Parameters
    ----------
    path : str or Path
        A campaign TOML file (with ``[[dataset]]`` entries).
    out : str or Path
        Output folder (docs/FORMATS.md, "A campaign"): new or empty, or a campaign of pwfc's
        with ``resume`` or ``overwrite``; anything else raises :class:`e2e.errors.FolderError`
        before any work.
    workers : int, optional
        Local Dask worker processes (default: the cores).
    resume : bool
        Keep the runs a previous, interrupted call completed.
    overrides, **settings
        As :func:`load_config`, applied to the shared system.
    overwrite : bool
        Replace an earlier campaign in ``out``: the files its ``manifest.json`` lists are
        removed first, no other file.

    Returns
    -------
    dict
        The manifest: ``manifest["datasets"][task]["status"]`` per run.
    """
    from .campaign import run_campaign as _run_campaign
    from .config.campaign import load_campaign

    from pipelines.outputs import API

    campaign = load_campaign(path, overrides, settings)
    return _run_campaign(campaign, Path(out), workers=workers, resume=resume, overwrite=overwrite, labels=API)
