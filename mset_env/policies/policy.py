"""The policy interface shared by the paper's methods and RL agents, and the registry of policies.

The contract lives in the environment package; the paper's methods (``mset_env.baselines``) and
the trained models implement it and are reached through the registry's string entry points, so
this module imports none of them.

A policy is reset with the environment (it may plan offline with full knowledge of the mission,
through ``env.unwrapped.mission_start()``, as the paper's planning does) and then maps the live
agents' observations to actions; :func:`run_episode` (from :mod:`mset_env.policies.rollout`) flies one
episode that way::

    policy = make_policy("epos-pf")
    report = run_episode(env, policy, seed=0)

Decentralised policies use only each drone's own observation (plus the plan they were given).

:func:`make_policy` finds policies by name in :data:`POLICIES`, which maps names to factories or to
string entry points (``"mset_env.baselines.planned:EposPolicy"``) imported on first use, and
trained models through the loaders in :data:`MODEL_LOADERS`; :func:`register_policy` adds names.
Only what cannot run code loads by default: registered names and weights-only models; an entry
point that is not registered, and a model file that unpickles, need ``trust=True``.
"""

from __future__ import annotations

import importlib
import os
import re
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..files import load_json
from .rollout import run_episode
from ..sim.checks import did_you_mean
from ..sim.settings import flight_names

__all__ = ["Policy", "RandomPolicy", "ScriptedPolicy", "make_policy", "POLICIES", "MODEL_LOADERS",
           "register_policy", "run_episode", "check_trained_model", "training_settings", "flight_settings", "flight_env",
           "UntrustedModelError", "OutsideTrainingWarning", "check_training_range", "mission_family",
           "require_trust"]


class Policy:
    """Base class: override :meth:`reset` and :meth:`act`.

    ``flies_in`` names the env settings the policy must fly in (a trained model's action mode,
    decision period, task...: see :func:`flight_settings`); ``mset run`` and ``mset bench`` make
    each policy's env with them. The paper's methods fly the default env (velocity actions)."""

    name = "policy"
    flies_in: dict = {}
    insist: bool = False  # a trained model flies outside its training range (with a warning) instead of refusing

    def reset(self, env, seed: int | None = None) -> None:
        """Prepare for an episode of ``env`` (just reset), seeded."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, Any]:
        """Actions for every agent in ``observations``."""
        raise NotImplementedError

    def planned_view(self) -> dict[str, float]:
        """M-SET's plan-level scores of what the policy planned for the last episode (the planned
        view, SPEC section 5.3), keys ``planned_*``; empty for a policy that does not plan."""
        return {}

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


# Built-in names resolve to entry points, imported only when asked for (as Gymnasium's registry
# does), so that this module imports none of the methods and none of the RL frameworks.
POLICIES: dict[str, str | Callable[..., Policy]] = {
    "random": RandomPolicy,
    "epos": "mset_env.baselines.planned:EposPolicy",
    "epos-pf": "mset_env.baselines.potential:EposPfPolicy",
    "epos-ca": "mset_env.baselines.scheduling:EposCaPolicy",
    "greedy-pf": "mset_env.baselines.potential:GreedyPfPolicy",
    # M-SET's methods as M-SET ran them: its plans and selection, its avoidance on the plans.
    "mset-epos": "mset_env.baselines.mset_methods:MsetEposPolicy",
    "mset-epos-ca": "mset_env.baselines.mset_methods:MsetEposCaPolicy",
    "mset-epos-pf": "mset_env.baselines.mset_methods:MsetEposPfPolicy",
    # The training recipe's model, shipped with the package (weights-only: no trust needed).
    "ppo-testbed": "mset_env.policies.models:ppo_testbed",
    # The safe recipe's (PPO-Lagrangian), seed 0.
    "ppo-testbed-safe": "mset_env.policies.models:ppo_testbed_safe",
    # The swarm-scale recipe's (size-free observation: any mission, up to 16 drones), seed 0.
    "ppo-swarm": "mset_env.policies.models:ppo_swarm",
}

# Loaders of trained-model files, tried in turn: each returns a policy, or None for a file that is
# not its kind, and takes ``trust``; a loader whose framework is not installed is skipped. The
# package's own weights-only models come first and need no trust; the others unpickle.
MODEL_LOADERS: list[str] = ["mset_env.policies.models:load_weights_policy", "mset_env.train.sb3:load_sb3_policy",
                            "mset_env.train.rllib:load_rllib_policy"]


class UntrustedModelError(ValueError):
    """Loading this policy would run code from outside the package; it needs ``trust=True``."""


def require_trust(label, why: str, trust: bool) -> None:
    """Raise :class:`UntrustedModelError` for ``label`` (whose loading ``why`` explains) unless
    ``trust``."""
    if not trust:
        raise UntrustedModelError(f"{label}: {why}, which can run any code the file's author chose; "
                                  f"pass trust=True (--trust-model on the command line) only for files you "
                                  f"trust, or fly a weights-only model (model.npz + model.json, see "
                                  f"`mset export-model`)")


def register_policy(name: str, factory: str | Callable[..., Policy]) -> None:
    """Make ``make_policy(name, **kwargs)`` call ``factory(**kwargs)``; ``factory`` is a callable
    or an entry point ``"package.module:factory"``, imported at the first use. Registering is the
    trusting step: registered names need no trust flag."""
    POLICIES[name.lower()] = factory


def make_policy(spec: str | Policy, trust: bool = False, **kwargs) -> Policy:
    """A policy by name (``epos``, ``epos-ca``, ``epos-pf``, ``greedy-pf``, ``random`` or one given to
    :func:`register_policy`), by the path of a weights-only model (``model.npz`` + ``model.json``,
    what ``mset train sb3`` writes; see :mod:`mset_env.policies.models`), or, with ``trust=True`` only, by
    entry point ``package.module:factory`` (importing it runs its module) or by a file that
    unpickles when loaded (an SB3 ``.zip``, an RLlib checkpoint folder; their frameworks
    installed). Without ``trust`` those raise :class:`UntrustedModelError` before reading them."""
    if isinstance(spec, Policy):
        return spec
    text = str(spec)
    factory = POLICIES.get(text.lower())
    if factory is None and ":" in text and not os.path.exists(text):
        require_trust(repr(text), "making this policy imports the module it names", trust)
        factory = text
    if factory is not None:
        if isinstance(factory, str):
            try:
                factory = _entry_point(factory)
            except (ImportError, AttributeError) as exc:
                raise ValueError(f"cannot load policy entry point {factory!r}: {exc}") from exc
        policy = factory(**kwargs)
        if not isinstance(policy, Policy):
            raise ValueError(f"policy {text!r} did not return a Policy")
        return policy
    if os.path.exists(text):
        for loader in MODEL_LOADERS:
            try:
                load = _entry_point(loader)
            except ImportError:  # the loader's framework is not installed
                continue
            policy = load(text, trust=trust, **kwargs)
            if policy is not None:
                return policy
        raise ValueError(f"{text}: not a model file this installation can load (a weights-only model is "
                         f"model.npz beside model.json, an SB3 model a zip holding policy.pth, an RLlib "
                         f"checkpoint a folder)")
    if any(sep in text for sep in (os.sep, os.altsep) if sep) or Path(text).suffix in (".npz", ".json", ".zip"):
        raise ValueError(f"{text}: no such file or folder (the path of a trained model was expected)")
    raise ValueError(f"unknown policy {spec!r}{did_you_mean(text, POLICIES)}; choose one of "
                     f"{', '.join(sorted(POLICIES))}, the path of a trained model, or (trusted) an entry point "
                     f"'module:factory'")


def _entry_point(text: str) -> Callable[..., Any]:
    """The object an entry point ``package.module:attribute`` names, imported now."""
    module, _, attr = text.partition(":")
    return getattr(importlib.import_module(module), attr)


MAX_SETTINGS_BYTES = 2**20
"""Largest ``config.json`` of training settings read, in bytes (``mset train`` writes about 2 KB)."""


def training_settings(config_json) -> dict:
    """The training configuration saved beside a model (``config.json``: its ``"config"`` object),
    or {} when there is no such file. A file that is not a regular file of at most
    :data:`MAX_SETTINGS_BYTES` holding a JSON object raises ``ValueError`` naming it."""
    path = Path(config_json)
    if not os.path.lexists(path):
        return {}
    data = load_json(path, MAX_SETTINGS_BYTES, "the training settings", ValueError)
    settings = data.get("config", {}) if isinstance(data, dict) else None
    if not isinstance(settings, dict):
        raise ValueError(f"{path}: the training settings must be a JSON object with a 'config' object")
    return settings


FLIGHT_FIELDS = flight_names("field")  # a training config's fields a trained model flies in
FLIGHT_KEYWORDS = flight_names("keyword")  # ... and its env keywords


def flight_settings(settings: dict) -> dict:
    """The env settings a model trained with ``settings`` (its ``model.json`` ``env``, or its
    training config) must fly in: ``action_mode``, ``action_repeat``, ``max_cycles`` (when the
    training fixed it) and, from its env keywords, ``task``, ``waypoint_control`` and
    ``n_neighbors``. Its mission, drones and physics are the flight's own business."""
    out = {k: settings[k] for k in FLIGHT_FIELDS if settings.get(k) is not None}
    env = settings.get("env_kwargs") or {}
    if isinstance(env, dict):
        out.update({k: env[k] for k in FLIGHT_KEYWORDS if k in env})
    return out


def flight_env(policy, action_mode: str | None = None, max_cycles: int | None = None,
               env: dict | None = None) -> tuple[int | None, str, dict]:
    """``(max_cycles, action_mode, env keywords)`` ``policy`` flies in: its ``flies_in`` (a trained
    model's action mode, decision period, task...; velocity mode otherwise), with what is given
    explicitly taking precedence (``action_mode`` and ``max_cycles`` when not None, every ``env``
    key). ``mset run`` and ``mset bench`` make each policy's env with it."""
    flight = dict(getattr(policy, "flies_in", None) or {})
    own_mode = flight.pop("action_mode", "velocity")
    own_cycles = flight.pop("max_cycles", None)
    return (max_cycles if max_cycles is not None else own_cycles, action_mode or own_mode,
            {**flight, **(env or {})})


class OutsideTrainingWarning(UserWarning):
    """A trained model flies an env outside its training range because it was told to insist."""


def mission_family(name: str) -> str:
    """The family of a mission by its name: ``testbed-s1003`` (a seeded map) is a ``testbed``."""
    return re.sub(r"-s\d+$", "", str(name))


def check_training_range(env, settings: dict, label, insist: bool = False) -> None:
    """Refuse (``ValueError``, naming the range) an env whose drone count lies outside the counts
    a model was trained with, or whose mission is of another family than the ones it was trained
    on (its training ``settings``: ``n_drones``, ``mission``); with ``insist`` warn
    (:class:`OutsideTrainingWarning`) and let it fly."""
    problems = []
    counts = settings.get("n_drones")
    counts = [counts] if isinstance(counts, int) else list(counts or ())
    if counts and all(isinstance(c, int) for c in counts) and not min(counts) <= env.n_drones <= max(counts):
        trained = f"{min(counts)}" if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}"
        problems.append(f"it was trained with {trained} drones, this env has {env.n_drones}")
    missions = settings.get("mission")
    missions = [missions] if isinstance(missions, str) else list(missions or ())
    families = {mission_family(Path(m).stem if m.lower().endswith(".csv") else m) for m in missions
                if isinstance(m, str)}
    flown = mission_family(env.mission.name)
    if families and flown not in families:
        problems.append(f"it was trained on {' and '.join(sorted(map(repr, families)))} missions, this env flies "
                        f"{flown!r}")
    if not problems:
        return
    text = f"{label}: outside the model's training range: {'; '.join(problems)}"
    if not insist:
        raise ValueError(f"{text} (insist=True, or --insist, flies it anyway)")
    warnings.warn(f"{text}; flown anyway (insist)", OutsideTrainingWarning, stacklevel=3)


def check_trained_model(env, observation_space, action_space, settings: dict, label, insist: bool = False) -> None:
    """Refuse an env a trained model cannot fly: another observation shape, another action space
    (type, size, start, shape or bounds), or another decision period than the one in its training
    ``settings`` (whose ``action_repeat``, when given, must be a whole number >= 1); and, unless
    ``insist``, one outside its training range (:func:`check_training_range`)."""
    agent = env.possible_agents[0]
    shape = env.observation_space(agent).shape
    if shape != observation_space.shape:
        raise ValueError(f"{label}: the model expects observations of shape {observation_space.shape}, "
                         f"the environment gives {shape}")
    act = env.action_space(agent)
    if act != action_space:  # Gymnasium compares the type, size, start, shape, dtype and bounds
        raise ValueError(f"{label}: the model acts in {action_space}, the environment expects {act} "
                         f"(action mode {env.action_mode!r})")
    check_training_range(env, settings, label, insist)
    repeat = settings.get("action_repeat")
    if repeat is None:
        return
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ValueError(f"{label}: the model's training setting action_repeat is {repeat!r}, not a whole number "
                         f">= 1")
    if repeat != env.action_repeat:
        raise ValueError(f"{label}: the model was trained with action_repeat={repeat}, the environment has "
                         f"action_repeat={env.action_repeat} (pass --env action_repeat={repeat})")
    flight = flight_settings(settings)
    for key in ("task", "waypoint_control"):
        want, have = flight.get(key, "sensing" if key == "task" else "direct"), getattr(env, key, None)
        if have is not None and want != have:
            raise ValueError(f"{label}: the model was trained with {key}={want!r}, the environment has "
                             f"{key}={have!r} (pass --env {key}={want})")
