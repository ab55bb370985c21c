"""One episode of a parallel environment flown by a policy: the loop every script shares.

Runs, benchmarks, recordings and animations all fly episodes the same way::

    report = run_episode(env, make_policy("epos-pf"), seed=7)

``env`` is any parallel environment with ``reset``, ``step``, ``agents`` and ``unwrapped.report()``
(the PettingZoo env, or a wrapper of it); ``policy`` anything with ``reset(env, seed)`` and
``act(observations) -> actions``. This module imports no environment, PettingZoo or Gymnasium.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Protocol

if TYPE_CHECKING:
    from ..sim.report import MissionReport

__all__ = ["run_episode"]


class _Acting(Protocol):
    def reset(self, env: Any, seed: int | None = None) -> None: ...

    def act(self, observations: dict[str, Any]) -> dict[str, Any]: ...


def run_episode(env: Any, policy: _Acting, seed: int | None = None,
                on_step: Callable[[Any, dict[str, Any] | None], None] | None = None) -> MissionReport:
    """Reset ``env`` and then ``policy`` with ``seed``, fly until no agent is left, and return the
    final report (``env.unwrapped.report()``).

    ``on_step(env, actions)`` is called once after the reset with ``actions=None`` (the starting
    state) and then after every step with the actions just sent, e.g. to record a trace or collect
    frames.
    """
    observations, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    if on_step is not None:
        on_step(env, None)
    while env.agents:
        actions = policy.act(observations)
        observations, *_ = env.step(actions)
        if on_step is not None:
            on_step(env, actions)
    return env.unwrapped.report()
