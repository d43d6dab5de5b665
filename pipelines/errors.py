"""The one error type of the pipelines: bad input, described in one sentence that names the input.

``pwfc`` (``e2e/cli.py``) prints its message on one line and exits with status 2. It derives from
``ValueError`` so that library users can catch it like any other bad-argument error.
"""
from __future__ import annotations

from pwfc_files.errors import InputError


class PipelineInputError(InputError):
    """A bad input file, array or option of the pipelines (one clear sentence naming it)."""
