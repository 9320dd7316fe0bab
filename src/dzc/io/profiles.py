"""The instrument profiles shipped with dzc, listed without loading them (``dzc --help`` names them)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def shipped_profiles() -> dict[str, Path]:
    """Name -> path of the profiles shipped with dzc."""
    folder = resources.files("dzc").joinpath("data/instruments")
    return {Path(p.name).stem: Path(str(p)) for p in folder.iterdir() if p.name.endswith(".toml")}
