"""User-facing errors: the command line prints their one-sentence message and exits with status 2."""
from pwfc_files.folders import OutputFolderError


class UserError(Exception):
    """Bad input from the user (config, file, option): one clear sentence, exit status 2."""


class LoopDivergedError(UserError):
    """The AO loop went unstable (e.g. gain too high); nothing is written out as NaN."""


class FolderError(UserError, OutputFolderError):
    """An output folder pwfc may not write into, or a file in it that pwfc did not write
    (``pwfc_files.folders``)."""
