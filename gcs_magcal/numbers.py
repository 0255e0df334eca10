"""How a number is written for a person: the one helper behind every figure of the report text,
the gate's reasons and the notes.

A fixed number of decimals reads well until a value is smaller than its last decimal: "0.00 µT"
hides a limit of 0.001 µT that was compared. :func:`fmt` keeps the decimals asked for and, when
they would show no significant digit of a value that is not zero, adds decimals until two
significant digits show (trailing zeros past the asked decimals dropped): 0.001 → "0.001",
0.0123 → "0.012", 0.03 → "0.03", 0 → "0.00".
"""

from __future__ import annotations

import math


def fmt(value: float | None, decimals: int = 2, *, sign: bool = False, unit: str = "",
        missing: str = "n/a", significant: int | None = None) -> str:
    """``value`` with ``decimals`` decimals, more when those would hide a non-zero value.

    ``sign``: always a sign (+0.78); ``unit``: appended as is (" µT", "°"); ``missing``: the text
    for None or a value that is not finite; ``significant``: that many significant digits
    instead of fixed decimals (a parameter's value: 0.9854, 518.2, -0.003506)."""
    if value is None:
        return missing
    v = float(value)
    if not math.isfinite(v):
        return missing
    if v == 0.0:
        v = 0.0  # no "-0.00"
    if significant is not None:
        return f"{v:{'+' if sign else ''}.{max(1, significant)}g}" + unit
    places = max(0, int(decimals))
    if v != 0.0 and abs(v) < 0.5 * 10.0 ** -places:
        places = 1 - math.floor(math.log10(abs(v)))  # two significant digits
    text = f"{v:{'+' if sign else ''}.{places}f}"
    if places > decimals and "." in text:
        text = text.rstrip("0")
        keep = text.index(".") + 1 + max(decimals, 0)
        text = text if len(text) >= keep else text.ljust(keep, "0")
        text = text.rstrip(".")
    return text + unit


def pct(fraction: float | None, decimals: int = 0) -> str:
    """A fraction as a percentage through :func:`fmt` (0.004 → "0.4%", 0.75 → "75%")."""
    return fmt(None if fraction is None else 100.0 * float(fraction), decimals, unit="%")
