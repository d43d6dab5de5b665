"""`pwfc run`: an observing campaign. Each ``[[dataset]]`` runs as on sky (integrator half, swap,
predictor half, ``e2e.observe``), then the pipelines (``pipelines.report``), as one task on a Dask
cluster (an embedded ``LocalCluster`` by default, or ``--scheduler ADDRESS``); then the campaign's
tables and figures are built from the datasets' files.

Safety: a lock file keeps a second run out of DIR; a dataset is written in ``DIR/.work/NAME``
and renamed into ``DIR/NAME`` only when complete, and the manifest (written atomically) marks
it complete only then, so a run killed at any moment loses no completed dataset and leaves no
half-written file in place; ``--resume`` skips the completed datasets. A task that fails is
retried once (a lost worker, a crash) and then reported as failed, never dropped; a deterministic
failure of the dataset itself (e.g. an unstable loop) is reported at once.

Reproducibility: every dataset has its own seed (given, or derived from the campaign seed and its
index), and each task runs with single-threaded BLAS, so summary.csv is the same whatever the
number of workers.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .config.campaign import Campaign, Dataset
from .errors import UserError
from .io import atomic_path, atomic_write_json

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ("dataset", "filt_median_ratio", "filt_std_ratio", "full_median_ratio", "full_std_ratio",
                   "ref_median_ratio", "ref_std_ratio", "contrast_gain_3lod", "gain", "mixing", "ho_gain",
                   "cutoff_lod", "order", "integrator_ho_gain", "integrator_cutoff_lod")
CONTRAST_COLUMNS = ("sep_lod", "sep_arcsec", "noise_integrator", "noise_predictor", "contrast_integrator",
                    "contrast_predictor", "gain")
PACKAGES = ("numpy", "scipy", "hcipy", "vip_hci", "astropy", "pydantic", "dask", "distributed", "numba", "pyfftw",
            "matplotlib")


# -- the lock -----------------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def directory_lock(out: Path):
    """Exclusive use of ``out``: a lock file with the owner's host and pid. A lock left by a dead
    process of this host is taken over; a live owner is a clear error."""
    lock = out / ".lock"
    me = {"host": socket.gethostname(), "pid": os.getpid(), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            break
        except FileExistsError:
            try:
                owner = json.loads(lock.read_text())
            except (OSError, ValueError):
                owner = {}
            if owner.get("host") == me["host"] and isinstance(owner.get("pid"), int) and not _pid_alive(owner["pid"]):
                log.warning("taking over the lock of a dead run (pid %s)", owner["pid"])
                lock.unlink(missing_ok=True)
                continue
            raise UserError(f"'{out}' is in use by another pwfc run (pid {owner.get('pid', '?')} on "
                            f"{owner.get('host', '?')} since {owner.get('since', '?')}); wait for it, or remove "
                            f"{lock} if that run is gone.") from None
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


# -- one dataset (a Dask task) -------------------------------------------------------------------
class ProgressFile:
    """Frames done by a task, written to a small file the main process polls (at most ~2 Hz)."""

    def __init__(self, path: Path):
        self.path, self.done, self._last = path, 0, 0.0

    def __call__(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if now - self._last > 0.5:
            self._last = now
            try:
                self.path.write_text(str(self.done))
            except OSError:
                pass


def run_dataset(config: dict, name: str, out_dir: str) -> dict:
    """Observe one dataset, reduce it, and move it into ``out_dir/name``; returns its row and
    timings. Runs in a Dask worker (top-level, so it pickles)."""
    from threadpoolctl import threadpool_limits

    from pipelines.report import build_report

    from .config import Config
    from .observe import observe

    cfg = Config.model_validate(config)
    out = Path(out_dir)
    work = out / ".work" / name
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    progress = ProgressFile(out / ".work" / f"{name}.progress")
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        try:
            summary = observe(cfg, work, progress=progress)
        except UserError as exc:  # deterministic (e.g. an unstable loop): retrying cannot help
            shutil.rmtree(work, ignore_errors=True)
            return {"name": name, "error": f"{type(exc).__name__}: {exc}"}
        t1 = time.perf_counter()
        report = build_report(work)
        t2 = time.perf_counter()
    timings = {"observe_s": t1 - t0, "pipelines_s": t2 - t1}
    _write_contrast_csv(work)
    row = summary_row(name, cfg, report.get("table1", {}), report.get("gain_at_3_lod"))
    atomic_write_json(work / "dataset.json", {"name": name, "row": row, "timings": timings,
                                               "observe_summary": summary})
    final = out / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(work, final)
    (out / ".work" / f"{name}.progress").unlink(missing_ok=True)
    return {"name": name, "row": row, "timings": timings}


def _write_contrast_csv(dataset_dir: Path) -> None:
    """DATASET/contrast.csv with the campaign's columns, from the report's contrast.csv."""
    from pipelines import io as pio

    table = pio.read_csv(dataset_dir / "report" / "contrast.csv")
    missing = [c for c in CONTRAST_COLUMNS if c not in table]
    if missing:
        raise ValueError(f"the report's contrast.csv lacks {missing}")
    pio.write_csv(dataset_dir / "contrast.csv", {c: table[c] for c in CONTRAST_COLUMNS})


def summary_row(name: str, cfg, table1: dict, gain_3lod) -> dict:
    """One row of summary.csv: the paper's Table 1 columns for a dataset."""
    p = cfg.predictor
    row = {"dataset": name}
    for key in SUMMARY_COLUMNS[1:7]:
        row[key] = table1.get(key)
    row["contrast_gain_3lod"] = table1.get("contrast_gain_3lod", gain_3lod)
    row.update(gain=p.gain, mixing=p.mixing, ho_gain=p.ho_gain, cutoff_lod=p.cutoff_lod, order=p.order,
               integrator_ho_gain=cfg.controller.ho_gain, integrator_cutoff_lod=cfg.controller.cutoff_lod)
    return row


# -- the manifest --------------------------------------------------------------------------------
def package_versions() -> dict:
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name.replace("_", "-"))
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def new_manifest(campaign: Campaign) -> dict:
    return {
        "pwfc_version": __version__,
        "config_file": campaign.source,
        "packages": package_versions(),
        "campaign_seed": campaign.base.seed,
        "datasets": {d.name: {"index": d.index, "seed": d.config.seed, "status": "pending",
                              "config": d.config.model_dump(mode="json")} for d in campaign.datasets},
        "stages_s": {},
    }


def load_manifest(out: Path, campaign: Campaign, resume: bool) -> dict:
    path = out / "manifest.json"
    if not path.exists():
        return new_manifest(campaign)
    if not resume:
        raise UserError(f"'{out}' already holds a campaign (manifest.json): add --resume to continue it, "
                        "or choose another --out.")
    manifest = json.loads(path.read_text())
    fresh = new_manifest(campaign)
    for name, entry in fresh["datasets"].items():
        old = manifest.get("datasets", {}).get(name)
        if old and old.get("status") == "complete" and old.get("config") == entry["config"] \
                and (out / name / "dataset.json").exists():
            fresh["datasets"][name] = old
    fresh["stages_s"] = manifest.get("stages_s", {})
    return fresh


# -- the campaign --------------------------------------------------------------------------------
def make_client(workers: int | None, scheduler: str | None, n_tasks: int):
    """A Dask client: the given scheduler, or a LocalCluster of ``workers`` single-threaded
    processes (default: one per core, at most one per task)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=30), None
        except (OSError, TimeoutError) as exc:
            raise UserError(f"cannot reach the Dask scheduler {scheduler!r}: {exc}") from None
    n = workers or max(1, min(os.cpu_count() or 1, n_tasks))
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                           env=env, silence_logs=logging.WARNING)
    return Client(cluster), cluster


def run_campaign(campaign: Campaign, out: Path, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, bars: Callable | None = None) -> dict:
    """Run every dataset not yet complete, then the campaign's products; returns the manifest."""
    from distributed import as_completed

    out.mkdir(parents=True, exist_ok=True)
    with directory_lock(out), _log_to(out / "pwfc.log"):
        manifest = load_manifest(out, campaign, resume)
        _save(out, manifest)
        todo = [d for d in campaign.datasets if manifest["datasets"][d.name]["status"] != "complete"]
        log.info("campaign %s: %d datasets, %d to run", campaign.source, len(campaign.datasets), len(todo))
        shutil.rmtree(out / ".work", ignore_errors=True)
        t0 = time.perf_counter()
        if todo:
            client, cluster = make_client(workers, scheduler, len(todo))
            try:
                _run_tasks(client, as_completed, todo, out, manifest, bars)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
        manifest["stages_s"]["datasets"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        build_campaign_products(campaign, out, manifest)
        manifest["stages_s"]["campaign_products"] = time.perf_counter() - t1
        _save(out, manifest)
        shutil.rmtree(out / ".work", ignore_errors=True)
    return manifest


def _run_tasks(client, as_completed, todo: list[Dataset], out: Path, manifest: dict, bars) -> None:
    futures = {}
    for d in todo:
        manifest["datasets"][d.name]["status"] = "running"
        fut = client.submit(run_dataset, d.config.model_dump(mode="json"), d.name, str(out), key=f"dataset-{d.name}",
                            retries=1, pure=False)
        futures[fut] = d
    _save(out, manifest)
    progress = bars(todo) if bars else None
    pending = as_completed(list(futures))
    done = 0
    while done < len(futures):
        batch = pending.next_batch(block=False)
        if progress:
            progress.poll(out)
        if not batch:
            time.sleep(0.5)
            continue
        for fut in batch:
            d = futures[fut]
            entry = manifest["datasets"][d.name]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - any failure of a task is reported, never dropped
                entry.update(status="failed", error=f"{type(exc).__name__}: {exc}")
                log.error("dataset %s failed after a retry: %s\n%s", d.name, exc,
                          "".join(traceback.format_exception(exc)))
            else:
                if "error" in result:
                    entry.update(status="failed", error=result["error"])
                    log.error("dataset %s failed: %s", d.name, result["error"])
                else:
                    entry.update(status="complete", timings=result["timings"], row=result["row"])
                    log.info("dataset %s complete in %.0f s", d.name, sum(result["timings"].values()))
            done += 1
            _save(out, manifest)
            if progress:
                progress.finish(d.name, entry["status"])
    if progress:
        progress.close()


def _save(out: Path, manifest: dict) -> None:
    atomic_write_json(out / "manifest.json", manifest)


@contextmanager
def _log_to(path: Path):
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.setLevel(logging.INFO)
    root = logging.getLogger()
    quiet = logging.getLogger("distributed")
    old_level, old_quiet = root.level, quiet.level
    root.addHandler(handler)
    root.setLevel(min(old_level, logging.INFO) if old_level else logging.INFO)
    quiet.setLevel(logging.WARNING)  # the cluster's chatter stays out of the log
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        quiet.setLevel(old_quiet)
        handler.close()


# -- campaign products ---------------------------------------------------------------------------
def build_campaign_products(campaign: Campaign, out: Path, manifest: dict) -> None:
    """summary.csv and the campaign figures, from the completed datasets' files only."""
    from pipelines import figures
    from pipelines import io as pio
    from pipelines import telemetry as ptel

    complete = [d for d in campaign.datasets if manifest["datasets"][d.name]["status"] == "complete"]
    rows = [manifest["datasets"][d.name]["row"] for d in complete]
    _write_summary_csv(out / "summary.csv", rows)
    if not complete:
        return
    curves, gains, filt, full, psd = {}, {}, {}, {}, {}
    series = []
    for d in complete:
        table = pio.read_csv(out / d.name / "contrast.csv")
        sep = table["sep_lod"]
        curves[f"{d.name} integrator"] = (sep, table["contrast_integrator"])
        curves[f"{d.name} predictor"] = (sep, table["contrast_predictor"])
        gains[d.name] = (sep, table["gain"])
        tel = {h: pio.read_telemetry(out / d.name / h / "telemetry.fits") for h in ("integrator", "predictor")}
        for h, t in tel.items():
            series.append((d.name, h, t))
        for name, store in (("cl_filt_nm", filt), ("cl_full_nm", full)):
            a, b = tel["integrator"].streams[name], tel["predictor"].streams[name]
            bins = ptel.shared_bins(a, b)
            store[f"{d.name} integrator"] = ptel.normalized_histogram(a, bins)
            store[f"{d.name} predictor"] = ptel.normalized_histogram(b, bins)
        for h, t in tel.items():
            if "CL_FILT" in t.vectors and t.vectors["CL_FILT"].shape[0] >= 8:
                psd[f"CL {d.name} {h}"] = ptel.vector_psd_nm(t.vectors["CL_FILT"], t.frame_rate_hz,
                                                             t.v2opd_um_per_volt, t.decimate["CL_FILT"])
    xlabel = r"separation [$\lambda/D$]"
    figures.contrast_curves(curves, out / "contrast_curves", xlabel=xlabel)
    sep_all = next(iter(gains.values()))[0]
    if all(np.array_equal(s, sep_all) for s, _ in gains.values()):
        grid, on_grid = sep_all, {k: g for k, (_, g) in gains.items()}
    else:  # datasets with other separations: one shared axis, NaN outside each one's range
        grid = np.unique(np.concatenate([s for s, _ in gains.values()]))
        on_grid = {k: np.interp(grid, s, g, left=np.nan, right=np.nan) for k, (s, g) in gains.items()}
    figures.contrast_gain(grid, on_grid, out / "contrast_gains", xlabel=xlabel, mark_at=3.0)
    figures.rms_histograms(filt, full, out / "rms_histograms")
    _campaign_timeseries(series, out / "rms_timeseries")
    if psd:
        figures.psds(psd, out / "psd")


def _campaign_timeseries(series: list, stem: Path) -> None:
    """All datasets' CL_filt and CL_full one after the other, predictor halves shaded."""
    from pipelines import figures
    from pipelines import telemetry as ptel

    times, filt, full, on = [], [], [], []
    offset = 0.0
    for _, half, t in series:
        s = t.streams
        ts = s["time_s"] - s["time_s"][0] + offset
        times.append(ts)
        filt.append(s["cl_filt_nm"])
        full.append(s["cl_full_nm"])
        on.append(np.full(ts.size, half == "predictor"))
        offset = ts[-1] + 1.0 / t.frame_rate_hz
    time_s = np.concatenate(times)
    mask = np.concatenate(on)
    figures.rms_timeseries(time_s, np.concatenate(filt), np.concatenate(full), ptel.true_intervals(time_s, mask),
                           stem)


def _write_summary_csv(path: Path, rows: list[dict]) -> None:
    def fmt(v):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "nan"
        return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)

    with atomic_path(path) as tmp:
        lines = [",".join(SUMMARY_COLUMNS)] + [",".join(fmt(r.get(c)) for c in SUMMARY_COLUMNS) for r in rows]
        tmp.write_text("\n".join(lines) + "\n")
