"""dzc: processing toolkit for digital zenith cameras (DZC).

>>> import dzc
>>> sol = dzc.solve("manifest.json")        # doctest: +SKIP
>>> print(sol)                              # doctest: +SKIP

The public API (``docs/api.md``): :func:`solve` -> :class:`Solution`, the exceptions
:class:`DzcError`, :class:`InputError`, :class:`CatalogError`, :class:`SolveError`, and the
layers underneath, each from its documented module (also reachable here):
:func:`dzc.io.manifest.load_manifest`, :func:`dzc.io.load.load_cycle`,
:func:`dzc.catalog.load_catalog`, :func:`dzc.detection.detect_stars`,
:func:`dzc.identification.identify_frame`, :func:`dzc.cycle.solve_cycle`,
:func:`dzc.positioning.position_cycle`. ``import dzc`` loads none of them (lazy imports).

Layers, imports flowing one way:
``catalog -> astrometry -> camera -> detection -> identification -> reduction
-> positioning -> cycle -> io, api, report, cli``; ``simulate`` builds synthetic
cycles for tests, benchmarks and the demo.

Pixel convention (``docs/conventions`` and ``../shared/conventions.md``):
0-based, (0, 0) is the centre of the first pixel, x = column, y = row
(``img[y, x]``); the sensor centre is ((width-1)/2, (height-1)/2).
"""

from importlib import import_module

from .errors import CatalogError, DzcError, InputError, SolveError

__version__ = "0.1.0"

#: name -> module of the lazily imported public objects
_LAZY = {
    "solve": "dzc.api", "Solution": "dzc.api", "Frame": "dzc.api",
    "load_manifest": "dzc.io.manifest", "load_cycle": "dzc.io.load", "load_catalog": "dzc.catalog",
    "detect_stars": "dzc.detection", "identify_frame": "dzc.identification", "solve_cycle": "dzc.cycle",
    "position_cycle": "dzc.positioning",
}

__all__ = ["CatalogError", "DzcError", "InputError", "SolveError", "__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dzc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
