"""Input and output errors of files (the hierarchy is :mod:`dzc.errors`)."""

from ..errors import DzcError, InputError, one_line as _one_line  # noqa: F401  (InputError re-exported)


class OutputError(DzcError):
    """An output folder could not be written: one line naming the folder (exit status 2)."""


class OutputBusy(OutputError):
    """Another run holds the output folder's lock."""
