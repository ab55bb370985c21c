"""The benchmark: methods x numbers of drones x maps x seeds, resumable, on processes or Ray.

A sweep is a list of runs, each ``(method, mission, n_drones, map, seed)``: the mission with the
map's seeded requirements (``mission_seed=map``), flown once by the method with the episode seed
``seed * 100003 + map``. A run's key holds everything that decides its result:
``method|mission|n_drones|map|seed|v2:<digest>``, readable at the front, then (after the key
format's version) a SHA-256 of the run's fully resolved env settings (every field of the
:class:`~mset_env.sim.core.EnvSettings` that :func:`~mset_env.sim.core.make_settings` builds, defaults
included: the world, the drone preset, the reward weights, the resolved ``max_cycles``, the action
mode...), of the resolved mission's content (a rewritten mission file is another mission) and of the
policy (its name and class, what it is built with, and the content of the files it is built from: a
trained model's files, a plan file). So a rerun after any of these changed flies the run again and
never reports the old result; a run whose mission, policy or settings change while its sweep runs
fails instead of being recorded under the key planned. What a sweep folder guarantees:

- Each run once. A configuration lists every method, mission, drone count, map and seed once (a
  value given twice is refused: :class:`SweepConfigError`; registered methods and built-in missions
  are named in any case, a path in any spelling: ``m``, ``./m/`` and ``m/model.json`` name the one
  model ``m/model.npz``), so no key is planned twice; a key already in ``runs.jsonl`` is skipped.
- Nothing finished is lost. Every finished run is appended at once to ``runs.jsonl`` (one JSON
  object per line, synced), so an interrupted, killed or failing sweep keeps what it flew and a
  rerun resumes. A line cut off by an interruption (or a garbled or repeated one, or a row without
  the fields and types of a result, or with a number that is not finite) is dropped when the next
  sweep opens the folder, which rewrites the file whole and notes each line dropped; that run runs
  again. Rows keyed under an older key format are kept in the file but not reported (their runs
  are flown again under the current key).
- One sweep at a time per folder: a sweep holds an ``flock`` on ``.lock`` (released by the
  operating system when its process ends, however it ends); a second sweep fails at once with
  :class:`SweepBusyError`, naming the holder's pid. Ray workers do not take the lock (only the
  process that writes does).
- Whole files, never written through a link. ``results.csv`` (and ``results.parquet`` with
  pyarrow), ``provenance.json`` (package version, git revision, configuration, the settings each
  method flew with, seeds, machine), ``summary.md`` and the figures are written to a temporary file
  in the folder, synced and renamed over the old one (a link or special file at the name is
  replaced, its target untouched), so a crash or a full disk leaves the previous version whole.
  ``.lock`` and ``runs.jsonl``, written in place, are refused if they are a symbolic link, a
  special file or a file of several names; every file the sweep reads is refused unless it is a
  regular file within its size bound. The sweep deletes only its own temporary files of the names
  it writes (left by a process killed while writing), never a user's file. An I/O error or an
  unusable folder raises :class:`OutputError`, which names the file and keeps every finished run.
- Local worker processes end with the sweep's process, even when it is killed (each watches the
  parent's sentinel, which the operating system makes ready when the parent dies).
- Sizes are bounded (:data:`LIMITS`): a configuration is checked on construction, whether it comes
  from Python, a JSON file (:func:`read_config_file`) or the command line.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import hashlib
import itertools
import json
import math
import os
import platform
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

import filelock
import numpy as np

from .sim.checks import is_integer, is_json_number
from .sim.settings import per_run_names
from .progress import Progress
from .files import (atomic_output, check_replaceable, load_json, open_output, parse_json, read_bounded,
                    remove_temporaries, shown)

__all__ = ["SweepConfig", "SweepLimits", "LIMITS", "PRESETS", "Run", "RunError", "SweepConfigError",
           "OutputError", "SweepBusyError", "parse_maps", "check_settings", "read_config_file", "model_digest",
           "plan_runs", "run_one", "check_config", "sweep",
           "load_results", "summary_rows", "summary_text", "summary_markdown", "plot_figure",
           "figure_path", "write_report", "VIEWS", "planned_markdown"]

METHODS = ("epos", "epos-ca", "epos-pf", "greedy-pf")
ACTION_MODES = ("velocity", "waypoint")


@dataclass(frozen=True)
class SweepLimits:
    """Bounds on a sweep's settings, checked before anything is planned or flown."""

    max_runs: int = 100_000  # methods x missions x drone counts x maps x seeds
    max_maps: int = 100_000
    max_map_id: int = 2**31 - 1  # a map is the seed of the mission's requirements
    max_drones: int = 256  # drones per mission
    max_seeds: int = 10_000
    max_seed: int = 2**31 - 1
    max_cycles: int = 1_000_000  # decisions per episode
    max_config_bytes: int = 16 * 2**20  # a JSON file of settings
    # runs.jsonl, read whole when a sweep opens its folder: max_runs rows of about 21 KB (a testbed
    # run writes 1.5 KB, 64 drones on a 10x10 map 13 KB, 256 drones on a 10x10 grid 37 KB)
    max_runs_bytes: int = 2 * 2**30


LIMITS = SweepLimits()

# Set by the sweep for each run; an ``env`` setting may not override them.
_RUN_ARGUMENTS = per_run_names()  # the settings each run sets (mset_env.sim.settings)


class SweepConfigError(ValueError):
    """A sweep setting is invalid; the message names the setting and the value."""


class RunError(RuntimeError):
    """A run of the sweep failed; the message names the run."""


class OutputError(RuntimeError):
    """The output folder cannot be used or written; the message names it and what is kept."""


class SweepBusyError(OutputError):
    """Another sweep is writing to the same output folder."""


# ----------------------------------------------------------------------------- configuration

def _whole(key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SweepConfigError(f"{key}: {value!r} is not a whole number")
    return int(value)


def _distinct(key: str, values: tuple, identity: Callable = lambda value: value) -> tuple:
    """``values``, refused if two have one ``identity`` (the same file, for paths)."""
    seen: dict = {}
    for value in values:
        same = identity(value)
        if same in seen:
            first = seen[same]
            twice = f"{value!r} is given twice" if first == value else f"{first!r} and {value!r} are the same file"
            raise SweepConfigError(f"{key}: {twice}; list each value once (each run is flown once)")
        seen[same] = value
    return values


def _numbers(key: str, value, low: int, high: int, max_count: int) -> tuple[int, ...]:
    """Distinct whole numbers in ``low..high``, at most ``max_count`` of them."""
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Iterable):
        raise SweepConfigError(f"{key}: expected a list of whole numbers, got {value!r}")
    try:
        count = len(value) if hasattr(value, "__len__") else 0
    except OverflowError:  # a range longer than any list
        raise SweepConfigError(f"{key}: more values than the limit of {max_count}") from None
    if count > max_count:  # before a huge range is materialised
        raise SweepConfigError(f"{key}: {count} values, more than the limit of {max_count}")
    numbers = tuple(_whole(key, v) for v in value)
    if not numbers:
        raise SweepConfigError(f"{key}: the list is empty")
    if len(numbers) > max_count:
        raise SweepConfigError(f"{key}: {len(numbers)} values, more than the limit of {max_count}")
    for n in numbers:
        if not low <= n <= high:
            raise SweepConfigError(f"{key}: {n} is outside {low}..{high}")
    return _distinct(key, numbers)


def _names(key: str, value) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)):
        raise SweepConfigError(f"{key}: expected a list of names, got {value!r}")
    if not value:
        raise SweepConfigError(f"{key}: the list is empty")
    for name in value:
        if not isinstance(name, str) or not name.strip():
            raise SweepConfigError(f"{key}: {name!r} is not a name")
        if "|" in name:
            raise SweepConfigError(f"{key}: {name!r} contains '|', which separates the fields of a run's key")
    return tuple(value)


def _path_name(name: str) -> str:
    """An existing path as one spelling (``./m/`` as ``m``), other names as given."""
    return os.path.normpath(name) if os.path.exists(name) else name


def _same_file(name: str) -> str:
    """What two names of one file share (their real path); other names stand for themselves."""
    return os.path.realpath(name) if os.path.exists(name) else name


def _methods(value) -> tuple[str, ...]:
    """Registered policies in lower case (make_policy reads them in any case); a weights-only model
    as its ``.npz`` (its folder and either file name one model); other paths normalised."""
    from mset_env.policies.policy import POLICIES
    from mset_env.policies.models import is_model, model_paths

    names = _names("methods", value)
    names = tuple(name.lower() if name.lower() in POLICIES
                  else _path_name(str(model_paths(name)[0]) if is_model(name) else name) for name in names)
    return _distinct("methods", names, _same_file)


def _missions(value) -> tuple[str, ...]:
    """Built-in missions in lower case (the registry reads them in any case), files normalised."""
    from mset_env.missions import is_generated

    names = _names("missions", value)
    names = tuple(name.strip().lower() if is_generated(name) else _path_name(name) for name in names)
    return _distinct("missions", names, _same_file)


def _env_settings(value) -> dict:
    if not isinstance(value, Mapping):
        raise SweepConfigError(f"env: expected an object of env arguments, got {value!r}")
    for key in value:
        if not isinstance(key, str) or not key.isidentifier():
            raise SweepConfigError(f"env: {key!r} is not an argument name")
        if key in _RUN_ARGUMENTS:
            raise SweepConfigError(f"env: {key!r} is set by the sweep for each run; use the sweep's own "
                                   f"settings (missions, drones, maps, max_cycles, action_mode)")
        if key == "render_mode":  # a window per run would wait for a display; `mset run --render` draws one
            raise SweepConfigError("env: 'render_mode' is not for sweeps, whose runs are not drawn (mset run "
                                   "--render draws one mission)")
    try:
        json.dumps(dict(value), sort_keys=True)
    except (TypeError, ValueError, RecursionError) as exc:
        raise SweepConfigError(f"env: the values must be JSON data ({exc})") from None
    return dict(value)


def _max_cycles(value) -> int | None:
    if value is None:
        return None
    cycles = _whole("max_cycles", value)
    if not 1 <= cycles <= LIMITS.max_cycles:
        raise SweepConfigError(f"max_cycles: {cycles} is outside 1..{LIMITS.max_cycles} "
                               f"(or null for the mission's time limit)")
    return cycles


def _per_mission(value) -> dict:
    """Per mission name (normalised as ``missions``), its ``drones`` and ``maps`` settings, each
    checked as the sweep's own; lists for JSON."""
    if not isinstance(value, Mapping):
        raise SweepConfigError(f"per_mission: expected an object of mission names, got {value!r}")
    out = {}
    for name, entry in value.items():
        (mission,) = _missions([name])
        if not isinstance(entry, Mapping) or set(entry) - {"drones", "maps"}:
            raise SweepConfigError(f"per_mission: {name!r} needs an object of 'drones' and/or 'maps', got {entry!r}")
        if mission in out:
            raise SweepConfigError(f"per_mission: {name!r} is given twice")
        out[mission] = {key: list(_CHECKS[key](entry[key])) for key in ("drones", "maps") if key in entry}
    return out


def _action_mode(value) -> str | None:
    if value is None:
        return None
    if value not in ACTION_MODES:
        raise SweepConfigError(f"action_mode: {value!r} is not one of {', '.join(ACTION_MODES)}")
    return value


_COUNT = re.compile(r"-?[0-9]+")  # a sign, so that "-1" is refused as a count
_RANGE = re.compile(r"([0-9]+)-([0-9]+)")
_LIST = re.compile(r"[0-9]+(,[0-9]+)+")


def _map_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:  # more digits than Python converts (4300)
        raise SweepConfigError(f"maps: a number of {len(text)} digits is outside 0..{LIMITS.max_map_id}") from None


def parse_maps(value) -> tuple[int, ...]:
    """The map ids a ``maps`` setting names: a count (``40``: maps 0 to 39), a range
    (``"1000-1039"``, both ends included), a list (``"3,7,9"``) or a sequence of ids."""
    if isinstance(value, str):
        text = value.strip()
        if _COUNT.fullmatch(text):
            value = _map_number(text)
        elif match := _RANGE.fullmatch(text):
            first, last = _map_number(match[1]), _map_number(match[2])
            if last < first:
                raise SweepConfigError(f"maps: the range {text!r} ends before it starts")
            if last > LIMITS.max_map_id:
                raise SweepConfigError(f"maps: {last} is outside 0..{LIMITS.max_map_id}")
            value = range(first, last + 1)
        elif _LIST.fullmatch(text):
            value = [_map_number(part) for part in text.split(",")]
        else:
            raise SweepConfigError(f"maps: {value!r} is not a count (40), a range (1000-1039) or a list (3,7,9)")
    if is_integer(value):
        if not 1 <= value <= LIMITS.max_maps:
            raise SweepConfigError(f"maps: a count of {value} maps is outside 1..{LIMITS.max_maps}")
        value = range(int(value))
    elif isinstance(value, (float, bool)) or value is None:
        raise SweepConfigError(f"maps: {value!r} is not a count (40), a range (1000-1039) or a list of map ids")
    return _numbers("maps", value, 0, LIMITS.max_map_id, LIMITS.max_maps)


@dataclass(frozen=True)
class SweepConfig:
    """What to run. ``missions`` are mission names (see :func:`mset_env.missions.resolve_mission`),
    ``maps`` map ids (or anything :func:`parse_maps` reads), ``env`` more keyword arguments of
    :func:`mset_env.parallel_env`. ``per_mission`` narrows the sweep for some missions: per
    mission name, ``drones`` and ``maps`` settings (each optional) that this mission is flown
    with, as far as the sweep's own ``drones`` and ``maps`` hold them (an intersection, so that
    ``--drones 16`` on a preset flies N = 16 wherever the preset does); a mission without an
    entry is flown with all of them.

    Every setting is checked on construction (:class:`SweepConfigError` names the setting and the
    value): the types; lists non-empty, each value once; drones, maps, seeds, ``max_cycles`` (or
    ``None``: the mission's time limit) and the number of runs within :data:`LIMITS`.
    """

    methods: tuple[str, ...] = METHODS
    drones: tuple[int, ...] = (1, 2, 3, 4)
    maps: tuple[int, ...] = tuple(range(40))
    seeds: tuple[int, ...] = (0,)
    missions: tuple[str, ...] = ("testbed",)
    max_cycles: int | None = None
    action_mode: str | None = None  # None: each method's own (trained models' flies_in; velocity otherwise)
    env: dict = field(default_factory=dict)
    per_mission: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        settings = check_settings({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        for key, value in settings.items():
            object.__setattr__(self, key, value)  # the checked, normalised form
        sizes = {"methods": len(self.methods), "missions": len(self.missions), "drone counts": len(self.drones),
                 "maps": len(self.maps), "seeds": len(self.seeds)}
        n_runs = self.n_runs
        if n_runs == 0:
            raise SweepConfigError(f"the sweep has no runs: per_mission leaves none of the drone counts "
                                   f"{list(self.drones)} or maps of its missions")
        if n_runs > LIMITS.max_runs:
            raise SweepConfigError(f"the sweep has {n_runs} runs ({'at most ' if self.per_mission else ''}"
                                   f"{' x '.join(f'{n} {k}' for k, n in sizes.items())}), "
                                   f"more than the limit of {LIMITS.max_runs}; split it into several sweeps")

    @property
    def n_runs(self) -> int:
        """The sweep's number of runs (methods x seeds x, per mission, drone counts x maps)."""
        return len(self.methods) * len(self.seeds) * sum(
            len(self.drones_of(m)) * len(self.maps_of(m)) for m in self.missions)

    def drones_of(self, mission: str) -> tuple[int, ...]:
        """The drone counts ``mission`` is flown with (see ``per_mission``)."""
        only = self.per_mission.get(mission, {}).get("drones")
        return self.drones if only is None else tuple(n for n in self.drones if n in only)

    def maps_of(self, mission: str) -> tuple[int, ...]:
        """The maps ``mission`` is flown on (see ``per_mission``)."""
        only = self.per_mission.get(mission, {}).get("maps")
        return self.maps if only is None else tuple(k for k in self.maps if k in only)

    @classmethod
    def from_dict(cls, data: Mapping) -> "SweepConfig":
        """A configuration from JSON-like settings: the keys of this class (unknown keys are refused),
        lists for the list settings; ``maps`` as :func:`parse_maps` reads it."""
        return cls(**check_settings(data))


# Each setting's check, in the order of SweepConfig's fields: the value checked and normalised.
_CHECKS: dict[str, Callable] = {
    "methods": _methods,
    "drones": lambda value: _numbers("drones", value, 1, LIMITS.max_drones, LIMITS.max_drones),
    "maps": parse_maps,
    "seeds": lambda value: _numbers("seeds", value, 0, LIMITS.max_seed, LIMITS.max_seeds),
    "missions": _missions,
    "max_cycles": _max_cycles,
    "action_mode": _action_mode,
    "env": _env_settings,
    "per_mission": _per_mission,
}


def check_settings(data: Mapping) -> dict:
    """``data``'s sweep settings (any of :class:`SweepConfig`'s keys; unknown keys are refused),
    each checked and normalised as :class:`SweepConfig` does. The number of runs, which needs
    every setting, is left to :class:`SweepConfig`."""
    if not isinstance(data, Mapping):
        raise SweepConfigError(f"the sweep settings must be an object of settings, got {type(data).__name__}")
    unknown = set(data) - set(_CHECKS)
    if unknown:
        raise SweepConfigError(f"unknown sweep setting(s) {sorted(map(str, unknown))}; known: {', '.join(_CHECKS)}")
    return {key: check(data[key]) for key, check in _CHECKS.items() if key in data}


def read_config_file(path: str | os.PathLike) -> dict:
    """The sweep settings of a JSON file (an object of :class:`SweepConfig`'s keys, each once, at most
    :attr:`SweepLimits.max_config_bytes`), checked by :func:`check_settings`. Raises
    :class:`SweepConfigError` naming the file; the settings may be completed (by a preset, by
    options) before :class:`SweepConfig` checks the sweep as a whole."""
    settings = load_json(path, LIMITS.max_config_bytes, "the sweep settings", SweepConfigError)
    try:
        return check_settings(settings)
    except SweepConfigError as exc:
        raise SweepConfigError(f"{path}: {exc}") from None


PRESETS = {
    "paper": SweepConfig(),
    "quick": SweepConfig(drones=(2, 4), maps=tuple(range(5))),
    "large": SweepConfig(drones=(16, 64), maps=tuple(range(5)),
                         missions=("grid5x5-traffic", "grid10x10-traffic")),
    # M-SET's swarm-scale experiment on its random maps: fewer maps as the maps and swarms grow.
    "scale": SweepConfig(
        drones=(1, 2, 4, 8, 16, 64), maps=tuple(range(20)),
        missions=("mset-random2x3", "mset-random3x3", "mset-random4x4", "mset-random5x5", "mset-random8x8",
                  "mset-random10x10"),
        per_mission={"mset-random2x3": {"drones": [1, 2, 4, 8, 16]},
                     "mset-random3x3": {"drones": [1, 2, 4, 8, 16]},
                     "mset-random4x4": {"drones": [2, 4, 8, 16], "maps": list(range(10))},
                     "mset-random5x5": {"drones": [2, 4, 8, 16], "maps": list(range(10))},
                     "mset-random8x8": {"drones": [4, 8, 16], "maps": list(range(5))},
                     "mset-random10x10": {"drones": [64], "maps": list(range(3))}}),
}


KEY_FORMAT = "v2"  # the version of a run key's tail; rows under another key are kept but not reported
_CURRENT_KEY = re.compile(rf"[^|]+\|[^|]+\|[0-9]+\|[0-9]+\|[0-9]+\|{KEY_FORMAT}:[0-9a-f]{{24}}")
# Fields of the env settings that the provenance leaves to the configuration (which names the
# missions, drone counts and maps) rather than listing once per run.
_PER_RUN = ("mission", "mission_spec", "n_drones", "mission_seed")


@dataclass(frozen=True, order=True)
class Run:
    """One mission flown once, as :func:`plan_runs` plans it. ``max_cycles``, ``action_mode`` and
    ``env`` are what its env is made with (``max_cycles`` None: the mission's time limit);
    ``trust`` lets the method be one whose loading runs code (an entry point, a model that
    unpickles: see :func:`mset_env.policies.policy.make_policy`); ``insist`` lets a trained model
    fly outside its training range (drone counts, mission family) with a warning instead of
    refusing; ``model`` is the
    :func:`model_digest` of a trained model's files; ``digest`` is the digest of everything that
    decides the result (the key's tail, see the module docstring), which :func:`run_one` checks
    before it flies, so that a run whose mission, policy or settings changed since it was planned
    is never recorded under its key."""

    method: str
    mission: str
    n_drones: int
    map: int
    seed: int
    max_cycles: int | None = field(default=None, compare=False)
    action_mode: str = field(default="velocity", compare=False)
    env: dict = field(default_factory=dict, compare=False)
    trust: bool = field(default=False, compare=False)
    model: str | None = field(default=None, compare=False)
    digest: str = field(default="", compare=False)
    insist: bool = field(default=False, compare=False)

    @property
    def key(self) -> str:
        return _key(self, self.digest)

    @property
    def name(self) -> str:
        """The key's readable part, ``method|mission|n_drones|map|seed``, which messages name a run by."""
        return f"{self.method}|{self.mission}|{self.n_drones}|{self.map}|{self.seed}"

    @property
    def episode_seed(self) -> int:
        return self.seed * 100003 + self.map


def _key(run: Run, digest: str) -> str:
    """The readable part (what :func:`_row_problem` checks against the row), then the digest."""
    return f"{run.name}|{KEY_FORMAT}:{digest}"


def plan_runs(config: SweepConfig, trust: bool = False, insist: bool = False) -> list[Run]:
    """Every run of ``config``, each key once (the configuration lists each value once), keyed by
    everything that decides its result (see the module docstring). Builds each method's policy and
    each run's env settings, and reads the trained models' and the missions' files for their
    digests; :class:`RunError` if one cannot be read or an env cannot be built."""
    return _plan(config, trust, insist)[0]


def _plan(config: SweepConfig, trust: bool, insist: bool = False) -> tuple[list[Run], dict]:
    """The runs of ``config`` and what each method flies with (for the provenance): per method, its
    policy's identity and, per mission, the env settings of its runs (:func:`_flown_with`)."""
    models = {m: model_digest(m) for m in config.methods}
    policies = {m: _policy(m, trust, insist) for m in config.methods}
    identities = {m: _policy_identity(m, policies[m], models[m]) for m in config.methods}
    identity_texts = {m: _text(identities[m]) for m in config.methods}
    flights = {m: method_settings(config, policies[m]) for m in config.methods}
    # Each distinct env is resolved once (the methods often share theirs), as its JSON text.
    envs: dict[tuple, tuple[dict, str]] = {}
    runs = []
    for mission in config.missions:
        for n in config.drones_of(mission):
            for m in config.methods:
                max_cycles, action_mode, env = flights[m]
                flight = json.dumps([max_cycles, action_mode, env], sort_keys=True)
                for k in config.maps_of(mission):
                    spec = (flight, mission, n, k)
                    if spec not in envs:
                        plain = _resolved_env(mission, n, k, max_cycles, action_mode, env)
                        envs[spec] = plain, _text(plain)
                    digest = _digest(envs[spec][1], identity_texts[m])
                    runs += [Run(m, mission, n, k, s, max_cycles, action_mode, env, trust, models[m], digest,
                                 insist) for s in config.seeds]
    by_flight: dict[tuple, list[dict]] = {}
    for (flight, mission, _, _), (plain, _) in envs.items():
        by_flight.setdefault((flight, mission), []).append(plain)
    flown_with = {key: _flown_with(plains) for key, plains in by_flight.items()}
    flown = {}
    for m in config.methods:
        flight = json.dumps(list(flights[m]), sort_keys=True)
        flown[m] = {"policy": identities[m],
                    "missions": {mission: flown_with[flight, mission] for mission in config.missions
                                 if (flight, mission) in flown_with}}
    return runs, flown


def _resolved_env(mission: str, n_drones: int, map_id: int, max_cycles: int | None, action_mode: str,
                  env: dict) -> dict:
    """The settings an env of the run would have, every field resolved (defaults included), by the
    function the env itself builds them with, as JSON data (:func:`_plain`)."""
    from .sim.core import make_settings

    try:
        settings = make_settings("parallel_env", mission, n_drones, action_mode, max_cycles, mission_seed=map_id,
                                 **env)
    except (TypeError, ValueError) as exc:  # a mission file gone bad, an env setting the env refuses
        raise RunError(f"cannot plan the runs of {mission} with {n_drones} drones on map {map_id}: {exc}") from None
    return _plain(settings)


def _text(plain) -> str:
    """JSON data as one canonical text (keys sorted, no spaces), what a digest is taken of."""
    return json.dumps(plain, sort_keys=True, separators=(",", ":"))


def _digest(env: str, policy: str) -> str:
    """A run key's tail: 24 hex digits (96 bits) of a SHA-256 of the run's resolved env settings
    (the mission's content among them) and its policy's identity, each as its :func:`_text`."""
    return hashlib.sha256(f"{env}\n{policy}".encode("utf-8")).hexdigest()[:24]


def _policy_identity(method: str, policy, model: str | None) -> dict:
    """What decides how a just-built policy flies: the method, the policy's class, its model's
    digest and what it was built with (its attributes before any reset, a file it names by the
    file's content: a plan file, a registered model's weights). The class attributes are code."""
    kind = type(policy)
    return {"method": method, "class": f"{kind.__module__}.{kind.__qualname__}", "model": model,
            "built_with": _plain(getattr(policy, "__dict__", {}), files=True)}


def _plain(value, files: bool = False, depth: int = 0):
    """``value`` as JSON data that identifies it: dataclasses by their fields, arrays by dtype,
    shape and a SHA-256 of their bytes, mappings and sequences item by item; with ``files``, a path
    (or a string) that names a regular file by that file's content (:func:`model_digest`), not by
    where it is (the package's own model is the same model wherever the package is installed).
    Other objects stand for their type only (a policy's network, whose files are keyed instead)."""
    if depth > 32:
        return "<nested too deeply>"
    if isinstance(value, (str, os.PathLike)):
        name = os.fspath(value)
        return {"file_sha256": model_digest(name)} if files and os.path.isfile(name) else name
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:  # the bytes of an object array are addresses
            return [_plain(v, files, depth + 1) for v in value.ravel()]
        data = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
        return {"dtype": value.dtype.str, "shape": list(value.shape), "sha256": data}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name), files, depth + 1) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v, files, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple, range)):
        return [_plain(v, files, depth + 1) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted((_plain(v, files, depth + 1) for v in value), key=lambda v: json.dumps(v, sort_keys=True))
    return f"<{type(value).__module__}.{type(value).__qualname__}>"


def _flown_with(envs: list[dict]) -> dict:
    """The env settings of a method's runs on one mission, as the provenance shows them: each field
    (but those the configuration names) with its value, or the list of its values where the runs
    differ (``max_cycles``, from each map's time limit, unless the sweep sets it)."""
    out = {}
    for name in envs[0]:
        if name in _PER_RUN:
            continue
        values = list({json.dumps(env[name], sort_keys=True): env[name] for env in envs}.values())
        try:
            values.sort()
        except TypeError:  # values that do not compare (dicts): in the order of the runs
            pass
        out[name] = values[0] if len(values) == 1 else values
    return out


def method_settings(config: SweepConfig, policy) -> tuple[int | None, str, dict]:
    """``(max_cycles, action_mode, env)`` a method flies the sweep in: the policy's own
    (``policy.flies_in``), with what the sweep sets explicitly taking precedence (see
    :func:`mset_env.policies.policy.flight_env`). So one sweep flies the paper's methods in velocity
    mode and a waypoint model in its own mode, decision period and task."""
    from mset_env.policies.policy import flight_env

    return flight_env(policy, config.action_mode, config.max_cycles, config.env)


def model_digest(method: str) -> str | None:
    """The first 16 hex digits of a SHA-256 of a trained model's files, or None for a method that
    names no file (a registered policy, an entry point). The files are a weights-only model's
    ``.npz`` and ``.json``, a model file (an SB3 zip), or every file of a model folder (an RLlib
    checkpoint), each with its name and size. Raises :class:`RunError` if one cannot be read."""
    from mset_env.policies.policy import POLICIES
    from mset_env.policies.models import is_model, model_paths

    if method.lower() in POLICIES:
        return None
    if is_model(method):
        files, root = list(model_paths(method)), None
    elif os.path.isdir(method):
        files, root = sorted(p for p in Path(method).rglob("*") if p.is_file()), Path(method)
    elif os.path.isfile(method):
        files, root = [Path(method)], None
    else:
        return None
    digest = hashlib.sha256()
    try:
        for path in files:
            name = path.relative_to(root).as_posix() if root else path.name
            digest.update(f"{name}\0{path.stat().st_size}\0".encode())
            with path.open("rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(block)
    except OSError as exc:
        raise RunError(f"{method}: cannot read the model's files to key its runs: {exc.strerror or exc}") from None
    return digest.hexdigest()[:16]


def _policy(method: str, trust: bool, insist: bool = False):
    """The one place a sweep makes its policies (the runs and :func:`check_config`)."""
    from mset_env.policies.policy import make_policy

    policy = make_policy(method, trust=trust)
    policy.insist = insist
    return policy


def _sweep_env(mission: str, n_drones: int, mission_seed: int | None, max_cycles: int | None,
               action_mode: str, env: dict):
    """The env every run of a sweep flies in."""
    import mset_env

    return mset_env.parallel_env(mission, n_drones=n_drones, mission_seed=mission_seed, max_cycles=max_cycles,
                                 action_mode=action_mode, **env)


def run_one(run: Run) -> dict:
    """Fly one run and return its result row (the run's fields, the resolved ``max_cycles`` and
    the flattened report). Refuses (``RuntimeError``) a planned run whose model, mission, policy or
    env settings have changed since it was planned, and a flight whose row is no result (a number
    the tables read that is missing or not finite)."""
    from mset_env.baselines.plans import plan_cache_info
    from mset_env.policies.rollout import run_episode

    start = time.perf_counter()
    generated = plan_cache_info()["misses"]
    model = model_digest(run.method) if run.model is not None else None
    if model != run.model:
        raise RuntimeError(f"the model {run.method} has changed since the sweep was planned; run the sweep "
                           f"again to fly the new one")
    policy = _policy(run.method, run.trust, run.insist)
    identity = _policy_identity(run.method, policy, model)  # before reset, which adds the episode's state
    env = _sweep_env(run.mission, run.n_drones, run.map, run.max_cycles, run.action_mode, run.env)
    settings = env.unwrapped.settings
    digest = _digest(_text(_plain(settings)), _text(identity))
    if run.digest and digest != run.digest:
        env.close()
        raise RuntimeError("the mission, the policy or the env settings of this run have changed since the sweep "
                           "was planned; run the sweep again to fly them as they are now")
    report = run_episode(env, policy, seed=run.episode_seed)
    env.close()
    planned = policy.planned_view()  # M-SET's plan-level scores, for the methods that plan
    row = {"key": _key(run, digest), "method": run.method, "mission": run.mission, "n_drones": run.n_drones,
           "map": run.map, "seed": run.seed, "action_mode": run.action_mode, "max_cycles": settings.max_cycles,
           **({"model_digest": run.model} if run.model is not None else {}),
           "team_return": round(env.unwrapped.team_return, 6),
           "wall_s": round(time.perf_counter() - start, 3),
           "plans_generated": plan_cache_info()["misses"] - generated}
    flat = report.to_dict()
    flat.pop("n_drones", None)
    row.update({f"report_{k}" if k in row else k: v for k, v in flat.items()})
    row.update(planned)
    problem = _row_problem(row)
    if problem:
        raise RuntimeError(f"the flight gave {problem}, which is no result")
    return row


def _run_named(run: Run) -> dict:
    try:
        return run_one(run)
    except Exception as exc:  # noqa: BLE001 - re-raised with the run's name
        raise RunError(f"run {run.name} failed: {type(exc).__name__}: {exc}") from exc


def check_config(config: SweepConfig, trust: bool = False, insist: bool = False) -> None:
    """Raise ``ValueError`` before any run starts if a method is unknown or cannot fly the sweep's
    env (e.g. a trained model whose observation or action space differs, or, unless ``insist``,
    a drone count or mission outside its training range)."""
    for mission in config.missions:
        if not config.drones_of(mission) or not config.maps_of(mission):
            continue  # not flown in this sweep (per_mission)
        for n, method in itertools.product(sorted({min(config.drones_of(mission)), max(config.drones_of(mission))}),
                                           config.methods):
            policy = _policy(method, trust, insist)
            max_cycles, action_mode, env_settings = method_settings(config, policy)
            try:
                env = _sweep_env(mission, n, config.maps_of(mission)[0], max_cycles, action_mode, env_settings)
            except TypeError as exc:
                raise ValueError(f"sweep env settings {env_settings}: {exc}") from None
            env.reset(seed=0)
            try:
                policy.reset(env, seed=0)
            except ValueError as exc:
                raise ValueError(f"method {method!r} cannot fly {mission} with {n} drones in "
                                 f"{action_mode} mode: {exc}") from None
            env.close()


# ----------------------------------------------------------------------------- the output folder

_RESULTS = ("results.csv", "results.parquet", "provenance.json", "summary.md")
# What open_output refuses to write through: a symbolic link, a pipe or device (ENXIO when nobody
# reads it), a folder, another special file, a file of several names.
_REFUSED = (errno.ELOOP, errno.ENXIO, errno.EISDIR, errno.EINVAL, errno.EMLINK)
_MAX_PID_BYTES = 64  # the lock holder's pid and a newline, with room to spare


def _written_names(config: SweepConfig) -> list[str]:
    """The names a sweep of ``config`` writes in its folder (with :func:`write_report`): only their
    temporary files, left by a process killed while writing them, are ever deleted."""
    return ["runs.jsonl", *_RESULTS, *(figure_path(".", mission, view).name for mission in config.missions
                                       for view in VIEWS)]


def _prepare_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: not a folder (a file of that name exists); choose another output folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the output folder: {exc.strerror or exc}") from None


@contextlib.contextmanager
def _sweep_lock(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` (with this process's pid in it) for the block: filelock's lock, which the
    operating system drops when the process ends, however it ends, and which never follows a link.
    The file is first opened in place (refused if it is a link, a special file or a file of several
    names) and emptied only once the lock is held (the pid of a sweep that holds it stays readable)."""
    path = out / ".lock"
    try:
        handle = open_output(path, "ab", buffering=0)
    except OSError as exc:
        if exc.errno in _REFUSED:
            raise OutputError(f"{path}: cannot lock the output folder: {exc.strerror}; remove it or choose "
                              f"another output folder") from None
        raise OutputError(f"{out}: cannot write in the output folder: {exc.strerror or exc}") from None
    lock = filelock.FileLock(path, timeout=0)
    with handle:
        try:
            lock.acquire()
        except filelock.Timeout:
            holder = _lock_holder(path)
            raise SweepBusyError(f"{out} is in use by another sweep ({f'pid {holder}' if holder else 'pid unknown'}); "
                                 f"wait for it to end or choose another output folder") from None
        except OSError as exc:
            raise OutputError(f"{path}: cannot lock the output folder: {exc.strerror or exc}") from None
        try:
            try:
                os.ftruncate(handle.fileno(), 0)
                handle.write(f"{os.getpid()}\n".encode())
            except OSError as exc:
                raise OutputError(f"{path}: cannot write the sweep's pid: {exc.strerror or exc}") from None
            yield
        finally:
            lock.release()


def _lock_holder(path: Path) -> str | None:
    """The pid in a held ``.lock``, or None if it holds no pid (or is no regular file of a pid)."""
    try:
        text = read_bounded(path, _MAX_PID_BYTES).decode("ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return text if text.isdigit() else None


class _RunStore:
    """``runs.jsonl``: the finished runs, one JSON object per line, appended and synced one by one.

    It is opened in place (refused if it is a link, a special file or a file of several names) and
    read within :attr:`SweepLimits.max_runs_bytes`. Opening it drops what an interruption can leave
    behind (a cut last line, a garbled line, a key written twice by an older version) and any row
    that is no result (:func:`_row_problem`) by rewriting the file whole, so every append starts on
    a new line; the runs of dropped lines run again. Rows keyed under an older key format are kept
    (and noted): they are no results of the current key, so their runs are flown again.
    """

    def __init__(self, path: Path, note: Callable[[str], None]) -> None:
        self.path = path
        self._file = open_output(path, "ab", buffering=0)
        try:
            self.rows, dropped, clean_end = _read_runs(path)
            if dropped or not clean_end:
                for line, why in dropped:
                    note(f"{path}:{line}: {why}, dropped (that run runs again)")
                with atomic_output(path) as tmp:
                    tmp.write_text("".join(json.dumps(row) + "\n" for row in self.rows.values()), encoding="utf-8")
                self._file.close()
                self._file = open_output(path, "ab", buffering=0)  # the file that replaced the one opened
        except BaseException:
            self._file.close()
            raise
        older = sum(not _CURRENT_KEY.fullmatch(key) for key in self.rows)
        if older:
            note(f"{path}: {older} run(s) keyed under an older key format (which does not hold every env setting "
                 f"and the mission's and the policy's content) are kept but not reported; a sweep flies them again")

    def append(self, row: dict) -> None:
        """Write ``row`` and sync it; on an I/O error the file is cut back to its last whole line."""
        data = memoryview((json.dumps(row) + "\n").encode("utf-8"))
        end = self._file.seek(0, os.SEEK_END)
        try:
            while data:
                data = data[self._file.write(data):]
            os.fsync(self._file.fileno())
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(self._file.fileno(), end)
            raise
        self.rows[row["key"]] = row

    def rows_of(self, runs: list[Run]) -> list[dict]:
        """The rows of those of ``runs`` that are finished."""
        return [self.rows[r.key] for r in runs if r.key in self.rows]

    def close(self) -> None:
        self._file.close()


# What the tables and figures read from every row, by type (a bool is no number here).
_ROW_FIELDS = {"key": str, "method": str, "mission": str, "n_drones": int, "map": int, "seed": int,
               "action_mode": str, "completed": bool}
_ROW_NUMBERS = ("energy_j", "risk_ratio", "risk_events_total", "risk_events_cross", "risk_events_parallel",
                "risk_events_destination_occupied", "risk_events_multi", "contacts", "mismatch_rss", "mismatch_pct",
                "distance_m")


# No quantity of a mission's report comes near this; a larger number in runs.jsonl was not written
# by a flight, and sums of 100,000 of them stay far from overflowing.
_MAX_NUMBER = 1e18


def _finite(value) -> bool:
    """Whether ``value`` is a number a flight could have reported: finite, of at most ``_MAX_NUMBER``."""
    try:
        return math.isfinite(value) and abs(value) <= _MAX_NUMBER
    except OverflowError:  # an integer beyond any float
        return False


def _row_problem(row: dict) -> str | None:
    """Why a JSON object of ``runs.jsonl`` is not a result row, or None if it is one: a field missing
    or of another type, a number that is not finite (NaN, infinity; a quantity undefined for a run,
    such as the least separation of one drone, is null), or a key that does not name the row's
    method, mission, drones, map and seed."""
    for name, kind in _ROW_FIELDS.items():
        value = row.get(name)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return f"a row whose {name!r} is missing or not of type {kind.__name__}"
    optional = ("team_return",) if "team_return" in row else ()  # older rows lack it
    for name in _ROW_NUMBERS + optional:
        value = row.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"a row whose {name!r} is missing or not a number"
    for name, value in row.items():
        if is_json_number(value) and not _finite(value):
            return f"a row whose {name!r} is {shown(value)}, not a finite number of at most {_MAX_NUMBER:g}"
    named = [row["method"], row["mission"], str(row["n_drones"]), str(row["map"]), str(row["seed"])]
    if row["key"].split("|")[:5] != named:
        return "a row whose key does not name its method, mission, drones, map and seed"
    return None


def _read_runs(path: Path) -> tuple[dict[str, dict], list[tuple[int, str]], bool]:
    """The rows of a ``runs.jsonl`` by key (the first of each key), the lines dropped (number and
    why), and whether the file ends with a newline (or is empty). ``OSError`` if it is no regular
    file or larger than :attr:`SweepLimits.max_runs_bytes`."""
    rows: dict[str, dict] = {}
    dropped: list[tuple[int, str]] = []
    try:
        data = read_bounded(path, LIMITS.max_runs_bytes)
    except FileNotFoundError:
        return rows, dropped, True
    for number, line in enumerate(data.split(b"\n"), 1):
        if not line.strip():
            continue
        try:
            row = parse_json(line)
        except (ValueError, RecursionError):  # cut off, not UTF-8, a key named twice, absurdly nested
            row = None
        if not isinstance(row, dict) or not isinstance(row.get("key"), str) or row["key"] in rows:
            dropped.append((number, "a cut, garbled or repeated line"))
        elif problem := _row_problem(row):
            dropped.append((number, problem))
        else:
            rows[row["key"]] = row
    return rows, dropped, data.endswith(b"\n") or not data


def load_results(out_dir: str | os.PathLike) -> list[dict]:
    """The results in a sweep folder's ``runs.jsonl``: its rows keyed under the current key format
    (older rows stay in the file, not reported). Raises :class:`OutputError` if the file cannot be
    read (not a regular file, larger than :attr:`SweepLimits.max_runs_bytes`)."""
    path = Path(out_dir) / "runs.jsonl"
    try:
        rows = _read_runs(path)[0]
    except OSError as exc:
        raise OutputError(f"{path}: cannot read the finished runs: {exc.strerror or exc}") from None
    return [row for key, row in rows.items() if _CURRENT_KEY.fullmatch(key)]


def _kept(store: _RunStore) -> str:
    return (f"the {len(store.rows)} finished run(s) are kept in {store.path}, and a rerun of the same sweep "
            f"resumes from them")


LARGE_SWEEP_RUNS = 200
"""A sweep of at least this many runs to fly states their number and its expected time first."""
# The paper preset (640 testbed runs of 1 to 4 drones, 4.8 CPU-minutes): about 0.18 CPU-seconds per
# drone and run, in proportion to the map's cells. Measured per drone and run: 0.02 to 0.04 s for
# weights-only models and 0.27 to 0.31 s for EPOS-PF on the testbed, 0.51 s for EPOS-PF on
# mset-random3x3 with 16 drones; so the estimate is rough, and the progress line corrects it.
_SECONDS_PER_DRONE_RUN = 0.18
_TESTBED_CELLS = 6


def expected_seconds(runs: Iterable[Run]) -> float:
    """A rough estimate of the CPU-seconds ``runs`` take (see :data:`LARGE_SWEEP_RUNS`)."""
    from .missions import resolve_mission

    cells: dict[str, int] = {}
    total = 0.0
    for run in runs:
        if run.mission not in cells:
            try:
                cells[run.mission] = len(resolve_mission(run.mission).requirements)
            except (OSError, ValueError):  # its runs will say what is wrong
                cells[run.mission] = _TESTBED_CELLS
        total += _SECONDS_PER_DRONE_RUN * run.n_drones * cells[run.mission] / _TESTBED_CELLS
    return total


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} minutes" if seconds < 5400 else \
        f"{seconds / 3600:.1f} hours"


def sweep(config: SweepConfig, out_dir: str | os.PathLike, *, workers: int | None = None, use_ray: bool = False,
          ray_address: str | None = None, progress: bool = True, limit: int | None = None, trust: bool = False,
          report: bool = False, insist: bool = False) -> list[dict]:
    """Run every run of ``config`` not yet in ``out_dir/runs.jsonl``; write the results.

    Args:
        workers: local processes (default: the machine's cores); 1 runs in this process.
        use_ray: run as Ray tasks, on ``ray_address`` (a cluster) or a local Ray.
        progress: show a progress bar and notes on stderr.
        limit: stop after this many new runs (the rest are left for a rerun).
        trust: allow methods whose loading runs code (see :func:`mset_env.policies.policy.make_policy`).
        insist: let trained models fly outside their training range, with a warning.
        report: also write ``summary.md`` and the figure of each mission (:func:`write_report`).

    Returns the rows of ``config``'s runs. Raises :class:`SweepBusyError` if another sweep holds
    the folder, :class:`OutputError` if the folder cannot be used or written (every finished run is
    kept in ``runs.jsonl``), :class:`RunError` if a run cannot be planned (see :func:`plan_runs`) or fails
    (the others finished are kept).
    """
    if not os.fspath(out_dir):  # Path("") would be the working directory
        raise OutputError("the output folder is an empty path; name the sweep's folder")
    out = Path(out_dir)
    _prepare_folder(out)
    note = (lambda text: print(f"note: {text}", file=sys.stderr)) if progress else (lambda text: None)
    with _sweep_lock(out):
        remove_temporaries(out, _written_names(config))  # left by a sweep killed while writing
        for name in _written_names(config)[1:]:  # written whole at the end: refuse a special file now, not then
            try:
                check_replaceable(out / name)
            except OSError as exc:
                raise OutputError(f"{exc.filename}: cannot write the results there: {exc.strerror}; remove it or "
                                  f"choose another output folder") from None
        try:
            store = _RunStore(out / "runs.jsonl", note)
        except OSError as exc:
            raise OutputError(f"{out / 'runs.jsonl'}: cannot open the finished runs: {exc.strerror or exc}; "
                              f"the file is unchanged") from None
        with contextlib.closing(store):
            runs, flown = _plan(config, trust, insist)
            missing = [r for r in runs if r.key not in store.rows]
            todo = missing if limit is None else missing[:limit]
            pool = workers or os.cpu_count() or 1
            if len(todo) >= LARGE_SWEEP_RUNS:
                note(f"{len(todo):,} runs to fly ({len(runs) - len(missing):,} of {len(runs):,} already done): "
                     f"about {_duration(expected_seconds(todo) / (1 if use_ray else pool))} on "
                     f"{'Ray' if use_ray else f'{pool} worker' + ('s' if pool > 1 else '')} (a rough estimate; "
                     f"the progress shows the rate as it goes)")
            bar = Progress(len(runs), len(runs) - len(missing), desc="sweep", unit="runs") if progress else None

            def keep(row: dict) -> None:
                try:
                    store.append(row)
                except OSError as exc:
                    raise OutputError(f"{store.path}: cannot append the run {row['key']}: {exc.strerror or exc}; "
                                      + _kept(store)) from None
                if bar:
                    bar.update()

            try:
                _execute(todo, keep, pool, use_ray, ray_address)
            except BaseException:  # the finished runs are written even when a run or a write fails
                if bar:
                    bar.close()
                with contextlib.suppress(OSError):  # if this fails too, results.csv keeps its last version
                    _write_results(out, store.rows_of(runs), config, flown)
                raise
            if bar:
                bar.close()
            rows = store.rows_of(runs)
            try:
                _write_results(out, rows, config, flown)
                if report:
                    write_report(rows, out)
            except OSError as exc:
                raise OutputError(f"{out}: cannot write the results: {exc.strerror or exc}"
                                  + (f" ({exc.filename})" if exc.filename else "") + "; " + _kept(store)
                                  + " without flying them again") from None
    return rows


def _groups(todo: list[Run]) -> list[list[Run]]:
    """The runs of one mission, drone count, map and seed, together (in sweep order): one task
    flies them one after another, so the planned methods' plans of that map are generated once
    (by the first of them, in the task's process) and served to the others from the plan cache."""
    groups: dict[tuple, list[Run]] = {}
    for run in todo:
        groups.setdefault((run.mission, run.n_drones, run.map, run.seed), []).append(run)
    return [groups[k] for k in sorted(groups)]


def _run_group(runs: list[Run]) -> tuple[list[dict], RunError | None]:
    """Fly ``runs`` in turn: the rows of those that finished, and the error that stopped the rest
    (None if all finished), so that a failing run loses none of the group's finished rows."""
    rows = []
    for run in runs:
        try:
            rows.append(_run_named(run))
        except RunError as exc:
            return rows, exc
    return rows, None


def _keep_group(result: tuple[list[dict], RunError | None], keep: Callable[[dict], None]) -> None:
    rows, error = result
    for row in rows:
        keep(row)
    if error is not None:
        raise error


def _execute(todo: list[Run], keep: Callable[[dict], None], workers: int, use_ray: bool,
             ray_address: str | None) -> None:
    groups = _groups(todo)
    if use_ray:
        _run_ray(groups, keep, ray_address)
    elif workers <= 1 or len(groups) <= 1:
        for group in groups:
            _keep_group(_run_group(group), keep)
    else:
        _run_processes(groups, keep, workers)


def _end_with_parent() -> None:
    """Worker initialiser: end this worker when the sweep's process ends, however it ends (a killed
    parent cannot shut its pool down). The parent's sentinel is ready once the parent is gone: a
    pipe end the operating system closes on POSIX, the parent's process handle on Windows."""
    import multiprocessing
    import multiprocessing.connection

    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="mset-bench-parent-watch", daemon=True).start()


def _run_processes(groups: list[list[Run]], keep: Callable[[dict], None], workers: int) -> None:
    import concurrent.futures as cf
    import multiprocessing

    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(groups)),
                                  mp_context=multiprocessing.get_context("spawn"), initializer=_end_with_parent)
    try:
        futures = [pool.submit(_run_group, group) for group in groups]
        for future in cf.as_completed(futures):
            _keep_group(future.result(), keep)
    finally:  # on an error, the runs not started are dropped, not flown for nothing
        pool.shutdown(wait=True, cancel_futures=True)


def _run_ray(groups: list[list[Run]], keep: Callable[[dict], None], address: str | None) -> None:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--ray needs Ray: pip install 'mset-env[ray]'") from exc
    started = False
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        started = True
    try:
        task = ray.remote(_run_group)
        pending = [task.remote(group) for group in groups]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                _keep_group(ray.get(ref), keep)
    finally:
        if started:
            ray.shutdown()


def _write_results(out: Path, rows: list[dict], config: SweepConfig, flown: dict) -> None:
    rows = sorted(rows, key=lambda r: (r["mission"], r["method"], r["n_drones"], r["map"], r["seed"]))
    columns: list[str] = []
    for row in rows:
        for k in row:
            if k not in columns:
                columns.append(k)
    with atomic_output(out / "results.csv") as tmp, tmp.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        pass
    else:
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
        with atomic_output(out / "results.parquet") as tmp:
            pq.write_table(table, tmp)
    with atomic_output(out / "provenance.json") as tmp:
        tmp.write_text(json.dumps(_provenance(config, len(rows), flown), indent=2), encoding="utf-8")


def _provenance(config: SweepConfig, n_rows: int, flown: dict) -> dict:
    """What the sweep was (``config`` as given) and what each method flew with (``flown``: its
    policy's identity and, per mission, every env setting its runs were made with, resolved)."""
    import gymnasium
    import pettingzoo
    import pymunk

    import mset_env

    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(mset_env.__file__).parent, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        rev = None
    return {
        "package": "mset-env", "version": mset_env.__version__, "git_revision": rev,
        "config": dataclasses.asdict(config), "runs": n_rows,
        "episode_seed": "seed * 100003 + map",
        "run_key": f"method|mission|n_drones|map|seed|{KEY_FORMAT}:<SHA-256 of the resolved env settings, the "
                   f"mission's content and the policy>",
        "flown_with": flown,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor(), "cpus": os.cpu_count()},
        "libraries": {"numpy": np.__version__, "pymunk": pymunk.version, "gymnasium": gymnasium.__version__,
                      "pettingzoo": pettingzoo.__version__},
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# ----------------------------------------------------------------------------- tables and figures

_SUMMARY = [("energy_j", "energy (J)", "{:.0f}"), ("risk_ratio", "risk ratio", "{:.4f}"),
            ("risk_events_total", "risk events", "{:.1f}"), ("contacts", "contacts", "{:.1f}"),
            ("mismatch_rss", "mismatch RSS", "{:.4f}"), ("mismatch_pct", "mismatch %", "{:.1f}"),
            ("distance_m", "distance (m)", "{:.2f}"), ("team_return", "team return", "{:.2f}"),
            ("completed", "completed", "{:.0%}")]


def summary_rows(rows: Iterable[dict]) -> list[list[str]]:
    """Medians per (mission, method, N) (completion as a share)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["mission"], r["method"], int(r["n_drones"])), []).append(r)
    table = []
    for (mission, method, n), rs in sorted(groups.items(), key=lambda g: (g[0][0], g[0][2], METHODS.index(g[0][1]) if g[0][1] in METHODS else 99, g[0][1])):
        line = [mission, method, str(n), str(len(rs))]
        for key, _, fmt in _SUMMARY:
            values = np.array([float(r.get(key, np.nan)) for r in rs])  # older runs lack team_return
            line.append(fmt.format(values.mean() if key == "completed" else np.nanmedian(values))
                        if not np.isnan(values).all() else "-")
        table.append(line)
    return table


def _header() -> list[str]:
    return ["mission", "method", "N", "runs"] + [label for _, label, _ in _SUMMARY]


def summary_text(rows) -> str:
    table = [_header()] + summary_rows(rows)
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return "\n".join("  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     for row in table)


def summary_markdown(rows) -> str:
    header = _header()
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in summary_rows(rows)]
    return "\n".join(lines)


_PLANNED = [("planned_mismatch_pct", "mismatch %", "{:.1f}"), ("planned_risk", "risk", "{:.3f}"),
            ("planned_collisions", "collisions", "{:.2f}"), ("planned_cross", "cross", "{:.2f}"),
            ("planned_parallel", "parallel", "{:.2f}"), ("planned_destination_occupied", "dest. occupied", "{:.2f}"),
            ("planned_distance_m", "distance (m)", "{:.2f}"), ("planned_hover_s", "hover (s)", "{:.1f}")]


def planned_markdown(rows) -> str:
    """The planned view (M-SET's scores of the plans, :meth:`Policy.planned_view`): means per
    (mission, method, N) over the runs of methods that plan; "" when no run has it."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r.get("planned_mismatch_pct") is not None:
            groups.setdefault((r["mission"], r["method"], int(r["n_drones"])), []).append(r)
    if not groups:
        return ""
    header = ["mission", "method", "N", "runs"] + [label for _, label, _ in _PLANNED]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    order = lambda g: (g[0][0], g[0][2], METHODS.index(g[0][1]) if g[0][1] in METHODS else 99, g[0][1])  # noqa: E731
    for (mission, method, n), rs in sorted(groups.items(), key=order):
        cells = [fmt.format(np.mean([float(r[key]) for r in rs])) for key, _, fmt in _PLANNED]
        lines.append("| " + " | ".join([mission, method, str(n), str(len(rs)), *cells]) + " |")
    return "\n".join(lines)


# The figure's panels per view: three curves versus N, then the collision types at the largest N.
_VIEWS = {
    "flown": {"curves": [("energy_j", "total energy (J)"), ("risk_ratio", "risk of collisions"),
                         ("mismatch_rss", "sensing mismatch (RSS)")],
              "kinds": [("risk_events_cross", "cross"), ("risk_events_parallel", "parallel"),
                        ("risk_events_destination_occupied", "dest. occupied"), ("risk_events_multi", "multi")],
              "bars": "risk events per mission", "title": "mset-env benchmark"},
    "planned": {"curves": [("planned_distance_m", "planned flight distance (m)"),
                           ("planned_risk", "risk of collision (M-SET, planned)"),
                           ("planned_mismatch_pct", "sensing mismatch % (M-SET, planned)")],
                "kinds": [("planned_cross", "cross"), ("planned_parallel", "parallel"),
                          ("planned_destination_occupied", "dest. occupied")],
                "bars": "collisions per mission (planned)", "title": "mset-env benchmark, planned view (M-SET's scores)"},
}
VIEWS = tuple(_VIEWS)


def plot_figure(rows: Iterable[dict], path: str | os.PathLike, mission: str | None = None,
                view: str = "flown") -> Path:
    """The paper's four panels versus N, medians with the interquartile range. ``view="flown"``:
    total energy, risk of collisions, collision types (for the largest N), sensing mismatch, from
    the flown report; ``view="planned"``: M-SET's scores of the plans (flight distance, risk of
    collision, collision types, sensing mismatch %), for the runs of methods that plan."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if view not in _VIEWS:
        raise ValueError(f"view must be one of {', '.join(_VIEWS)}, got {view!r}")
    spec = _VIEWS[view]
    rows = [r for r in rows if (mission is None or r["mission"] == mission)
            and (view == "flown" or r.get(spec["curves"][-1][0]) is not None)]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)] + sorted(
        {r["method"] for r in rows} - set(METHODS))
    ns = sorted({int(r["n_drones"]) for r in rows})
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    panels = [(ax, key, label) for ax, (key, label) in zip((axes[0, 0], axes[0, 1], axes[1, 1]), spec["curves"])]
    markers = "osD^vPX*<>"
    # Methods that coincide (equal medians) stay visible: each has its marker and a small offset in N.
    spread = 0.25 * (min(np.diff(ns)) if len(ns) > 1 else 1.0)
    offsets = {m: spread * (k - (len(methods) - 1) / 2) / max(len(methods) - 1, 1) for k, m in enumerate(methods)}
    for ax, key, label in panels:
        for k, method in enumerate(methods):
            med, lo, hi = [], [], []
            for n in ns:
                v = np.array([float(r[key]) for r in rows if r["method"] == method and int(r["n_drones"]) == n])
                med.append(np.median(v) if len(v) else np.nan)
                lo.append(np.percentile(v, 25) if len(v) else np.nan)
                hi.append(np.percentile(v, 75) if len(v) else np.nan)
            x = np.asarray(ns, dtype=np.float64) + offsets[method]
            ax.plot(x, med, marker=markers[k % len(markers)], label=method)
            ax.fill_between(x, lo, hi, alpha=0.2)
        ax.set_xlabel("number of drones")
        ax.set_ylabel(label)
        ax.set_xticks(ns)
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    ax = axes[1, 0]
    kinds = spec["kinds"]
    n_top = ns[-1] if ns else 0
    width = 0.8 / max(len(methods), 1)
    for k, method in enumerate(methods):
        rs = [r for r in rows if r["method"] == method and int(r["n_drones"]) == n_top]
        means = [np.mean([float(r[key]) for r in rs]) if rs else 0 for key, _ in kinds]
        ax.bar(np.arange(len(kinds)) + k * width, means, width, label=method)
    ax.set_xticks(np.arange(len(kinds)) + width * (len(methods) - 1) / 2)
    ax.set_xticklabels([label for _, label in kinds])
    ax.set_ylabel(f"{spec['bars']} (N = {n_top})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{spec['title']}{' - ' + mission if mission else ''}: medians, shaded 25-75 %")
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return path


def figure_path(out_dir: str | os.PathLike, mission: str, view: str = "flown") -> Path:
    """Where :func:`write_report` puts the figure of ``mission`` in ``view`` (a mission file's path
    becomes a plain file name; the planned view's name ends in ``-planned``)."""
    suffix = "" if view == "flown" else f"-{view}"
    return Path(out_dir) / f"figure-{re.sub(r'[^A-Za-z0-9_.-]+', '_', mission)}{suffix}.png"


# ------------------------------------------------------------- several training seeds of one recipe

_SEED_MODEL = re.compile(r"^(?P<group>.+)[/\\]seed-(?P<seed>\d+)[/\\]model(\.npz)?$")
_INTERVALS = [("mismatch_pct", "mismatch %", "{:.1f}"), ("risk_ratio", "risk ratio", "{:.4f}"),
              ("risk_events_total", "missions with risk events", "{:.0%}"), ("contacts", "contacts", "{:.2f}"),
              ("completed", "completed", "{:.0%}")]
BOOTSTRAP_RESAMPLES = 2000


def seed_models(method: str) -> list[str]:
    """The models of a folder of training seeds (``<folder>/seed-<s>/model.npz``, what
    ``mset train sb3 --seeds`` writes), by seed; ``[method]`` for anything else."""
    folder = Path(method)
    if not folder.is_dir():
        return [method]
    found = sorted((int(p.parent.name[5:]), str(p)) for p in folder.glob("seed-*/model.npz")
                   if p.parent.name[5:].isdigit() and p.with_suffix(".json").is_file())
    return [path for _, path in found] or [method]


def seed_group(method: str) -> tuple[str, int] | None:
    """``(folder, seed)`` of a method that is one seed's model of such a folder, else None."""
    match = _SEED_MODEL.match(method)
    return (match.group("group"), int(match.group("seed"))) if match else None


def _value(row: dict, key: str) -> float:
    if key == "risk_events_total":
        return float(row[key] > 0)
    return float(row[key])


def seed_interval(values_by_seed: list[np.ndarray], resamples: int = BOOTSTRAP_RESAMPLES,
                  seed: int = 0) -> tuple[float, float, float]:
    """The mean over every (training seed, map) run and its 95 % interval by a two-level bootstrap
    (seeds drawn with replacement, then maps within each drawn seed; percentiles 2.5 and 97.5),
    seeded, so the same runs give the same interval."""
    rng = np.random.default_rng(seed)
    mean = float(np.mean(np.concatenate(values_by_seed)))
    means = np.empty(resamples)
    for r in range(resamples):
        drawn = rng.integers(0, len(values_by_seed), len(values_by_seed))
        means[r] = np.mean(np.concatenate([v[rng.integers(0, len(v), len(v))] for v in
                                           (values_by_seed[d] for d in drawn)]))
    low, high = np.percentile(means, [2.5, 97.5])
    return mean, float(low), float(high)


def interval_rows(rows: Iterable[dict]) -> list[list[str]]:
    """Per (mission, folder of seeds, N): seeds, runs and, for the mismatch, the risk ratio, the
    share of missions with a risk event, contacts and completion, the mean with its 95 % interval
    across training seeds and maps (:func:`seed_interval`). Only methods that are seed models."""
    groups: dict[tuple, dict[int, list[dict]]] = {}
    for r in rows:
        found = seed_group(r["method"])
        if found:
            groups.setdefault((r["mission"], found[0], int(r["n_drones"])), {}).setdefault(found[1], []).append(r)
    table = []
    for (mission, folder, n), by_seed in sorted(groups.items()):
        seeds = sorted(by_seed)
        line = [mission, folder, str(n), str(len(seeds)), str(sum(len(v) for v in by_seed.values()))]
        for key, _, fmt in _INTERVALS:
            mean, low, high = seed_interval([np.array([_value(r, key) for r in by_seed[s]]) for s in seeds])
            line.append(f"{fmt.format(mean)} [{fmt.format(low)}, {fmt.format(high)}]")
        table.append(line)
    return table


def interval_markdown(rows) -> str:
    """:func:`interval_rows` as a markdown table ("" when no method is a seed model)."""
    table = interval_rows(rows)
    if not table:
        return ""
    header = ["mission", "models", "N", "seeds", "runs"] + [label for _, label, _ in _INTERVALS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in table])


def write_report(rows: list[dict], out_dir: str | os.PathLike) -> list[Path]:
    """Write ``summary.md`` (the medians table and, for folders of training seeds, the means with
    their 95 % intervals) and the figure of each mission into ``out_dir``, each atomically;
    return the figures' paths."""
    out = Path(out_dir)
    seeds = interval_markdown(rows)
    text = summary_markdown(rows) + "\n"
    planned = planned_markdown(rows)
    if planned:
        text += "\nPlanned view (M-SET's scores of the plans, means):\n\n" + planned + "\n"
    if seeds:
        text += "\nMeans with 95 % intervals across training seeds and maps:\n\n" + seeds + "\n"
    with atomic_output(out / "summary.md") as tmp:
        tmp.write_text(text, encoding="utf-8")
    missions = sorted({r["mission"] for r in rows})
    figures = [plot_figure(rows, figure_path(out, mission), mission=mission) for mission in missions]
    figures += [plot_figure(rows, figure_path(out, mission, "planned"), mission=mission, view="planned")
                for mission in missions
                if any(r["mission"] == mission and r.get("planned_mismatch_pct") is not None for r in rows)]
    return figures
