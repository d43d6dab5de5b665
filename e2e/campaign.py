"""`pwfc run`: an observing campaign. Each ``[[dataset]]`` (each of its replicas) runs as on
sky (``e2e.observation``), then the pipelines (``pipelines.report``), as one task on a Dask cluster
(an embedded ``LocalCluster`` by default, or ``--scheduler ADDRESS``); then the campaign's
tables and figures are built from the datasets' files (``pipelines.campaign``).

Safety: a lock file keeps a second run out of DIR; a dataset is written in ``DIR/.work/NAME``
and renamed into ``DIR/NAME`` (a replica: ``DIR/NAME/rNN``) only when complete, and the manifest
(written atomically) marks it complete only then, so a run killed at any moment loses no
completed dataset or replica and leaves no half-written file in place; ``--resume`` skips the
completed ones, replica by replica. DIR is written only if it is new, empty or a campaign of
pwfc's (``pwfc_files.folders``): the manifest lists every file the run wrote (a dataset's before it
is moved in), ``--overwrite`` removes those and no other, and a dataset folder that pwfc did not
write is refused before the run starts. A task that fails is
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

from pipelines.campaign import CONTRAST_COLUMNS  # the campaign's tables are the pipelines'

from . import __version__
from .config.campaign import Campaign
from pwfc_files.folders import CLI, MANIFEST, Recorder

from .errors import UserError
from .io import OutputFolder, atomic_write_json

log = logging.getLogger(__name__)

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
    """Observe one dataset and reduce it in ``out_dir/.work/name``; returns its row, timings and
    the files written there (relative paths; the main process moves them into ``out_dir/name``).
    Runs in a Dask worker (top-level, so it pickles)."""
    from threadpoolctl import threadpool_limits

    from pipelines.report import build_report

    from .config import Config
    from .observation import observe

    cfg = Config.model_validate(config)
    out = Path(out_dir)
    work = _work_dir(out, name)
    shutil.rmtree(work, ignore_errors=True)  # DIR/.work is the run's own scratch folder
    work.mkdir(parents=True)
    progress = ProgressFile(_progress_path(out, name))
    with threadpool_limits(limits=1), Recorder(work).active() as written:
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
        row = summary_row(name, cfg, report)
        atomic_write_json(work / "dataset.json", {"name": name, "row": row, "timings": timings,
                                                   "observe_summary": summary})
    _progress_path(out, name).unlink(missing_ok=True)
    return {"name": name, "row": row, "timings": timings, "files": sorted(written.files)}


def _work_dir(out: Path, task: str) -> Path:
    return out / ".work" / task


def move_in(folder: OutputFolder, task: str, files: list[str]) -> None:
    """Move a task's files from ``DIR/.work/TASK`` into ``DIR/TASK``, listed in the manifest
    first: the files an older run of the task wrote there are removed, any other file stays, and
    one of those in the way of a new file is an error (the task fails, nothing is moved)."""
    out = folder.root
    work, final = _work_dir(out, task), out / task
    mine = [f"{task}/{rel}" for rel in files]
    in_the_way = [f for f in mine if f not in folder.files and os.path.lexists(out / f)]
    if in_the_way:
        raise folder.Error(f"'{out / in_the_way[0]}' was not written by pwfc, which never overwrites such a file: "
                           f"move it out of '{final}' and run again with {folder.labels['resume']}.")
    folder.remove(sorted(f for f in folder.files if f.startswith(task + "/")))  # the task's older files
    folder.add(mine)
    if not os.path.lexists(final):  # the common case: one rename, the dataset appears whole
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(work, final)
        return
    for rel in files:  # someone else's files are in DIR/TASK: ours go in beside them
        (final / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(work / rel, final / rel)
    shutil.rmtree(work, ignore_errors=True)


def _progress_path(out: Path, task: str) -> Path:
    return out / ".work" / f"{task.replace('/', '.')}.progress"


def _write_contrast_csv(dataset_dir: Path) -> None:
    """DATASET/contrast.csv with the campaign's columns, from the report's contrast.csv."""
    from pipelines import io as pio

    table = pio.read_csv(dataset_dir / "report" / "contrast.csv")
    missing = [c for c in CONTRAST_COLUMNS if c not in table]
    if missing:
        raise ValueError(f"the report's contrast.csv lacks {missing}")
    pio.write_csv(dataset_dir / "contrast.csv", {c: table[c] for c in CONTRAST_COLUMNS})


def summary_row(name: str, cfg, report: dict) -> dict:
    """One row of summary.csv for a run: the paper's Table 1 columns with the intervals
    (``pipelines.campaign.SUMMARY_COLUMNS``), from its report and config."""
    table1 = report.get("table1", {})
    p = cfg.predictor
    row = {"dataset": name, "protocol": cfg.observation.protocol, "replicas": 1}
    for key in ("filt_median_ratio", "filt_median_ratio_lo", "filt_median_ratio_hi", "filt_std_ratio",
                "full_median_ratio", "full_std_ratio", "ref_median_ratio", "ref_std_ratio"):
        row[key] = table1.get(key)
    for key in ("contrast_gain_3lod", "log_gain_3_7lod"):
        for tail in ("", "_lo", "_hi", "_lo95", "_hi95"):
            row[key + tail] = report.get(key + tail)
    for key in ("frames_int", "frames_pred", "rotation_int_deg", "rotation_pred_deg"):  # the halves compared
        row[key] = report.get(key)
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
        "datasets": {task: {"index": d.index, "dataset": d.name, "seed": cfg.seed, "status": "pending",
                            "config": cfg.model_dump(mode="json")}
                     for d in campaign.datasets for task, cfg in d.tasks()},
        "stages_s": {},
    }


class CampaignFolder(OutputFolder):
    """DIR of ``pwfc run`` (``pwfc_files.folders``): continued with ``resume``; a dataset's
    folder that exists must be pwfc's (hold files the manifest lists)."""

    def __init__(self, out: Path, campaign: Campaign, *, resume: bool = False, overwrite: bool = False,
                 labels: dict = CLI):
        super().__init__(out, "run", overwrite=overwrite, resume=resume, resumable=True, scratch=(".lock",),
                         labels=labels)
        self.campaign = campaign

    def check(self) -> None:
        super().check()
        if not os.path.lexists(self.root):
            return
        for d in self.campaign.datasets:
            for rel in dict.fromkeys([d.name, *(task for task, _ in d.tasks())]):
                path = self.root / rel
                if os.path.lexists(path) and not self.owns_dir(rel):
                    raise self.Error(f"'{path}' exists but pwfc did not write it (its {MANIFEST} does not list it), "
                                     f"so pwfc will not write dataset '{d.name}' there: move it away or rename the "
                                     "dataset.")

    def products(self) -> list[str]:
        """The listed files of the campaign's tables and figures (rebuilt by every run)."""
        replicated = {d.name for d in self.campaign.datasets if d.replicas > 1}
        return sorted(f for f in self.files if ("/" not in f and f not in (MANIFEST, "pwfc.log"))
                      or (f.count("/") == 1 and f.endswith("/contrast.csv") and f.split("/")[0] in replicated))


def load_manifest(folder: CampaignFolder) -> dict:
    """A new manifest for ``folder.campaign``; with ``resume``, the runs the older manifest
    marks complete, with the same config and their files in place, stay complete."""
    fresh = new_manifest(folder.campaign)
    manifest = folder.previous if folder.resume else None
    if not manifest:
        return fresh
    for name, entry in fresh["datasets"].items():
        old = manifest.get("datasets", {}).get(name)
        if old and old.get("status") == "complete" and old.get("config") == entry["config"] \
                and f"{name}/dataset.json" in folder.files and (folder.root / name / "dataset.json").exists():
            fresh["datasets"][name] = old
    fresh["stages_s"] = manifest.get("stages_s", {})
    return fresh


# -- the campaign --------------------------------------------------------------------------------
def connect_scheduler(scheduler: str):
    """A Dask client of an existing scheduler at ``scheduler``; a malformed or unreachable address
    is one sentence (UserError)."""
    import socket

    from distributed import Client
    from distributed.comm import parse_address, parse_host_port

    try:
        protocol, location = parse_address(scheduler)
        if protocol in ("tcp", "tls"):  # a host no name server knows is refused at once, not after the timeout
            socket.getaddrinfo(*parse_host_port(location))
        return Client(scheduler, timeout=30)
    except socket.gaierror:
        raise UserError(f"cannot reach the Dask scheduler {scheduler!r}: its host is not known.") from None
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise UserError(f"cannot reach the Dask scheduler {scheduler!r}: {exc}") from None


def max_workers() -> int:
    """The most local worker processes a run may start: four per core (choice: more only share the
    cores and multiply the memory; 1e18 would fork until the machine runs out)."""
    return 4 * (os.cpu_count() or 1)


def check_workers(workers, labels: dict = CLI) -> None:
    """A worker count (None: one per core) an integer from 1 to :func:`max_workers`, or one
    sentence naming the option."""
    if workers is None:
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= max_workers():
        raise UserError(f"{labels['workers']} = {workers!r} is invalid: it must be a whole number of processes from "
                        f"1 to {max_workers()} (four per core of this machine).")


def local_cluster(workers: int | None, n_tasks: int):
    """A Dask client of a LocalCluster of ``workers`` single-threaded processes (default: one per
    core, at most one per task), and the cluster."""
    from distributed import Client, LocalCluster

    n = workers or max(1, min(os.cpu_count() or 1, n_tasks))
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                           env=env, silence_logs=logging.WARNING)
    return Client(cluster), cluster


def run_campaign(campaign: Campaign, out: Path, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, bars: Callable | None = None, overwrite: bool = False,
                 labels: dict = CLI) -> dict:
    """Run every dataset not yet complete, then the campaign's products; returns the manifest.
    ``out`` is checked, and ``scheduler`` reached, before anything is written (``CampaignFolder``)."""
    out = Path(out)
    check_workers(workers, labels)
    folder = CampaignFolder(out, campaign, resume=resume, overwrite=overwrite, labels=labels)
    folder.check()
    remote = connect_scheduler(scheduler) if scheduler else None
    try:
        folder.make()
        return _run_campaign(campaign, out, folder, workers, remote, bars)
    finally:
        if remote is not None:
            remote.close()


def _run_campaign(campaign: Campaign, out: Path, folder: CampaignFolder, workers: int | None, remote, bars) -> dict:
    from distributed import as_completed

    with directory_lock(out), folder.writing(), _log_to(folder, out / "pwfc.log"):
        manifest = folder.data = load_manifest(folder)
        folder.save()
        tasks = [(task, cfg) for d in campaign.datasets for task, cfg in d.tasks()]
        todo = [(task, cfg) for task, cfg in tasks if manifest["datasets"][task]["status"] != "complete"]
        log.info("campaign %s: %d datasets (%d runs), %d runs to do", campaign.source, len(campaign.datasets),
                 len(tasks), len(todo))
        shutil.rmtree(out / ".work", ignore_errors=True)
        t0 = time.perf_counter()
        if todo:
            client, cluster = (remote, None) if remote is not None else local_cluster(workers, len(todo))
            try:
                _run_tasks(client, as_completed, todo, folder, bars)
            finally:
                if cluster is not None:
                    client.close()
                    cluster.close()
        manifest["stages_s"]["datasets"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        folder.remove(folder.products())  # the older tables and figures: none stays beside the new ones
        build_campaign_products(campaign, out, manifest)
        manifest["stages_s"]["campaign_products"] = time.perf_counter() - t1
        folder.save()
        shutil.rmtree(out / ".work", ignore_errors=True)
    return manifest


def _run_tasks(client, as_completed, todo: list[tuple[str, object]], folder: CampaignFolder, bars) -> None:
    out, manifest = folder.root, folder.data
    futures = {}
    for task, cfg in todo:
        manifest["datasets"][task]["status"] = "running"
        fut = client.submit(run_dataset, cfg.model_dump(mode="json"), task, str(out), key=f"dataset-{task}",
                            retries=1, pure=False)
        futures[fut] = task
    folder.save()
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
            task = futures[fut]
            entry = manifest["datasets"][task]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - any failure of a task is reported, never dropped
                entry.update(status="failed", error=f"{type(exc).__name__}: {exc}")
                log.error("dataset %s failed after a retry: %s\n%s", task, exc,
                          "".join(traceback.format_exception(exc)))
            else:
                if "error" not in result:
                    try:
                        move_in(folder, task, result["files"])
                    except UserError as exc:
                        result = {"error": f"{type(exc).__name__}: {exc}"}
                if "error" in result:
                    entry.update(status="failed", error=result["error"])
                    log.error("dataset %s failed: %s", task, result["error"])
                else:
                    entry.update(status="complete", timings=result["timings"], row=result["row"])
                    log.info("dataset %s complete in %.0f s", task, sum(result["timings"].values()))
            done += 1
            folder.save()
            if progress:
                progress.finish(task, entry["status"])
    if progress:
        progress.close()


@contextmanager
def _log_to(folder: OutputFolder, path: Path):
    folder.claim(path)  # listed before the file is opened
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
    """summary.csv and the campaign figures (``pipelines.campaign``), from the datasets all of
    whose runs are complete."""
    from pipelines.campaign import build_campaign_products as build

    done = lambda task: manifest["datasets"][task]["status"] == "complete"
    complete = [d for d in campaign.datasets if all(done(t) for t, _ in d.tasks())]
    manifest["summary"] = build(out, [(d.name, d.replicas) for d in complete],
                                sweeps={d.name: d.sweep for d in complete if d.sweep is not None})
