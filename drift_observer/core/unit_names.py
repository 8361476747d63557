"""Unit names as bench software writes them, and whether a channel's unit is a topic's.

The package's topics carry fixed units (:mod:`.topics`): ppm for NOx, rpm for
``engine/speed``, mg/stroke for ``engine/fuel_mass`` (docs/drift-map.md). Test-bench software spells
them in many ways: AVL PUMA, ETAS INCA/MDA, Vector CANape and the German-language benches
write engine speed as ``1/min``, ``U/min`` (Umdrehungen pro Minute), ``min^-1`` or ``rpm``, and
the injected fuel mass per working cycle and cylinder as ``mg/Hub`` (Hub: stroke),
``mg/str``, ``mg/stk``, ``mg/cyc``, ``mg/ASP`` (Arbeitsspiel: working cycle) or ``mg/cyl``.
:func:`unit_status` accepts those as the same unit, with the reason (shown once as a note),
and flags anything else (``kg/h`` is a fuel mass flow, ``mm3/Hub`` a volume, ``%`` a load)
as a unit that is not the topic's, naming it, as a NOx channel not in ppm is. Values are
never rescaled: a unit the package does not expect is a warning, not a conversion.
"""

from __future__ import annotations

import re

from .topics import find_topic

__all__ = ["EQUIVALENT_UNITS", "normalise_unit", "unit_status"]

#: expected unit -> {normalised spelling: what it is}; the expected unit itself is implied.
EQUIVALENT_UNITS: dict[str, dict[str, str]] = {
    "ppm": {
        "ppmv": "ppm by volume", "vppm": "ppm by volume", "ppm(v)": "ppm by volume",
        "ppmvol": "ppm by volume",
    },
    "rpm": {
        "1/min": "revolutions per minute", "u/min": "Umdrehungen pro Minute (rpm)",
        "min^-1": "per minute (rpm)", "min-1": "per minute (rpm)", "1/mn": "per minute (rpm)",
        "min**-1": "per minute (rpm)", "min⁻¹": "per minute (rpm)", "r/min": "rpm",
        "rev/min": "rpm", "tr/min": "tours par minute (rpm)", "upm": "Umdrehungen pro Minute",
        "/min": "per minute (rpm)",
    },
    "mg/stroke": {
        "mg/str": "mg per stroke", "mg/stk": "mg per stroke", "mg/st": "mg per stroke",
        "mg/hub": "mg per Hub (stroke)", "mg/hu": "mg per Hub (stroke)",
        "mg/cyc": "mg per working cycle (and cylinder)",
        "mg/cycle": "mg per working cycle (and cylinder)",
        "mg/asp": "mg per Arbeitsspiel (working cycle)",
        "mg/cyl": "mg per cylinder and cycle", "mg/zyl": "mg per Zylinder and cycle",
        "mg/cylinder": "mg per cylinder and cycle", "mg/stroke/cyl": "mg per stroke",
        "mg/cyl/stroke": "mg per stroke",
    },
}

_SPACE = re.compile(r"\s+")


def normalise_unit(unit: str) -> str:
    """Lower case, no spaces, no enclosing brackets: ``[U/min]`` -> ``u/min``."""
    u = _SPACE.sub("", unit.strip())
    while len(u) >= 2 and (u[0], u[-1]) in (("[", "]"), ("(", ")"), ("{", "}")):
        u = u[1:-1]
    return u.lower()


def unit_status(topic: str, unit: str) -> tuple[bool, str | None]:
    """Whether a channel with ``unit`` may feed ``topic``, and what to say about it.

    Returns ``(True, None)`` for the topic's own unit (or a topic without one),
    ``(True, reason)`` for a known equivalent (``"unit '1/min' taken as rpm (revolutions
    per minute)"``), ``(False, reason)`` otherwise (``"has unit 'kg/h', not mg/stroke"``,
    ``"has no unit, not rpm"``).
    """
    known = find_topic(topic)
    if known is None or not known.unit:
        return True, None
    expected = known.unit
    u = normalise_unit(unit)
    if u == expected.lower():
        return True, None
    what = EQUIVALENT_UNITS.get(expected, {}).get(u)
    if what is not None:
        return True, f"unit {unit!r} taken as {expected} ({what})"
    if not u:
        return False, f"has no unit, not {expected}"
    return False, f"has unit {unit!r}, not {expected}"
