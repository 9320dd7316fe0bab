"""Angle units as multipliers to radians, and pixel tolerances.

``1 * MAS`` is one milliarcsecond in radians; tests state tolerances in
physical units with these names.
"""

import math

DEG = math.pi / 180.0
ARCMIN = DEG / 60.0
ARCSEC = DEG / 3600.0
MAS = ARCSEC / 1000.0
PX = 1.0  # pixel offsets are already in pixels; the name documents the unit

#: Earth rotation rate used by the star reduction model (seed eq. 18), rad/s.
EARTH_ROTATION_RAD_S = 7.292115e-5
