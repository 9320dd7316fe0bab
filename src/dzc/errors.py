"""The exceptions of dzc: one hierarchy under :class:`DzcError`.

::

    DzcError
    |-- InputError      the user's input is wrong: a manifest, star list, image, time, camera (ValueError)
    |-- CatalogError    a star catalog cannot be found, read or understood (ValueError)
    |-- OutputError     an output folder cannot be written (``dzc.io.errors``)
    `-- SolveError      an internal failure of dzc itself, never the user's mistake (RuntimeError)

``dzc solve`` exits with status 2 for :class:`InputError`, :class:`CatalogError` and
:class:`OutputError`; any other exception (a :class:`SolveError`, or a bare ``ValueError`` such as
numpy's ``LinAlgError`` from inside a fit) is reported as an internal error of dzc, status 4.
This module imports nothing: every layer may raise these.
"""

from __future__ import annotations

import re

__all__ = ["CatalogError", "DzcError", "InputError", "SolveError"]

_LINE_BREAKS = re.compile(r"\s*[\r\n\v\f\x1c-\x1e\x85\u2028\u2029]+\s*")


def one_line(text) -> str:
    """``text`` with every line break (and the blanks around it) turned into one space."""
    return _LINE_BREAKS.sub(" ", str(text)).strip()


class DzcError(Exception):
    """Base class of every exception dzc raises on purpose."""


class InputError(DzcError, ValueError):
    """Bad input: the message names the file, the field and the problem, on one line.

    Parameters
    ----------
    path : path-like or str
        The file at fault; with ``problem`` omitted, the whole message (for input that is no file:
        a time string, a camera description given in code).
    problem : str, optional
        What is wrong, with the offending value.
    field : str, optional
        The field of the file (``frames[position=3].time_utc``).
    """

    def __init__(self, path, problem: str | None = None, field: str | None = None):
        if problem is None:  # a message only
            self.path, self.field, self.problem = None, field, one_line(path)
            super().__init__(self.problem)
            return
        self.path = str(path)
        self.field = field
        self.problem = one_line(problem)
        where = f"{self.path}: {field}: " if field else f"{self.path}: "
        super().__init__(one_line(where + self.problem))


class CatalogError(DzcError, ValueError):
    """A catalog could not be found, read or understood."""


class SolveError(DzcError, RuntimeError):
    """An internal failure of dzc (a fit that should not fail did): not the user's input."""
