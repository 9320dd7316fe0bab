"""Test-suite settings: no hypothesis deadlines (CI machines are shared and timing is not what we test)."""

from hypothesis import settings

settings.register_profile("dzc", deadline=None, print_blob=True)
settings.load_profile("dzc")
