"""The shared validators of settings and inputs: real numbers of a numeric type, counts, and how
an error message shows a value."""

from __future__ import annotations

import difflib
import math

import numpy as np

__all__ = ["is_real", "is_integer", "is_json_number", "show", "check_count", "check_real", "did_you_mean"]


def is_real(value) -> bool:
    """Whether ``value`` is a real number of a numeric type: a Python or NumPy integer or float, not
    a bool (a flag given for a number is a mistake), a string, a complex number or anything else."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def is_integer(value) -> bool:
    """Whether ``value`` is a Python or NumPy integer, not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_json_number(value) -> bool:
    """Whether ``value`` is a number as JSON data holds one: a Python int or float, not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def show(value) -> str:
    """``value`` as an error message quotes it: integers as they are (an integer of hundreds of
    digits by its number of digits), other numbers to six significant digits (``1e+300``, not its
    301 digits) or as many more as it takes to tell them from a bound (``10.0000001``, not ``10``),
    a few values as a list of such numbers, anything else as its ``repr``, cut short."""
    if is_real(value):
        if isinstance(value, (int, np.integer)):
            value = int(value)
            if value.bit_length() <= 40:
                return str(value)
            if value.bit_length() > 1000:
                return f"an integer of {int(value.bit_length() * math.log10(2)) + 1} digits"
            return f"{value:.6g}"
        kind = type(value)  # float32 values read as float32 (0.1, not 0.10000000149011612)
        text = f"{float(value):.6g}"
        if kind(text) != value:
            text = str(value) if isinstance(value, np.floating) else repr(float(value))
        return text
    if isinstance(value, np.ndarray) and value.size <= 8:
        value = value.tolist()
    if isinstance(value, (list, tuple)) and len(value) <= 8:
        text = "[" + ", ".join(show(v) for v in value) + "]"
    else:
        text = " ".join(repr(value).split())  # one line
    return text if len(text) <= 80 else text[:77] + "..."


def check_count(name: str, value, minimum: int, maximum: int | None = None) -> int:
    """``value`` as a Python int if it is an integer (Python or NumPy, not a bool) in
    ``minimum..maximum``; ``ValueError`` naming ``name`` otherwise."""
    if not (is_integer(value) and value >= minimum):
        given = repr(float(value)) if isinstance(value, (float, np.floating)) else show(value)  # 1.0, not 1
        raise ValueError(f"{name} must be an integer >= {minimum}, got {given}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {show(value)}")
    return int(value)


def check_real(name: str, value, low: float, high: float, unit: str = "", low_open: bool = False,
               kind: str | None = None) -> float:
    """``value`` as a Python float if it is a real number in ``[low, high]`` (``(low, high]`` with
    ``low_open``); ``ValueError`` naming ``name``, ``kind`` (what it must be, by default said from
    the range) and the range otherwise."""
    if is_real(value) and (low < value if low_open else low <= value) and value <= high:
        return float(value)
    if kind is None:
        kind = "a positive number" if low > 0 or low_open else "a finite number >= 0" if low == 0 else "a finite number"
    interval = f"{'(' if low_open else '['}{show(low)}, {show(high)}]{' ' + unit if unit else ''}"
    raise ValueError(f"{name} must be {kind} in {interval}, got {show(value)}")


def did_you_mean(name, choices) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``choices`` to a mistyped ``name`` (case
    ignored), or ``""`` when none is close."""
    names = [str(c) for c in choices]
    lowered = {n.lower(): n for n in names}
    close = difflib.get_close_matches(str(name).lower(), list(lowered), n=1, cutoff=0.6)
    return f" (did you mean {lowered[close[0]]!r}?)" if close else ""
