"""Reading input files safely: regular files only, a size limit, short printable excerpts in messages.

A star list or manifest path may name anything: ``/dev/zero`` (endless), a FIFO (blocks
forever on open), ``/proc/self/environ`` (secrets), a binary file. Every input file is
opened without blocking, checked to be a regular file, and read up to a limit
(``DZC_MAX_INPUT_MIB``, default 64 MiB); error messages quote at most a short
printable excerpt of the content.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from .errors import InputError

#: Default size limit of one input file (star list, manifest), MiB; ``$DZC_MAX_INPUT_MIB`` overrides it.
DEFAULT_MAX_INPUT_MIB = 64.0
MAX_INPUT_ENV = "DZC_MAX_INPUT_MIB"
EXCERPT_CHARS = 40


def max_input_bytes() -> int:
    """The size limit of one input file in bytes (``$DZC_MAX_INPUT_MIB`` or the default)."""
    raw = os.environ.get(MAX_INPUT_ENV, "").strip()
    if not raw:
        return int(DEFAULT_MAX_INPUT_MIB * 2**20)
    try:
        mib = float(raw)
    except ValueError:
        mib = float("nan")
    if not mib > 0 or mib == float("inf"):
        raise InputError(f"${MAX_INPUT_ENV}", f"expected a positive number of MiB, got {excerpt(raw)}")
    return int(mib * 2**20)


def excerpt(text, limit: int = EXCERPT_CHARS) -> str:
    """A short, printable, quoted excerpt of ``text`` for an error message (never the whole content).

    Non-printable characters become ``\\xNN`` escapes (``repr``); longer text is cut with an ellipsis.
    """
    text = str(text)
    cut = len(text) > limit
    shown = repr(text[:limit])
    return shown + ("..." if cut else "")


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def read_input_bytes(path: str | os.PathLike, what: str, max_bytes: int | None = None) -> bytes:
    """The content of the regular file ``path``, at most ``max_bytes`` long.

    Parameters
    ----------
    path : path-like
    what : str
        What the file is, for messages (``"star list"``, ``"manifest"``).
    max_bytes : int, optional
        Size limit; default :func:`max_input_bytes`.

    Raises
    ------
    InputError
        Missing file (``"<what> not found"``), not a regular file (a device, a FIFO, a
        directory), over the limit, or unreadable; one line naming the file.
    """
    path = Path(path)
    limit = max_input_bytes() if max_bytes is None else int(max_bytes)
    try:
        # O_NONBLOCK: opening a FIFO without a writer returns at once instead of blocking
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError(path, f"{what} not found") from None
    except OSError as exc:
        if exc.errno == errno.ENXIO:  # a socket or an unconnected device
            raise InputError(path, f"{what} is not a regular file") from None
        raise InputError(path, f"cannot read {what} ({exc.strerror or exc.__class__.__name__})") from None
    except ValueError:  # a NUL byte in the name
        raise InputError(path, f"cannot read {what} (NUL byte in the file name)") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(path, f"{what} is {_kind(st.st_mode)}, not a regular file")
        if st.st_size > limit:
            raise InputError(path, f"{what} is {st.st_size / 2**20:.1f} MiB, over the {limit / 2**20:g} MiB limit "
                                   f"(set ${MAX_INPUT_ENV} to raise it)")
        os.set_blocking(fd, True)
        chunks, total = [], 0
        while total <= limit:  # st_size may be 0 for generated files (/proc): read up to the limit only
            chunk = os.read(fd, min(1 << 20, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:
            raise InputError(path, f"{what} is over the {limit / 2**20:g} MiB limit (set ${MAX_INPUT_ENV} to raise it)")
        return b"".join(chunks)
    except OSError as exc:
        raise InputError(path, f"cannot read {what} ({exc.strerror or exc.__class__.__name__})") from None
    finally:
        os.close(fd)
