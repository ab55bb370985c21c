"""A cost constraint for training: the Lagrange multiplier of PPO-Lagrangian, by dual ascent.

The problem is ``max E[return]`` subject to ``E[episode cost per drone] <= budget``, where a step's
cost is ``infos["cost"]`` (the drone's risk distance below D_min plus its new contacts, see the
docs/training.md, the safe recipe). Its Lagrangian relaxation trains on the penalised reward
``r - lambda * c``; between updates ``lambda`` climbs while the episodes of the last rollout cost
more than the budget and falls (never below 0) while they cost less::

    lambda <- max(0, lambda + lr * clip((J_c - budget) / budget, -1, 1))

``J_c`` is the mean episode cost per drone of the episodes that ended in the rollout (a rollout in
which none ended leaves ``lambda`` as it is). The step is relative to the budget and clipped, so
``lr`` does not depend on the cost's units and ``lambda`` moves by at most ``lr`` per update, up or
down alike (an unclipped step after a first rollout of untrained, costly episodes would raise it
by hundreds, and bring it down by at most ``lr`` per update).

Framework-free: :mod:`mset_env.train.sb3` applies it to SB3's PPO (:class:`CostPenalty` there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["Lagrangian"]


@dataclass
class Lagrangian:
    """The multiplier ``value`` of the constraint ``E[episode cost] <= budget`` (module docstring)."""

    budget: float
    lr: float = 1.0
    value: float = 0.0
    max_value: float = 1e4
    episode_costs: list[float] = field(default_factory=list)  # of the episodes since the last update

    def __post_init__(self) -> None:
        for name, low in (("cost_budget", 0.0), ("lagrangian_lr", 0.0)):
            value = self.budget if name == "cost_budget" else self.lr
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= low:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.value) and 0 <= self.value <= self.max_value):
            raise ValueError(f"the Lagrange multiplier must be in [0, {self.max_value:g}], got {self.value!r}")
        self.budget, self.lr, self.value = float(self.budget), float(self.lr), float(self.value)

    def record(self, costs) -> None:
        """Add the costs of episodes that ended (one number per drone and episode)."""
        self.episode_costs.extend(float(c) for c in costs)

    def update(self) -> float | None:
        """One dual-ascent step from the episodes recorded since the last; returns their mean
        cost (None when none ended: the multiplier stays)."""
        if not self.episode_costs:
            return None
        mean = sum(self.episode_costs) / len(self.episode_costs)
        self.episode_costs.clear()
        excess = min(1.0, max(-1.0, (mean - self.budget) / self.budget))
        self.value = min(self.max_value, max(0.0, self.value + self.lr * excess))
        return mean

    def state(self) -> dict[str, float]:
        """What a checkpoint keeps to resume the constraint."""
        return {"cost_budget": self.budget, "lagrangian_lr": self.lr, "lagrange_multiplier": self.value}
