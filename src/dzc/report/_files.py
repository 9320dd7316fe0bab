"""Atomic file writes: a temporary file in the destination folder, then ``os.replace``.

An interrupted run (exception, Ctrl-C, full disk) leaves either the previous file
or no file at the destination, never a half-written one; the temporary file is
removed on the way out.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _temp_for(path: Path) -> tuple[int, str]:
    """A temporary file next to ``path``, with the permissions a plain ``open`` would give
    (mkstemp makes it 0600, which would hide a report from a web server or a colleague)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())
    except OSError:
        pass
    return fd, tmp


def _discard(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


def atomic_write_text(path: Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    path = Path(path)
    fd, tmp = _temp_for(path)
    try:
        with os.fdopen(fd, "w", encoding=encoding, newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        _discard(tmp)
        raise
    return path


def atomic_savefig(fig, path: Path, dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG atomically; returns ``path``."""
    path = Path(path)
    fd, tmp = _temp_for(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi)
        os.replace(tmp, path)
    except BaseException:
        _discard(tmp)
        raise
    return path
