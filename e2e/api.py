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
write into :class:`e2e.errors.FolderError` (``pwfc_files.folders``: pwfc never deletes or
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
class Validated:
    """What ``pwfc validate`` found in a config file: its configs (one, or a campaign's
    datasets', each a whole system), their names, and the warnings of the settings allowed but
    not fit for science (each once)."""

    path: Path
    configs: list[Config]
    names: list[str]
    campaign: bool
    warnings: list[str]

    def describe(self) -> str:
        """The one line ``pwfc validate`` prints."""
        if self.campaign:
            n = len(self.names)
            return f"{self.path}: valid campaign of {n} dataset{'s' if n > 1 else ''} ({', '.join(self.names)})."
        cfg = self.configs[0]
        return (f"{self.path}: valid (seed {cfg.seed}, controller {cfg.controller.kind}, "
                f"{cfg.telescope.pupil_pixels}-px pupil, atmosphere {cfg.atmosphere.mode}/{cfg.atmosphere.profile}).")


def validate(path: str | Path, overrides: list[str] | tuple[str, ...] = (), **settings) -> Validated:
    """Check a config or a campaign file, as ``pwfc validate``: a bad value raises
    :class:`e2e.config.ConfigError` (one sentence naming it); the warnings come back, not printed.
    ``overrides`` and ``settings`` as :func:`load_config` (a campaign's apply to its shared
    system)."""
    from .config import distinct_warnings
    from .config.base import read_toml
    from .config.campaign import load_campaign

    if "dataset" in read_toml(path):  # a campaign: every dataset is a whole system
        campaign = load_campaign(path, overrides, settings)
        configs, names = [d.config for d in campaign.datasets], [d.name for d in campaign.datasets]
    else:
        configs, names = [_load_config(path, overrides, settings)], []
    return Validated(Path(path), configs, names, bool(names), distinct_warnings(configs))


@dataclass
class Run:
    """A closed-loop run: its telemetry (``telemetry.scalars`` per frame, ``telemetry.vectors``
    per actuator in volts), its summary (medians in nm, ratios) and the sampling to read them."""

    telemetry: Telemetry
    summary: dict
    frame_rate_hz: float
    volts_to_opd_um: float
    config: Config | None = None
    system: object | None = None  # e2e.system.AOSystem: the matrices an AOT file holds
    pol_lag_frames: float | None = None

    def write_aot(self, path: str | Path) -> Path:
        """Write the run as an AOT FITS file (ESO's Adaptive Optics Telemetry standard, read by
        ``aotpy``; docs/FORMATS.md, "AOT files"), atomically; ``path`` must not exist (pwfc never
        overwrites a file it did not write). Needs a run made with ``simulate(..., slopes=True)``."""
        from .aot import write_aot
        from .errors import FolderError

        if self.system is None or "SLOPES" not in self.telemetry.vectors:
            raise ConfigError("an AOT file needs the run's slopes: run simulate(..., slopes=True) with "
                              "loop.save_vectors = true.")
        path = Path(path)
        if path.exists() or path.is_symlink():
            raise FolderError(f"{path} exists: write_aot writes a new file only.")
        if not path.parent.is_dir():
            raise FolderError(f"{path.parent} is not a folder.")
        return write_aot(path, self.telemetry, self.system, self.config, self.summary, self.pol_lag_frames)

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
             progress: Callable[[int], None] | None = None, slopes: bool = False, out: str | Path | None = None,
             aot: str | None = None, overwrite: bool = False, _labels: dict | None = None) -> Run:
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
    slopes : bool
        Keep the WFS slopes of every saved frame too, for :meth:`Run.write_aot`
        (``pwfc simulate --aot``).
    out : str or Path, optional
        Write ``telemetry.fits`` and ``summary.json`` into this folder (docs/FORMATS.md): new or
        empty (created), or the output of an earlier ``simulate`` with ``overwrite``; anything
        else raises :class:`e2e.errors.FolderError` before the run. None: no files.
    aot : str, optional
        With ``out``, also write the run as the AOT file ``out/aot`` (a name ending in ``.fits``).
    overwrite : bool
        Replace an earlier ``simulate`` output in ``out`` (the files its manifest lists only).

    Returns
    -------
    Run
        Telemetry, summary (with ``integrator``, ``predictor`` and ``ratios`` when
        ``predictor``), :meth:`Run.psd` and :meth:`Run.write_aot`.
    """
    from pwfc_files.folders import API

    from .io import OutputFolder, atomic_write_json
    from .simulation import simulate as _simulate

    labels = _labels or API
    check_simulation(cfg, cfg.loop.seconds if seconds is None else seconds, predictor,
                     (f"{labels.get('seconds', 'seconds =')} {seconds}" if seconds is not None
                      else f"loop.seconds = {cfg.loop.seconds}"))
    if slopes and not cfg.loop.save_vectors:
        raise ConfigError("slopes need the vector streams: loop.save_vectors must be true.")
    aot = check_aot_name(aot, cfg, out, labels)
    folder = None
    if out is not None:  # checked before the run, so a bad folder does not waste it
        folder = OutputFolder(out, "simulate", overwrite=overwrite, labels=labels)
        folder.check()
    result = _simulate(cfg, seconds, progress=progress, with_predictor=predictor, keep_slopes=slopes or aot is not None)
    run = Run(result.telemetry, result.summary, cfg.wfs.frame_rate_hz, cfg.dm.volts_to_opd_um, cfg,
              result.system, result.pol_lag_frames)
    if folder is not None:
        with folder.writing():
            run.telemetry.write(folder.root / "telemetry.fits")
            atomic_write_json(folder.root / "summary.json", run.summary)
            if aot is not None:
                run.write_aot(folder.root / aot)
    return run


def check_aot_name(name: str | None, cfg: Config, out, labels: dict) -> str | None:
    """The AOT file name (``--aot``), checked before anything runs: a plain name ending in
    ``.fits``, written into the output folder (so its manifest lists it), not one of the folder's
    other files; the run must keep its vector streams."""
    if name is None:
        return None
    option = labels.get("aot", "aot =")
    if out is None:
        raise ConfigError(f"{option} {name!r} needs an output folder to write into.")
    if Path(name).name != name or name in ("", ".", "..") or not name.lower().endswith(".fits"):
        raise ConfigError(f"{option} {name!r} is invalid: give a file name ending in .fits, written into the output folder.")
    if name in ("telemetry.fits", "summary.json", "manifest.json"):
        raise ConfigError(f"{option} {name!r} is invalid: pwfc simulate writes that file itself.")
    if not cfg.loop.save_vectors:
        raise ConfigError(f"{option.rstrip(' =')} needs the vector streams: loop.save_vectors must be true.")
    return name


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
    from pwfc_files.folders import API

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
                 overrides: list[str] | tuple[str, ...] = (), overwrite: bool = False, scheduler: str | None = None,
                 _labels: dict | None = None, _bars=None, _warn: Callable[[str], None] | None = None,
                 **settings) -> dict:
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
    scheduler : str, optional
        The address of a running Dask scheduler (``pwfc run --scheduler``) instead of local workers.

    Returns
    -------
    dict
        The manifest: ``manifest["datasets"][task]["status"]`` per run.

    The config warnings ``pwfc run`` prints (settings allowed but not fit for science) are
    issued as :class:`UserWarning`.
    """
    from .campaign import run_campaign as _run_campaign
    from .config.campaign import load_campaign

    from pwfc_files.folders import API

    import warnings

    from .config import distinct_warnings

    from .campaign import check_workers

    check_workers(workers, _labels or API)  # an option is checked before the config is read
    campaign = load_campaign(path, overrides, settings)
    for text in distinct_warnings([d.config for d in campaign.datasets]):
        if _warn is None:
            warnings.warn(text, UserWarning, stacklevel=2)
        else:  # pwfc run prints them
            _warn(text)
    return _run_campaign(campaign, Path(out), workers=workers, scheduler=scheduler, resume=resume, bars=_bars,
                         overwrite=overwrite, labels=_labels or API)


def predictor_config(config: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                     actuators_across: int | None = None):
    """The ``[predictor]`` that ``pwfc predict`` evaluates: that of ``config`` (a TOML file; of a
    campaign, its shared ``[predictor]``, the ``[[dataset]]`` entries left aside), or the defaults
    of an EOF predictor (``predictor.kind = "eof"``), with ``overrides``; the EOF regressor check
    uses the telemetry's DM grid (``actuators_across``)."""
    from .config import config_from_dict
    from .config.base import read_toml

    data = read_toml(config) if config is not None else {"predictor": {"kind": "eof"}}
    data.pop("dataset", None), data.pop("sweep", None)  # a campaign: its shared system
    settings = {"dm.actuators_across": int(actuators_across)} if actuators_across else {}
    cfg = config_from_dict(data, str(config or "the default predictor"), overrides, settings)
    if cfg.predictor is None:
        raise ConfigError(f"{config} has no [predictor] section: pwfc predict evaluates a predictor.")
    if cfg.predictor.kind not in ("eof", "rlmmse"):
        raise ConfigError(f"predictor.kind = {cfg.predictor.kind!r} is invalid here: pwfc predict evaluates "
                          "'eof' or 'rlmmse'.")
    return cfg.predictor


def predict(telemetry: str | Path, out: str | Path | None = None, config: str | Path | None = None,
            overrides: list[str] | tuple[str, ...] = (), frame_rate_hz: float | None = None,
            actuators=None, units: str | None = None, overwrite: bool = False, _labels: dict | None = None):
    """Evaluate a predictor offline on recorded POL telemetry, as ``pwfc predict``: train on the
    first ``predictor.training_frames`` frames, predict the rest at ``predictor.lag``, and compare
    with holding the last value (:mod:`e2e.offline`).

    Parameters
    ----------
    telemetry : str or Path
        An AOT FITS file, a pwfc ``telemetry.fits``, or a plain POL array (FITS or ``.npy``,
        frames x actuators) with ``frame_rate_hz``, ``actuators`` and ``units``
        (:func:`pipelines.pol_input.read_pol`).
    out : str or Path, optional
        Output folder (new, empty, or with ``overwrite`` its own): ``predict.json`` and the
        figure ``predict_psd.png``/``.pdf``. None: nothing is written.
    config, overrides
        The predictor (:func:`predictor_config`).

    Returns
    -------
    e2e.offline.OfflineResult
        ``summary`` (``rms_hold_nm``, ``rms_pred_nm``, ``gain``, ``gain_lo``, ``gain_hi``,
        ``train_frames``, ``test_frames``, ``spatial_bands``, ``temporal_bands``...) and the PSDs.
    """
    from pwfc_files.folders import API
    from pipelines.pol_input import read_pol

    from .io import OutputFolder
    from .offline import evaluate

    pol = read_pol(telemetry, frame_rate_hz, actuators, units)
    ctrl = predictor_config(config, overrides, pol.actuators_across)
    folder = OutputFolder(out, "predict", overwrite=overwrite, labels=_labels or API) if out is not None else None
    if folder is not None:
        folder.check()
    result = evaluate(pol, ctrl)
    if folder is not None:
        from pipelines import figures

        from .io import atomic_write_json

        with folder.writing():
            atomic_write_json(folder.root / "predict.json", result.summary)
            f = result.frequency_hz
            figures.psds({"POL": (f, result.psd_pol), "hold the last value": (f, result.psd_hold),
                          f"{ctrl.kind.upper()} prediction": (f, result.psd_pred)}, folder.root / "predict_psd",
                         title=f"Temporal error at a lag of {ctrl.lag:g} frames, on the test frames")
    return result


def calibrate_sky(sky: str | Path, config: str | Path, out: str | Path, seconds: float | None = None,
                  overwrite: bool = False, telemetry: str | Path | None = None, frame_rate_hz: float | None = None,
                  actuators=None, units: str | None = None, _labels: dict | None = None) -> dict:
    """The sky ``pwfc sky`` measured (its boiling time, its layers' Cn2 shares, r0), calibrated
    through the loop of ``config``, and with ``telemetry`` (the file ``pwfc sky`` read) the layers
    it missed found against the calibration runs, as ``pwfc sky-loop``
    (:func:`e2e.sky_loop.calibrate_sky`, whose docstring gives the parameters): returns
    ``sky_loop.json``."""
    from .sky_loop import calibrate_sky as calibrate

    return calibrate(sky, config, out, seconds, overwrite=overwrite, telemetry=telemetry, frame_rate_hz=frame_rate_hz,
                     actuators=actuators, units=units, _labels=_labels)
