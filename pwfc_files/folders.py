"""Output folders: pwfc never deletes or overwrites a file it did not write.

Every command that writes a folder (``pwfc run``, ``simulate``, ``observe``, ``contrast``,
``report`` and their Python functions) writes it through an :class:`OutputFolder`, whose
``manifest.json`` names the command and lists, relative to the folder, every file the command
wrote there. A file is listed before it appears under its name (the atomic writers of
:mod:`pwfc_files.atomic` and ``e2e.io`` call :func:`claim`), so even a killed run lists its files. The
rules:

* an existing folder is written into only if it is empty or holds the manifest of the same
  command; anything else is refused with one sentence, before anything is written;
* a folder of the same command is written again only with ``--overwrite`` (which first removes
  the files its manifest lists, and only those, with the temporary files of their atomic
  writes, so no file of the older output stays beside the new ones) or, for ``pwfc run``,
  ``--resume``;
* while a command writes, it replaces no file it did not list: such a file (dropped into the
  folder by someone) stops the command with one sentence instead.

This module uses the standard library only, so that checking a folder costs nothing.
"""
from __future__ import annotations

import contextlib
import contextvars
import json
import os
import uuid
from pathlib import Path, PurePosixPath
from typing import Iterable, Iterator

from .errors import InputError

MANIFEST = "manifest.json"

#: the names ``pwfc run`` uses for its own files in DIR (a dataset may not take one of them)
CAMPAIGN_FILES = (MANIFEST, "summary.csv", "pwfc.log", ".work", ".lock")
#: the stems of the campaign figures, DIR/STEM.png and DIR/STEM.pdf (``pipelines.campaign``)
CAMPAIGN_FIGURES = ("contrast_curves", "contrast_gains", "rms_histograms", "rms_timeseries", "psd")
#: the spelling of the options in the sentences: the command line's, or the Python API's
CLI = {"out": "--out", "overwrite": "--overwrite", "resume": "--resume", "workers": "--workers",
       "seconds": "--seconds", "aot": "--aot"}
API = {"out": "out", "overwrite": "overwrite=True", "resume": "resume=True", "workers": "workers",
       "seconds": "seconds =", "aot": "aot ="}


def campaign_names() -> frozenset[str]:
    """Every name ``pwfc run`` writes in DIR for itself (lower case)."""
    return frozenset(n.lower() for n in CAMPAIGN_FILES) | {f"{s}.{e}" for s in CAMPAIGN_FIGURES for e in ("png", "pdf")}


class DamagedManifest:
    """A manifest of pwfc's that cannot be trusted, and why (a phrase)."""

    def __init__(self, problem: str):
        self.problem = problem


def manifest_problem(data: dict) -> DamagedManifest | None:
    """What makes a campaign manifest (``pwfc run``'s, with ``datasets``) unusable for
    ``--resume``: each dataset a table with a string ``status`` and a table ``config``, the
    stage times a table of numbers; None when it is sound (or not a campaign's)."""
    if data.get("command") != "run":
        return None
    datasets = data.get("datasets", {})
    if not isinstance(datasets, dict):
        return DamagedManifest("its 'datasets' is not a table")
    for name, entry in datasets.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("status"), str) \
                or not isinstance(entry.get("config", {}), dict):
            return DamagedManifest(f"its dataset '{name}' is not a table with a status and a config")
    stages = data.get("stages_s", {})
    if not isinstance(stages, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                               for v in stages.values()):
        return DamagedManifest("its 'stages_s' is not a table of seconds")
    return None


class OutputFolderError(InputError):
    """An output folder pwfc may not write into, or a file in it that pwfc did not write."""


_ACTIVE: contextvars.ContextVar[tuple] = contextvars.ContextVar("pwfc_output_folders", default=())


def claim(path: str | os.PathLike) -> None:
    """Called by every writer before it writes ``path``: each folder being written that holds
    ``path`` lists it (saving its manifest first), or refuses it if a file there was not
    written by pwfc."""
    for recorder in _ACTIVE.get():
        recorder.claim(Path(path))


def _safe_relative(entry) -> str | None:
    """A manifest entry as a relative POSIX path inside the folder, or None (never acted upon)."""
    if not isinstance(entry, str) or not entry or "\\" in entry or "\0" in entry:
        return None
    p = PurePosixPath(entry)
    if p.is_absolute() or any(part in ("", ".", "..") for part in entry.split("/")):
        return None
    return p.as_posix()


class Recorder:
    """Lists the files written under ``root`` while active (:meth:`active`) and refuses to
    replace one it did not list that is already there. The Dask tasks of ``pwfc run`` record
    their dataset's files this way; :class:`OutputFolder` adds the manifest."""

    Error = OutputFolderError

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.files: set[str] = set()
        self._real_root: Path | None = None

    def relative(self, path: Path) -> str | None:
        """``path`` relative to the folder (POSIX), or None when it lies outside."""
        real_root = self._real_root or self.root.resolve()
        parent = path.parent.resolve()
        try:
            rel = (parent / path.name).relative_to(real_root)
        except ValueError:
            return None
        return rel.as_posix() if rel.parts else None

    def claim(self, path: Path) -> None:
        rel = self.relative(path)
        if rel is None or rel in self.files:
            return
        if os.path.lexists(path):
            raise self.Error(f"'{path}' was not written by pwfc, which never overwrites such a file: move it out "
                             f"of '{self.root}' and run again.")
        self.files.add(rel)
        self.listed(rel)

    def listed(self, rel: str) -> None:
        """A new file is about to be written (the manifest is saved here)."""

    @contextlib.contextmanager
    def active(self) -> Iterator["Recorder"]:
        self._real_root = self.root.resolve()
        token = _ACTIVE.set(_ACTIVE.get() + (self,))
        try:
            yield self
        finally:
            _ACTIVE.reset(token)


class OutputFolder(Recorder):
    """The output folder of one command (module docstring). ``check`` refuses a folder the
    command may not write into, writing nothing; ``writing`` creates it, removes the older
    output's files when overwriting, and lists every file written while it is active in
    ``manifest.json`` (with ``data``, the command's own manifest keys).

    ``resumable``: the command continues its own output with ``resume``; then the files of the
    older manifest stay listed and in place. ``scratch``: entries of the folder that are the
    command's own bookkeeping (``pwfc run``'s lock file) and do not make it someone else's."""

    def __init__(self, path: str | os.PathLike, command: str, *, overwrite: bool = False, resume: bool = False,
                 resumable: bool = False, scratch: Iterable[str] = (), labels: dict = CLI):
        super().__init__(path)
        self.command, self.overwrite, self.resume, self.resumable = command, overwrite, resume, resumable
        self.scratch, self.labels = tuple(scratch), labels
        self.previous: dict | None = None  # the manifest found in the folder (ours), if any
        self.data: dict = {}

    # -- before anything is written -------------------------------------------------------------
    def _name(self) -> str:
        return f"{self.labels['out']} '{self.root}'"

    def check(self) -> None:
        """Raise :class:`OutputFolderError` (one sentence naming the folder) unless the command
        may write into it; reads the older manifest, writes nothing."""
        out, L = self.root, self.labels
        if self.overwrite and self.resume:
            raise self.Error(f"{L['overwrite']} and {L['resume']} exclude each other: give one.")
        self.previous = None
        if not os.path.lexists(out):
            parent = next(p for p in out.absolute().parents if p.exists())
            if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
                raise self.Error(f"cannot create the output folder '{out}': '{parent}' is not a writable directory.")
            return
        if not out.is_dir():
            raise self.Error(f"{self._name()} exists and is not a directory.")
        if not os.access(out, os.W_OK | os.X_OK):
            raise self.Error(f"{self._name()} is not writable.")
        entries = [e for e in os.listdir(out) if e not in self.scratch]
        if not entries:
            return
        manifest = self._read_manifest()
        if isinstance(manifest, DamagedManifest):
            raise self.Error(f"'{out / MANIFEST}' is damaged ({manifest.problem}), so pwfc cannot tell the files it "
                             "wrote from yours: restore it, or choose a new or empty folder.")
        if manifest is None:
            raise self.Error(f"{self._name()} is not empty and holds no pwfc output, so pwfc will not write into it: "
                             "choose a new or empty folder.")
        if manifest == "legacy":
            raise self.Error(f"{self._name()} holds the output of an older pwfc that did not list the files it "
                             "wrote, so pwfc cannot tell them from yours: choose a new or empty folder.")
        if manifest["command"] != self.command:
            raise self.Error(f"{self._name()} holds the output of pwfc {manifest['command']}, not of pwfc "
                             f"{self.command}: choose another folder.")
        if not (self.overwrite or (self.resume and self.resumable)):
            more = f"{L['resume']} to continue it, " if self.resumable else ""
            raise self.Error(f"{self._name()} already holds the output of pwfc {self.command}: add {more}"
                             f"{L['overwrite']} to replace it (only the files pwfc listed in its {MANIFEST} are "
                             "removed), or choose another folder.")
        self.previous = manifest
        self.files = {f for f in (_safe_relative(e) for e in manifest["files"]) if f}

    def _read_manifest(self) -> dict | str | DamagedManifest | None:
        """The folder's manifest if pwfc wrote it, ``"legacy"`` for a campaign manifest of a
        pwfc that did not list its files, a :class:`DamagedManifest` for one of pwfc's that is
        damaged (truncated, or a key of the wrong type), else None (no manifest of pwfc's)."""
        path = self.root / MANIFEST
        try:
            text = path.read_bytes()
        except OSError:
            return None
        try:
            data = json.loads(text.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            return DamagedManifest("not valid JSON") if b"pwfc_version" in text else None
        if not isinstance(data, dict) or "pwfc_version" not in data:
            return None
        if "command" not in data and "files" not in data:
            return "legacy" if "datasets" in data else None
        if not isinstance(data.get("command"), str):
            return DamagedManifest("its 'command' is not a string")
        if not isinstance(data.get("files"), list):
            return DamagedManifest("its 'files' is not a list")
        return manifest_problem(data) or data

    def owns_dir(self, rel: str) -> bool:
        """Whether the entry ``rel`` of the folder is a directory that holds files pwfc listed."""
        return any(f.startswith(rel + "/") for f in self.files)

    # -- writing --------------------------------------------------------------------------------
    def make(self) -> None:
        """Create the folder (and its parents)."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise self.Error(f"cannot create the output folder '{self.root}': {exc.strerror}.") from None

    @contextlib.contextmanager
    def writing(self) -> Iterator["OutputFolder"]:
        """Check (again), create the folder, remove the older output's files when overwriting,
        save the manifest, and list every file written until the end."""
        self.check()
        created = not os.path.lexists(self.root)
        self.make()
        with self.active():
            if self.overwrite and self.previous is not None:
                self.remove(sorted(self.files))
            self.files.add(MANIFEST)
            self.save()
            try:
                yield self
            except BaseException:
                if self.files == {MANIFEST} and os.listdir(self.root) == [MANIFEST]:
                    (self.root / MANIFEST).unlink()  # nothing was written: nothing stays
                    if created:
                        self.root.rmdir()
                else:
                    self.save()
                raise
            self.save()

    def listed(self, rel: str) -> None:
        if rel != MANIFEST:
            self.save()

    def add(self, rels: Iterable[str]) -> None:
        """List files about to appear in the folder (moved in from elsewhere) and save."""
        self.files.update(r for r in (_safe_relative(r) for r in rels) if r)
        self.save()

    def remove(self, rels: Iterable[str]) -> None:
        """Remove the listed files ``rels`` (never a directory, nothing outside the folder), the
        temporary files of their atomic writes, then the folders they leave empty; unlist them."""
        real_root = self.root.resolve()
        dirs = set()
        for rel in rels:
            if rel not in self.files or rel == MANIFEST:
                continue
            path = self.root / rel
            if self.relative(path) != rel:  # a folder on the way was replaced by a link out of the folder
                continue
            for p in [path, *path.parent.glob(f".{_glob_escape(path.name)}.*.tmp")]:
                if os.path.lexists(p) and (p.is_symlink() or not p.is_dir()):
                    p.unlink()
            self.files.discard(rel)
            dirs.update(path.parents)
        for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
            if d.resolve() != real_root and real_root in d.resolve().parents:
                with contextlib.suppress(OSError):
                    d.rmdir()  # only if empty
        self.save()

    def save(self) -> None:
        """Write ``manifest.json`` atomically (the enclosing folders being written list it)."""
        path = self.root / MANIFEST
        for recorder in _ACTIVE.get():
            if recorder is not self:
                recorder.claim(path)
        from .atomic import json_clean  # NaN as null, numpy numbers as numbers: as every JSON file of pwfc

        data = {**self.data, "pwfc_version": self.data.get("pwfc_version") or _version(), "command": self.command,
                "files": sorted(self.files | {MANIFEST})}
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            tmp.write_text(json.dumps(json_clean(data), indent=2) + "\n")
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("pwfc")
    except metadata.PackageNotFoundError:
        return "unknown"
