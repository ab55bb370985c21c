"""``java.util.Random`` and ``Collections.shuffle``, bit for bit, for Java-compatible runs."""

from __future__ import annotations

__all__ = ["JavaRandom", "java_shuffle"]

_MULTIPLIER = 0x5DEECE66D
_MASK = (1 << 48) - 1


class JavaRandom:
    """The 48-bit linear congruential generator of ``java.util.Random``."""

    def __init__(self, seed: int) -> None:
        self._seed = (int(seed) ^ _MULTIPLIER) & _MASK

    def _next(self, bits: int) -> int:
        self._seed = (self._seed * _MULTIPLIER + 0xB) & _MASK
        value = self._seed >> (48 - bits)
        if bits == 32 and value >= 1 << 31:  # (int) of a 32-bit value is signed in Java
            value -= 1 << 32
        return value

    def next_int(self, bound: int) -> int:
        if bound <= 0:
            raise ValueError("bound must be positive")
        if bound & -bound == bound:  # a power of two
            return (bound * self._next(31)) >> 31
        while True:
            bits = self._next(31)
            value = bits % bound
            if bits - value + (bound - 1) < (1 << 31):
                return value

    def next_long(self) -> int:
        value = ((self._next(32) << 32) + self._next(32)) & ((1 << 64) - 1)
        return value - (1 << 64) if value >= 1 << 63 else value

    def next_double(self) -> float:
        return ((self._next(26) << 27) + self._next(27)) * 2.0**-53


def java_shuffle(items: list, rng: JavaRandom) -> list:
    """``Collections.shuffle(list, rnd)``: for i from size down to 2, swap(i - 1, nextInt(i))."""
    items = list(items)
    for i in range(len(items), 1, -1):
        j = rng.next_int(i)
        items[i - 1], items[j] = items[j], items[i - 1]
    return items
