"""Global and local cost functions of I-EPOS, on batches of candidate responses.

Every global cost takes ``x`` of shape ``(..., d)`` (candidate aggregate responses) and returns
``(...)``. Two arithmetic modes:

- ``exact=True`` sums along ``d`` strictly left to right and evaluates every formula in the Java
  EPOS order, so costs are bit-identical to the Java program's and its exact ties are reproduced;
- ``exact=False`` uses NumPy's (pairwise) reductions: the same values to rounding, faster.

Definitions (population statistics throughout, as in the Java tool):

- ``VAR``: variance of ``x``.
- ``RSS``: ``sum((s(x) - z)^2)`` with ``s`` the scaling of the response (``STD``:
  ``(x - mean) / (std + 1e-10)``; ``UNIT-LENGTH``: ``x / (|x| + 1e-10)``; ``MIN-MAX``:
  ``(x - min) / (max - min)``) and ``z`` the scaled goal (see :class:`GlobalCost`).
- ``RMSE``: the goal rescaled to the response's mean and spread,
  ``g' = (g - mean(g)) * std(x) / (std(g) + 1e-10) + mean(x)``, then ``sqrt(mean((g' - x)^2))``.
- ``XCORR``: minus the zero-lag cross-correlation coefficient,
  ``-sum((x - mean x)(g - mean g)) / (d std(g) std(x) + 1e-10)``.
- ``SQR``: squared distance to the goal, ``sum((x - g)^2)``.
- ``MIS``: M-SET's "sensing mission mismatch", ``log10(sum((x - g)^2))`` (``-inf`` on the goal
  itself). Monotone in ``SQR``, so I-EPOS selects the same plans with either; the logged global
  costs differ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GLOBAL_COSTS", "SCALINGS", "LOCAL_COSTS", "GlobalCost", "local_costs", "scale"]

GLOBAL_COSTS = ("VAR", "RSS", "RMSE", "XCORR", "SQR", "MIS")
SCALINGS = ("STD", "UNIT-LENGTH", "MIN-MAX")
LOCAL_COSTS = ("INDEX", "DISC", "PREF")
_NEEDS_GOAL = {"RSS", "RMSE", "XCORR", "SQR", "MIS"}
_JAVA_MIN_VALUE = 5e-324  # Double.MIN_VALUE, the Java tool's starting point for max()


def _sum(x: np.ndarray, exact: bool) -> np.ndarray:
    if not exact:
        return x.sum(axis=-1)
    total = np.zeros(x.shape[:-1])
    for i in range(x.shape[-1]):
        total += x[..., i]
    return total


def _log10(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):  # log10(0) = -inf: a response on the goal
        return np.log10(x)


def _mean(x, exact):
    return _sum(x, exact) / x.shape[-1]


def _variance(x, exact):
    dev = x - _mean(x, exact)[..., None]
    return _sum(dev * dev, exact) / x.shape[-1]


def scale(x: np.ndarray, scaling: str, exact: bool = False) -> np.ndarray:
    """Scale signals ``(..., d)`` with ``STD``, ``UNIT-LENGTH`` or ``MIN-MAX``."""
    if scaling == "STD":
        mean = _mean(x, exact)[..., None]
        std = np.sqrt(_variance(x, exact))[..., None]
        return (x - mean) / (std + 1e-10)
    if scaling == "UNIT-LENGTH":
        norm = np.sqrt(_sum(x * x, exact))[..., None]
        return x / (norm + 1e-10)
    if scaling == "MIN-MAX":
        lo = x.min(axis=-1, keepdims=True)
        hi = x.max(axis=-1, keepdims=True)
        if exact:
            hi = np.maximum(hi, _JAVA_MIN_VALUE)
        with np.errstate(invalid="ignore", divide="ignore"):
            return (x - lo) / (hi - lo)
    raise ValueError(f"unknown scaling {scaling!r}; choose one of {', '.join(SCALINGS)}")


@dataclass(frozen=True)
class GlobalCost:
    """A global cost function with its goal.

    Args:
        name: one of ``VAR``, ``RSS``, ``RMSE``, ``XCORR``, ``SQR``, ``MIS``.
        goal: ``(d,)`` target signal (needed by all but ``VAR``).
        scaling: the ``RSS`` scaling of both signals.
        exact: Java arithmetic order (see the module docstring).
        goal_scaling: the scaling applied to the goal for ``RSS``; by default the same as
            ``scaling`` (the documented intent). The Java program always standardises the goal
            (``STD``) whatever ``scaling`` says; ``java_compat`` passes ``"STD"`` here.
    """

    name: str
    goal: np.ndarray | None = None
    scaling: str = "UNIT-LENGTH"
    exact: bool = False
    goal_scaling: str | None = None

    def __post_init__(self) -> None:
        name = self.name.upper()
        object.__setattr__(self, "name", name)
        if name not in GLOBAL_COSTS:
            raise ValueError(f"unknown cost {self.name!r}; choose one of {', '.join(GLOBAL_COSTS)}")
        if self.scaling not in SCALINGS:
            raise ValueError(f"unknown scaling {self.scaling!r}; choose one of {', '.join(SCALINGS)}")
        if name in _NEEDS_GOAL:
            if self.goal is None:
                raise ValueError(f"the {name} cost needs a goal (target) signal")
            goal = np.asarray(self.goal, dtype=np.float64).reshape(-1)
            if not np.all(np.isfinite(goal)):
                raise ValueError("the goal signal has a NaN or infinite value")
            object.__setattr__(self, "goal", goal)
            g = goal[None]
            exact = self.exact
            object.__setattr__(self, "_goal_mean", float(_mean(g, exact)[0]))
            object.__setattr__(self, "_goal_std", float(np.sqrt(_variance(g, exact))[0]))
            if name == "RSS":
                z = scale(g, self.goal_scaling or self.scaling, exact)[0]
                object.__setattr__(self, "_goal_scaled", z)

    @property
    def needs_goal(self) -> bool:
        return self.name in _NEEDS_GOAL

    @property
    def by_moments(self) -> bool:
        """Whether :meth:`of_sums` may use sums, squared norms and goal products instead of the
        candidates themselves (every cost but MIN-MAX-scaled RSS, and never in exact mode)."""
        return not self.exact and not (self.name == "RSS" and self.scaling == "MIN-MAX")

    @property
    def _weights(self) -> np.ndarray | None:
        """The vector whose dot product with a response the cost needs."""
        if self.name == "VAR":
            return None
        return self._goal_scaled if self.name == "RSS" else self.goal

    def moments(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(sum, squared norm, dot with the goal)`` of signals ``(..., d)``."""
        w = self._weights
        dot = x @ w if w is not None else np.zeros(x.shape[:-1])
        return x.sum(axis=-1), np.einsum("...i,...i->...", x, x), dot

    def of_sums(self, other: np.ndarray, cands: np.ndarray, cand_moments=None) -> np.ndarray:
        """Costs of ``other[:, None] + cands``: ``other (m, d)``, ``cands (m, C, d)`` -> ``(m, C)``.

        With :attr:`by_moments`, the cost follows from the moments of the sum, which need one
        batched dot product ``cands . other`` instead of materialising every candidate sum.
        """
        if not self.by_moments:
            return self(other[:, None, :] + cands)
        c_sum, c_norm2, c_dot = self.moments(cands) if cand_moments is None else cand_moments
        o_sum, o_norm2, o_dot = self.moments(other)
        cross = np.matmul(cands, other[:, :, None])[..., 0]
        total = o_sum[:, None] + c_sum
        norm2 = o_norm2[:, None] + 2.0 * cross + c_norm2
        dot = o_dot[:, None] + c_dot
        return self.from_moments(total, norm2, dot, other.shape[-1])

    def from_moments(self, total, norm2, dot, d: int) -> np.ndarray:
        """The cost of signals known by their sum, squared norm and goal product."""
        mean = total / d
        var = np.maximum(norm2 / d - mean * mean, 0.0)
        if self.name == "VAR":
            return var
        w = self._weights
        w_sum, w_norm2 = float(w.sum()), float(w @ w)
        if self.name in ("SQR", "MIS"):
            sq = norm2 - 2.0 * dot + w_norm2
            return sq if self.name == "SQR" else _log10(np.maximum(sq, 0.0))
        std = np.sqrt(var)
        centred_dot = dot - d * mean * self._goal_mean  # sum((x - mean x)(g - mean g))
        if self.name == "XCORR":
            return -(centred_dot / (d * self._goal_std * std + 1e-10))
        if self.name == "RMSE":
            a = std / (self._goal_std + 1e-10)
            sq = a * a * d * self._goal_std**2 - 2.0 * a * centred_dot + d * var
            return np.sqrt(np.maximum(sq, 0.0) / d)
        # RSS with STD or UNIT-LENGTH scaling
        if self.scaling == "STD":
            inv = 1.0 / (std + 1e-10)
            return d * var * inv * inv - 2.0 * (dot - mean * w_sum) * inv + w_norm2
        inv = 1.0 / (np.sqrt(norm2) + 1e-10)
        return norm2 * inv * inv - 2.0 * dot * inv + w_norm2

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        exact = self.exact
        if self.name == "VAR":
            return _variance(x, exact)
        if self.goal is not None and x.shape[-1] != len(self.goal):
            raise ValueError(f"responses have {x.shape[-1]} dimensions but the goal has {len(self.goal)}")
        if self.name == "RSS":
            diff = scale(x, self.scaling, exact) - self._goal_scaled
            return _sum(diff * diff, exact)
        if self.name in ("SQR", "MIS"):
            diff = x - self.goal
            sq = _sum(diff * diff, exact)
            return sq if self.name == "SQR" else _log10(sq)
        mean = _mean(x, exact)
        std = np.sqrt(_variance(x, exact))
        if self.name == "RMSE":
            factor = std / (self._goal_std + 1e-10)
            rescaled = (self.goal - self._goal_mean) * factor[..., None] + mean[..., None]
            diff = rescaled - x
            return np.sqrt(_sum(diff * diff, exact) / x.shape[-1])
        # XCORR
        total = _sum((x - mean[..., None]) * (self.goal - self._goal_mean), exact)
        return -(total / (x.shape[-1] * self._goal_std * std + 1e-10))


def local_costs(kind: str, scores: np.ndarray) -> np.ndarray:
    """Local cost of each plan: ``INDEX`` its position, ``DISC`` its score, ``PREF`` 1 - score.

    Args:
        scores: ``(N, P)`` plan scores (the number before ``:`` in an EPOS plan file).
    """
    kind = kind.upper()
    scores = np.asarray(scores, dtype=np.float64)
    if kind == "INDEX":
        return np.broadcast_to(np.arange(scores.shape[-1], dtype=np.float64), scores.shape).copy()
    if kind == "DISC":
        return scores.copy()
    if kind == "PREF":
        return 1.0 - scores
    raise ValueError(f"unknown local cost {kind!r}; choose one of {', '.join(LOCAL_COSTS)}")
