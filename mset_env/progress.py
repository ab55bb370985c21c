"""Progress of a long job (a sweep's runs, a training run's timesteps) on stderr, through tqdm.

On a terminal it is tqdm's bar, redrawn in place. Anywhere else (a log file, a pipe, CI) a bar
would write carriage returns into the file, so it is a plain line instead, at most one per tenth of
the job and one per ``every_s`` seconds, plus the last: done of total, percentage, elapsed time,
rate and time left (tqdm's own meter, so both read alike)::

    sweep: 120/800 runs (15%), 00:21 elapsed, 5.71 runs/s, 01:59 left
"""

from __future__ import annotations

import re
import sys
import time
from typing import IO

from tqdm import tqdm

__all__ = ["Progress"]

_PLAIN = "{desc}: {n_fmt}/{total_fmt}{unit} ({percentage:.0f}%), {elapsed} elapsed, {rate_noinv_fmt}, {remaining} left{postfix}"


class Progress:
    """``total`` units of work, ``initial`` of them done already (a resumed job: the rate and the
    time left count only what this process does).

    Args:
        desc: what is counted (``"sweep"``, ``"training"``), the line's first word.
        unit: the unit's plural (``"runs"``, ``"timesteps"``).
        stream: where it is shown (default: ``sys.stderr`` at the time of the call).
        every_s: off a terminal, the longest wait between two lines.
    """

    def __init__(self, total: int, initial: int = 0, *, desc: str, unit: str, stream: IO | None = None,
                 every_s: float = 30.0) -> None:
        self.stream = stream or sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty())
        self.total, self.initial, self.n = int(total), int(initial), int(initial)
        self.desc, self.unit, self.every_s = desc, unit, every_s
        self.postfix: dict[str, str] = {}
        self.start = time.perf_counter()
        self._bar = (tqdm(total=self.total, initial=self.initial, desc=desc, unit=f" {unit}", file=self.stream,
                          dynamic_ncols=True) if self.terminal and self.total else None)
        self._shown_at, self._tenth, self._shown_n = self.start, -1, None
        self._line(force=True)

    def update(self, n: int = 1) -> None:
        """``n`` more units done."""
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        else:
            self._line(force=self.n >= self.total)

    def set_postfix(self, values: dict[str, str]) -> None:
        """Facts shown after the meter (e.g. the last rollout's mismatch)."""
        self.postfix = dict(values)
        if self._bar is not None:
            self._bar.set_postfix(self.postfix, refresh=False)

    def close(self) -> None:
        """End the display: the bar's line, or a last plain line if the job stopped early."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.n < self.total and self.n != self._shown_n:
            self._line(force=True)

    def _line(self, force: bool = False) -> None:
        if self._bar is not None or not self.total:
            return
        now = time.perf_counter()
        tenth = 10 * min(self.n, self.total) // self.total
        if not (force or tenth > self._tenth or now - self._shown_at >= self.every_s):
            return
        self._tenth, self._shown_at, self._shown_n = max(tenth, self._tenth), now, self.n
        line = tqdm.format_meter(min(self.n, self.total), self.total, now - self.start, unit=f" {self.unit}",
                                 initial=self.initial, prefix=self.desc, bar_format=_PLAIN,
                                 postfix=", ".join(f"{k} {v}" for k, v in self.postfix.items()) or None)
        self.stream.write(re.sub(" {2,}", " ", line) + "\n")  # tqdm pads the rate to 5 characters
        self.stream.flush()
