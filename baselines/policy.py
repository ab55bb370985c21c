"""The policy interface shared by the paper's methods and RL agents.

A policy is reset with the environment (it may plan offline with full knowledge of the mission,
through ``env.unwrapped.mission_start()``, as the paper's planning does) and then maps the live
agents' observations to actions::

    policy = make_policy("epos-pf")
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(policy.act(obs))

Decentralised policies use only each drone's own observation (plus the plan they were given).
"""

from __future__ import annotations

import importlib
import os
from typing import Any, Callable

import numpy as np

__all__ = ["Policy", "RandomPolicy", "ScriptedPolicy", "make_policy", "POLICIES", "register_policy",
           "run_episode"]


class Policy:
    """Base class: override :meth:`reset` and :meth:`act`."""

    name = "policy"

    def reset(self, env, seed: int | None = None) -> None:
        """Prepare for an episode of ``env`` (just reset), seeded."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        """Actions for every agent in ``observations``."""
        raise NotImplementedError

    def close(self) -> None:
        """Free resources."""


class RandomPolicy(Policy):
    """Uniform random actions from each agent's action space, seeded."""

    name = "random"

    def reset(self, env, seed: int | None = None) -> None:
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.rng = np.random.default_rng(seed)

    def act(self, observations):
        out = {}
        for agent in observations:
            space = self.env.action_space(agent)
            if hasattr(space, "n"):
                out[agent] = int(self.rng.integers(space.n))
            else:
                out[agent] = self.rng.uniform(space.low, space.high).astype(space.dtype)
        return out


class ScriptedPolicy(Policy):
    """Actions from a function of the observations (handy in tests and tutorials)."""

    name = "scripted"

    def __init__(self, fn: Callable[[dict[str, np.ndarray]], dict[str, Any]]) -> None:
        self.fn = fn

    def act(self, observations):
        return self.fn(observations)


POLICIES: dict[str, Callable[[], Policy]] = {"random": RandomPolicy}


def register_policy(name: str, factory: Callable[[], Policy]) -> None:
    POLICIES[name.lower()] = factory


def make_policy(spec: str | Policy, **kwargs) -> Policy:
    """A policy by name (``epos``, ``epos-ca``, ``epos-pf``, ``greedy-pf``, ``random``), by entry
    point ``package.module:factory``, or by the path of a trained model (SB3 ``.zip`` or an RLlib
    checkpoint folder, once the RL adapters are installed)."""
    if isinstance(spec, Policy):
        return spec
    _load_builtin_methods()
    key = str(spec).lower()
    if key in POLICIES:
        return POLICIES[key](**kwargs)
    text = str(spec)
    if ":" in text and not os.path.exists(text):
        module, _, attr = text.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"cannot load policy entry point {text!r}: {exc}") from None
        policy = factory(**kwargs)
        if not isinstance(policy, Policy):
            raise ValueError(f"entry point {text!r} did not return a Policy")
        return policy
    if os.path.exists(text):
        for loader in _MODEL_LOADERS:
            policy = loader(text, **kwargs)
            if policy is not None:
                return policy
        raise ValueError(f"{text}: not a model file this installation can load")
    raise ValueError(f"unknown policy {spec!r}; choose one of {', '.join(sorted(POLICIES))}, an "
                     f"entry point 'module:factory', or the path of a trained model")


def training_settings(config_json) -> dict:
    """The training configuration saved beside a model (``config.json``), or {} when absent."""
    import json
    from pathlib import Path

    path = Path(config_json)
    try:
        return json.loads(path.read_text()).get("config", {}) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def check_trained_model(env, observation_space, action_space, settings: dict, label) -> None:
    """Refuse an env a trained model cannot fly: another observation shape, another action space
    (type, size or shape), or another decision period than the one in its training ``settings``."""
    agent = env.possible_agents[0]
    shape = env.observation_space(agent).shape
    if shape != observation_space.shape:
        raise ValueError(f"{label}: the model expects observations of shape {observation_space.shape}, "
                         f"the environment gives {shape}")
    act = env.action_space(agent)
    if (type(act) is not type(action_space) or getattr(act, "n", None) != getattr(action_space, "n", None)
            or act.shape != action_space.shape):
        raise ValueError(f"{label}: the model acts in {action_space}, the environment expects {act} "
                         f"(action mode {env.action_mode!r})")
    repeat = settings.get("action_repeat")
    if repeat is not None and repeat != env.action_repeat:
        raise ValueError(f"{label}: the model was trained with action_repeat={repeat}, the environment has "
                         f"action_repeat={env.action_repeat} (pass --env action_repeat={repeat})")


def _loader(module: str, function: str):
    """A model loader that is skipped when its framework is not installed."""

    def load(path: str, **kwargs):
        try:
            return getattr(importlib.import_module(module), function)(path, **kwargs)
        except ImportError:
            return None

    return load


_MODEL_LOADERS: list[Callable[..., Policy | None]] = [_loader("mset_env.train_sb3", "load_sb3_policy"),
                                                      _loader("mset_env.train_rllib", "load_rllib_policy")]


def _load_builtin_methods() -> None:
    from . import methods  # noqa: F401  (registers the paper's four methods)


def run_episode(env, policy: Policy, seed: int | None = None, on_step=None):
    """Reset ``env`` and ``policy`` with ``seed`` and run one episode; returns the final report.

    ``on_step(env)`` is called after every step (e.g. to collect frames)."""
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    report = None
    while env.agents:
        obs, _, _, _, infos = env.step(policy.act(obs))
        if on_step is not None:
            on_step(env)
        for info in infos.values():
            report = info.get("report", report)
    return report
