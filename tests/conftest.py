"""Test-suite settings: no hypothesis deadlines (CI machines are shared and timing is not what we test).

With ``CI`` set in the environment (``CI=true``, as CI services do) the ``ci``
profile is loaded: ``derandomize=True`` makes every run draw the same examples
(a fixed seed derived from each test), so a CI failure is reproducible and a
green run stays green; locally the ``dzc`` profile keeps drawing new examples.
"""

import os

import pytest
from hypothesis import settings

settings.register_profile("dzc", deadline=None, print_blob=True)
settings.register_profile("ci", deadline=None, print_blob=True, derandomize=True, database=None)
settings.load_profile("ci" if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no") else "dzc")


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty catalog cache directory and an empty in-memory catalog cache; restored afterwards
    (later tests must not hold a catalog memory-mapped from tmp_path)."""
    from dzc.catalog import load_catalog

    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    load_catalog.cache_clear()
    yield tmp_path / "cache"
    load_catalog.cache_clear()
