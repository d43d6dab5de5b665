"""Bad input, described in one sentence that names it: ``pwfc`` prints the message on one line and
exits with status 2. A ``ValueError``, so that library users can catch it as any bad argument.
The pipelines' errors (``pipelines.errors``) and the output folders'
(:class:`pwfc_files.folders.OutputFolderError`) are of this type; the simulator's
``e2e.errors.UserError`` is caught beside it."""
from __future__ import annotations


class InputError(ValueError):
    """A bad input file, array, option or folder (one clear sentence naming it)."""
