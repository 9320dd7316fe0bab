"""Atomic writes of the report's files (see :mod:`dzc.atomic`)."""

from __future__ import annotations

from pathlib import Path

from ..atomic import atomic_write_text, atomic_write_with

__all__ = ["atomic_savefig", "atomic_write_text"]


def atomic_savefig(fig, path: Path, dpi: int = 100) -> Path:
    """Save a matplotlib figure as PNG atomically; returns ``path``."""
    return atomic_write_with(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
