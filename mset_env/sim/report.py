"""Sensing mismatch metrics and the end-of-mission report (SPEC 3.4, 3.6)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

__all__ = ["RISK_TYPES", "unit_length", "mismatch_rss", "mismatch_pct", "under_over_pct", "MissionReport"]

# The types of risk events (SPEC 3.5), in the order reports list them.
RISK_TYPES = ("cross", "parallel", "destination_occupied", "multi")


def unit_length(x: np.ndarray) -> np.ndarray:
    """``x / |x|``; the zero vector maps to itself (no direction to compare with)."""
    x = np.asarray(x, dtype=np.float64)
    norm = float(np.linalg.norm(x))
    return x / norm if norm > 0 else np.zeros_like(x)


def mismatch_rss(sensing: np.ndarray, requirement: np.ndarray) -> float:
    """Residual sum of squares of the unit-length-scaled signals, ``sum (s/|s| - r/|r|)^2``.

    In ``[0, 2]`` for non-negative signals: 0 when sensing is proportional to the requirement.
    With no sensing at all (``s = 0``) the scaled sensing is the zero vector and the RSS is 1
    (``|r/|r||^2``), the same as sensing orthogonal to the requirement, not 0.
    """
    return float(np.sum((unit_length(sensing) - unit_length(requirement)) ** 2))


def mismatch_pct(sensing: np.ndarray, requirement: np.ndarray) -> float:
    """``sum |s - r| / sum r * 100`` in absolute (requirement) units, M-SET's reported metric."""
    total = float(np.sum(requirement))
    if total <= 0:
        return 0.0 if float(np.sum(sensing)) == 0 else math.inf
    return float(np.sum(np.abs(np.asarray(sensing) - requirement)) / total * 100)


def under_over_pct(sensing: np.ndarray, requirement: np.ndarray) -> tuple[float, float]:
    """Under-sensing and over-sensing as percentages of the total requirement."""
    total = float(np.sum(requirement))
    diff = np.asarray(sensing, dtype=np.float64) - requirement
    if total <= 0:
        return 0.0, (0.0 if np.all(diff == 0) else math.inf)
    return float(np.sum(np.maximum(-diff, 0)) / total * 100), float(np.sum(np.maximum(diff, 0)) / total * 100)


@dataclass
class MissionReport:
    """What a mission achieved and what it cost. Units are in the names; lists are per drone or per
    cell. ``sensing`` and ``requirement`` are in requirement units (sensed seconds divided by the
    mission's ``seconds_per_unit``)."""

    mission: str
    n_drones: int
    duration_s: float
    energy_j: float
    energy_per_drone_j: list[float]
    distance_m: float
    distance_per_drone_m: list[float]
    risk_distance_m: float
    risk_ratio: float
    risk_events: dict[str, int]
    contacts: int
    wall_contacts: int
    min_separation_m: float | None
    near_misses: int
    deadlock_s: float
    sensing: list[float]
    requirement: list[float]
    mismatch_rss: float
    mismatch_pct: float
    under_pct: float
    over_pct: float
    completed: bool
    landed_at_base: list[bool]
    battery_depleted: list[str] = field(default_factory=list)

    @property
    def risk_events_total(self) -> int:
        return int(sum(self.risk_events.values()))

    def to_dict(self) -> dict[str, Any]:
        """A flat dict of scalars: per-drone and per-cell lists become ``name_<k>`` keys, risk
        events ``risk_events_<type>``, depleted drones one comma-separated string."""
        flat: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, dict):
                for k, v in value.items():
                    flat[f"{f.name}_{k}"] = v
                flat[f"{f.name}_total"] = int(sum(value.values()))
            elif f.name == "battery_depleted":
                flat[f.name] = ",".join(value)
            elif isinstance(value, list):
                for k, v in enumerate(value):
                    flat[f"{f.name}_{k}"] = v
            else:
                flat[f.name] = value
        return flat

    def numbers(self) -> dict[str, float | int]:
        """:meth:`to_dict` without its strings (the mission name, the depleted drones), with
        booleans as 0/1, and without the quantities not yet defined (the minimum separation before
        two drones have flown together): what ``infos`` carry, so client libraries can turn them
        into tensors, and no number can read as a measurement that was not made."""
        out: dict[str, float | int] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, str):
                continue
            if isinstance(value, (bool, np.bool_)):
                value = int(value)
            if value is not None:
                out[key] = value
        return out

    def scalars(self) -> dict[str, float | int]:
        """:meth:`numbers` without the per-drone and per-cell entries: the swarm's figures."""
        lists = {f.name for f in fields(self) if f.name != "battery_depleted"
                 and isinstance(getattr(self, f.name), list)}
        return {k: v for k, v in self.numbers().items()
                if not (k.rsplit("_", 1)[0] in lists and k.rsplit("_", 1)[-1].isdigit())}

    def drone_numbers(self, i: int) -> dict[str, float | int]:
        """Drone ``i``'s own entries: ``drone_energy_j``, ``drone_distance_m``, ``drone_landed_at_base``."""
        return {"drone_energy_j": self.energy_per_drone_j[i], "drone_distance_m": self.distance_per_drone_m[i],
                "drone_landed_at_base": int(self.landed_at_base[i])}

    def to_json(self, **kwargs) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, flat: dict[str, Any]) -> "MissionReport":
        """Inverse of :meth:`to_dict`."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "risk_events":
                kwargs[f.name] = {k: int(flat[f"risk_events_{k}"]) for k in RISK_TYPES}
            elif f.name == "battery_depleted":
                text = flat.get(f.name) or ""
                kwargs[f.name] = [s for s in str(text).split(",") if s]
            elif f.name in flat:
                kwargs[f.name] = flat[f.name]
            else:
                names = sorted((k for k in flat if k.startswith(f.name + "_") and k[len(f.name) + 1:].isdigit()),
                               key=lambda k: int(k.rsplit("_", 1)[1]))
                kwargs[f.name] = [flat[k] for k in names]
        return cls(**kwargs)

    def as_table(self) -> str:
        """A short human-readable summary."""
        rows = [
            ("mission", self.mission), ("drones", self.n_drones),
            ("duration", f"{self.duration_s:.1f} s"), ("energy", f"{self.energy_j:.1f} J"),
            ("distance", f"{self.distance_m:.2f} m"), ("risk distance", f"{self.risk_distance_m:.3f} m"),
            ("risk ratio", f"{self.risk_ratio:.4f}"),
            ("risk events", ", ".join(f"{k}={v}" for k, v in self.risk_events.items())),
            ("contacts", self.contacts), ("wall contacts", self.wall_contacts),
            ("min separation", "n/a" if self.min_separation_m is None else f"{self.min_separation_m:.3f} m"),
            ("mismatch (RSS)", f"{self.mismatch_rss:.4f}"), ("mismatch", f"{self.mismatch_pct:.1f} %"),
            ("under / over", f"{self.under_pct:.1f} % / {self.over_pct:.1f} %"),
            ("completed", self.completed),
            ("battery depleted", ", ".join(self.battery_depleted) or "none"),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
