"""The one sexagesimal angle formatter of dzc (console summary, report, anything printed).

The rule is astropy's ``Angle.to_string``: the angle is rounded to the printed
precision *first* (in integer units of the last digit) and only then split into
degrees, minutes and seconds, so a carry can never print ``60.000"`` or a
negative zero seconds field.
"""

from __future__ import annotations

import math

#: separators: ASCII for the console, typographic for HTML
ASCII = ("d", "'", '"')
UNICODE = ("°", "′", "″")


def format_dms(deg, digits: int = 3, signs: str = "+-", separators: tuple[str, str, str] = ASCII) -> str:
    """Degrees as ``+DDdMM'SS.sss"`` (or with ``separators``); ``"—"`` for None / NaN / non-numbers.

    Parameters
    ----------
    deg : float
        The angle in degrees.
    digits : int
        Decimals of the seconds (0-9).
    signs : str
        Two characters: the sign of a positive (or zero) and of a negative angle, e.g. ``"NS"``.
    separators : (str, str, str)
        After degrees, minutes and seconds.
    """
    if isinstance(deg, bool) or not isinstance(deg, (int, float)) or not math.isfinite(deg):
        return "—"
    if not 0 <= digits <= 9:
        raise ValueError(f"format_dms: digits must be in 0..9, got {digits}")
    unit = 10**digits
    total = round(abs(float(deg)) * 3600.0 * unit)  # integer units of the last printed digit
    sign = signs[1] if deg < 0 and total else signs[0]  # no "-0.000" for an angle that rounds to zero
    d, rem = divmod(total, 3600 * unit)
    m, s = divmod(rem, 60 * unit)
    sec = f"{s // unit:02d}" + (f".{s % unit:0{digits}d}" if digits else "")
    ds, ms, ss = separators
    return f"{sign}{d}{ds}{m:02d}{ms}{sec}{ss}"
