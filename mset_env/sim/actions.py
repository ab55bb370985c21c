"""Actions as every adapter receives them, checked once: real numbers of the right shape, named
by world and drone when they are not (see :class:`ActionCheck`)."""

from __future__ import annotations

import sys
from typing import Callable

import numpy as np

from .checks import is_integer, is_real, show

__all__ = ["ActionCheck", "action_array"]


# NumPy's kinds of real numbers: bool, signed and unsigned integer, floating.
_REAL_KINDS = "biuf"


def action_array(actions) -> np.ndarray | None:
    """``actions`` as a NumPy array: of NumPy's own dtype when that holds real numbers, else an
    object array of the values as given (NumPy turns every number listed with a string into a
    string, so only the values as given tell which one was not a number); None when the values
    do not nest into an array."""
    try:
        arr = np.asarray(actions)
        return arr if arr.dtype.kind in _REAL_KINDS else np.asarray(actions, dtype=object)
    except (ValueError, TypeError):
        return None


def _holds_number(value) -> bool:
    """Whether an action may hold ``value``: a bool, or a real number within float64's range."""
    if is_integer(value):
        return abs(value) <= sys.float_info.max
    return is_real(value) or isinstance(value, (bool, np.bool_))


def _misshaped(actions, shape: tuple):
    """``(world, drone, action)`` of the first action of nested ``actions`` that does not have
    shape ``shape[2:]``; None when they do not nest as ``shape[:2]``."""
    try:
        if len(actions) != shape[0]:
            return None
        for w, row in enumerate(actions):
            if len(row) != shape[1]:
                return None
            for i, entry in enumerate(row):
                try:
                    if np.shape(entry) != shape[2:]:
                        return w, i, entry
                except ValueError:  # its own values do not nest
                    return w, i, entry
    except TypeError:  # not sequences
        return None
    return None


class ActionCheck:
    """The check of the actions of ``b`` worlds of ``n`` drones in ``action_mode`` (``n_actions``
    waypoints); ``label(world, drone)`` names a drone in errors. Call it with the actions and
    the ``(b,)`` mask of the worlds whose actions are used."""

    def __init__(self, b: int, n: int, action_mode: str, n_actions: int, label: Callable[[int, int], str]) -> None:
        self.b, self.n, self.action_mode, self.n_actions, self.label = b, n, action_mode, n_actions, label
        self._every = np.ones(b, bool)  # the mask of every world (read only)
        self._every.flags.writeable = False

    def __call__(self, actions, active: np.ndarray | None) -> np.ndarray:
        """Validate ``(B, N, 2)`` velocity or ``(B, N)`` waypoint actions of the active worlds
        (``active``: a ``(B,)`` mask, None for every world); raise ValueError naming the first bad
        drone. Returns a float64 or int64 array.

        Every adapter's actions come here (nested sequences or arrays of that shape). Actions are
        real numbers of a numeric type: Python or NumPy integers and floats, and bools as the
        numbers 0 and 1 (Gymnasium's ``Box`` and ``MultiDiscrete`` contain bool arrays, and NumPy
        turns a bool listed with numbers into a number before any check could see it). Strings,
        bytes, complex numbers, None and other objects are refused, as are NaN and infinities in
        the active worlds; finite velocities outside [-1, 1] are clipped when they are applied. A
        waypoint is an integer in ``0..M+1`` or a float with such a value (``3.0``: the number 3,
        as float arrays of waypoints hold it).
        """
        velocity = self.action_mode == "velocity"
        shape = (self.b, self.n, 2) if velocity else (self.b, self.n)
        arr = action_array(actions)
        if arr is None or arr.shape != shape or arr.dtype.kind == "O":
            arr = self._explain_actions(actions, arr, shape)
        if active is None:  # every world
            active = self._every
            rows = slice(None)
        else:
            rows = active if np.count_nonzero(active) < self.b else slice(None)
        if velocity:
            if arr.dtype != np.float64:
                arr = arr.astype(np.float64)
            # The largest magnitude (NaN if there is one) within 1.
            if not float(np.maximum.reduce(np.abs(arr[rows]), axis=None, initial=0.0)) <= 1.0:
                bad = ~np.isfinite(arr).all(axis=2) & active[:, None]
                if bad.any():
                    w, i = np.argwhere(bad)[0]
                    raise ValueError(f"action for {self.label(w, i)!r} is not finite: {show(arr[w, i])}")
            return arr
        if arr.dtype.kind != "f":  # integers (or bools): only the range to check
            if bool(((arr >= 0) & (arr < self.n_actions)).all()):
                return arr.astype(np.int64)
            arr = arr.astype(np.float64)  # the general check below names the drone
        ok = np.isfinite(arr) & (arr == np.round(arr))
        inside = ok & (arr >= 0) & (arr < self.n_actions)
        bad = ~inside & active[:, None]
        if bad.any():
            w, i = np.argwhere(bad)[0]
            value = arr[w, i]
            if not ok[w, i]:
                raise ValueError(f"action for {self.label(w, i)!r} must be an integer waypoint, got {show(value)}")
            raise ValueError(f"action for {self.label(w, i)!r} is {show(value)}, outside 0..{self.n_actions - 1}")
        return np.where(inside, arr, 0).astype(np.int64)  # inactive worlds' values are not used

    def _explain_actions(self, actions, arr: np.ndarray | None, shape: tuple) -> np.ndarray:
        """Raise ValueError for ``actions`` (read as ``arr``, see :func:`action_array`) that are
        not real numbers of ``shape``, naming the first drone to blame where there is one. Values
        that are real numbers NumPy keeps as objects (integers beyond int64) come back as float64."""
        velocity = len(shape) == 3
        if arr is None or arr.shape != shape:
            found = _misshaped(actions, shape) if not isinstance(actions, np.ndarray) else None
            if found is None:
                got = f"shape {arr.shape}" if arr is not None else "values that do not form an array"
                raise ValueError(f"actions have {got}, expected {shape}")
            w, i, entry = found
            numbers = action_array(entry)
            number = is_integer(entry)  # 10**20 is one number
            if velocity and (number or numbers is not None and numbers.dtype.kind != "O"):
                raise ValueError(f"action for {self.label(w, i)!r} has shape {numbers.shape}, expected {shape[2:]}")
            self._refuse(w, i, entry, velocity)
        for w, i in np.ndindex(*shape[:2]):  # an object array of the values as given
            entry = arr[w, i]
            if not all(_holds_number(v) for v in (entry.tolist() if velocity else [entry])):
                self._refuse(w, i, entry.tolist() if velocity else entry, velocity)
        return arr.astype(np.float64)

    def _refuse(self, w: int, i: int, entry, velocity: bool) -> None:
        what = "real numbers (int or float)" if velocity else "an integer waypoint"
        values = entry if isinstance(entry, (list, tuple)) else [entry]
        if any(is_integer(v) and not _holds_number(v) for v in values):
            what += " within float64's range (about 1.8e308)"
        raise ValueError(f"action for {self.label(w, i)!r} must be {what}, got {show(entry)}")
