"""The manifest's JSON Schema (``dzc/data/manifest.schema.json``), applied to JSON and TOML alike.

The schema is the contract: every key a manifest may hold, its type and its
range.  :func:`check_unknown_keys` runs first so that a typo (``tilt_arcsecs``)
is named with the closest known key instead of surfacing as a missing value;
:func:`check_schema` runs after the loader's own checks (which give the more
specific messages) as the final word.  :func:`check_consistency` holds the
rules a schema cannot state: the principal point on the sensor, no frame
given twice, a tilt for every frame unless the manifest says ``"tilt": "none"``.
"""

from __future__ import annotations

import datetime as _dt
import difflib
import functools
import json
from importlib import resources

from .errors import InputError

__all__ = ["manifest_schema", "check_unknown_keys", "check_schema", "check_consistency"]


@functools.cache
def manifest_schema() -> dict:
    """The shipped manifest schema (a JSON Schema, draft 2020-12)."""
    return json.loads(resources.files("dzc").joinpath("data/manifest.schema.json").read_text("utf-8"))


@functools.cache
def _validator():
    import jsonschema  # only when a manifest is read

    schema = manifest_schema()
    cls = jsonschema.validators.validator_for(schema)
    # TOML's native datetimes count as strings (the loader turns them into ISO strings)
    checker = cls.TYPE_CHECKER.redefine(
        "string", lambda _, value: isinstance(value, (str, _dt.datetime, _dt.date, _dt.time))
    )
    return jsonschema.validators.extend(cls, type_checker=checker)(schema)


def _field(path_parts) -> str:
    """``frames[0].tilt_arcsec`` from a JSON path ``["frames", 0, "tilt_arcsec"]``."""
    out = ""
    for part in path_parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _unknown_key_errors(doc: dict):
    return sorted(
        (e for e in _validator().iter_errors(doc) if e.validator == "additionalProperties"),
        key=lambda e: [str(p) for p in e.absolute_path],
    )


def _certainly_valid(doc: dict) -> bool:
    """A valid manifest proven so without jsonschema (its import costs ~0.1 s of start-up)."""
    from .schema_fast import verdict

    return verdict(manifest_schema(), doc) is True


def check_unknown_keys(path, doc: dict) -> None:
    """Raise InputError for the first key the schema does not know, naming the closest known one."""
    if _certainly_valid(doc):
        return
    for error in _unknown_key_errors(doc):
        known = sorted(error.schema.get("properties", {}))
        unknown = sorted(set(error.instance) - set(known))
        if not unknown:
            continue
        key = unknown[0]
        close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"
        where = _field([*error.absolute_path, _excerpt(key, quote=False)])
        raise InputError(path, f"unknown key {_excerpt(key)}{hint}", where)


def check_schema(path, doc: dict) -> None:
    """Raise InputError for the first remaining schema violation (field path and the schema's reason)."""
    if _certainly_valid(doc):
        return
    errors = sorted(_validator().iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path])
    if errors:
        e = errors[0]
        raise InputError(path, f"{_excerpt(e.instance)} violates the manifest schema ({e.validator}: "
                         f"{_excerpt(e.validator_value)})", _field(e.absolute_path) or None)


def check_consistency(path, doc: dict, width_px: int, height_px: int) -> None:
    """Rules beyond the schema: principal point on the sensor, no duplicated frame, tilts present.

    ``doc`` has passed the loader's type checks.
    """
    pp = doc["camera"].get("principal_point_px")
    if pp is not None:
        x, y = pp
        if not (-0.5 <= x <= width_px - 0.5 and -0.5 <= y <= height_px - 0.5):
            raise InputError(path, f"[{x:g}, {y:g}] px is off the {width_px} x {height_px} px sensor",
                             "camera.principal_point_px")
    _check_duplicates(path, doc["frames"])
    _check_tilts(path, doc)


def _check_duplicates(path, frames: list) -> None:
    seen: dict = {}
    for i, fd in enumerate(frames):
        for key in ("stars", "image", "time_utc"):
            value = fd.get(key)
            if value is None:
                continue
            if key == "image":
                value = (value, fd.get("hdu"), fd.get("plane"))
            tag = (key, str(value))
            if tag in seen:
                cause = "two frames at one instant (a stuck clock?)" if key == "time_utc" else "a frame given twice"
                raise InputError(path, f"{key} {_excerpt(fd[key])} is also frames[{seen[tag]}]'s: {cause}",
                                 f"frames[{i}].{key}")
            seen[tag] = i


def _check_tilts(path, doc: dict) -> None:
    no_inclinometer = doc.get("tilt") == "none"
    for i, fd in enumerate(doc["frames"]):
        has = fd.get("tilt_arcsec") is not None
        if no_inclinometer and has:
            raise InputError(path, 'has a tilt although the manifest says "tilt": "none"', f"frames[{i}].tilt_arcsec")
        if not no_inclinometer and not has:
            raise InputError(path, 'missing (give the inclinometer readings [m, n], or "tilt": "none" at the top '
                             "for a camera without inclinometer)", f"frames[{i}].tilt_arcsec")


def _excerpt(value, limit: int = 40, quote: bool = True) -> str:
    """A short printable ``repr`` (or ``str``) of a manifest value."""
    text = "".join(ch if ch.isprintable() else "?" for ch in (repr(value) if quote else str(value)))
    return text if len(text) <= limit else text[: limit - 3] + "..."
