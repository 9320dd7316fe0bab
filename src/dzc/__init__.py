"""dzc: processing toolkit for digital zenith cameras (DZC).

Layers, imports flowing one way:
``catalog -> astrometry -> camera -> detection -> identification -> reduction
-> positioning -> cycle -> io, report, cli``; ``simulate`` builds synthetic
cycles for tests, benchmarks and the demo.

Pixel convention (``docs/conventions`` and ``../shared/conventions.md``):
0-based, (0, 0) is the centre of the first pixel, x = column, y = row
(``img[y, x]``); the sensor centre is ((width-1)/2, (height-1)/2).
"""

__version__ = "0.1.0"
