"""Every env setting, declared once: its name, default, check, allowed values and meaning.

:data:`ENV_SETTINGS` (the settings of an environment: mission, drones, actions, rewards, task) and
:data:`WORLD_SETTINGS` (the fields of :class:`~mset_env.sim.world.WorldConfig`: physics, metrics,
wind) are the one place a setting is written. From them come the constructors' checks
(:func:`~mset_env.sim.core.make_settings`, ``WorldConfig``), their signatures and argument tables,
``--env KEY=VALUE`` names, the benchmark's per-run arguments (``per_run``), the settings a trained
model flies in (``flight``) and the table of docs/environment.md (:func:`markdown_table`). Adding a setting is
one :class:`Setting` here, plus the code that uses it.

The checks are a few shared validators (:func:`count`, :func:`real`, :func:`choice`, ...): a
number is a Python or NumPy integer or float, never a bool or a string; a ``ValueError`` names
the setting, what it may be and the value given.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable

from .checks import check_count, check_real, is_real, show
from .energy import CRAZYFLIE_2_1, DronePreset

__all__ = ["ACTION_MODES", "REWARD_MODES", "TASKS", "WAYPOINT_CONTROLS", "OBSERVATIONS", "Setting", "ENV_SETTINGS", "WORLD_SETTINGS",
           "SETTINGS", "count", "real", "choice", "flag", "optional", "check_all", "per_run_names", "flight_names", "recorded_settings",
           "signature", "arguments_line", "markdown_table"]

Check = Callable[[str, Any], Any]

ACTION_MODES = ("velocity", "waypoint")
REWARD_MODES = ("team", "individual")
TASKS = ("sensing", "mission")
WAYPOINT_CONTROLS = ("direct", "safe")
OBSERVATIONS = ("cells", "local")

MAX_DRONES = 100_000  # drones of one world
MAX_NEIGHBORS = 64  # neighbours in an observation
MAX_CELLS_OBSERVED = 256  # nearest cells in a size-free observation
MAX_ACTION_REPEAT = 100_000
MAX_CYCLES = 10**9  # decisions of an episode
MAX_SUBSTEPS = 1000  # physics substeps per control step (cost grows with them)
MAX_SUBSTEP_S = 0.1  # longest physics substep
SUBSTEP_RADII = 0.5  # longest move of a drone in one physics substep, in drone radii
MAX_SPEED_MPS = 10.0  # top speed of a drone (the preset's or ``max_speed_mps``)
MAX_WIND_MPS = 20.0  # magnitude of the mean wind
MAX_GUST_STD_MPS = 5.0
MAX_DISTANCE_M = 100.0  # the radii and distances of the metrics and of landing


@dataclass(frozen=True)
class Setting:
    """One setting.

    Args:
        name: its keyword.
        default: its default (None: derived, see ``doc``).
        check: ``check(name, value)`` returns the value to keep or raises ``ValueError``.
        allowed: what it may be, as the argument tables say it.
        doc: one line of meaning.
        per_run: the benchmark sets it for each run (it is not an ``--env`` value of a sweep).
        flight: a trained model flies in it: ``"field"``, a training config's own field, or
            ``"keyword"``, one of its env keywords (``env_kwargs``); "" for neither.
        shown_default: the default as the tables show it, when not the value itself.
    """

    name: str
    default: Any
    check: Check
    allowed: str
    doc: str
    per_run: bool = False
    flight: str = ""
    shown_default: str = ""


# ---------------------------------------------------------------- the shared validators

def _bounded(check: Check, low, high, low_open: bool, integer: bool) -> Check:
    """``check`` with its range as attributes (``low``, ``high``, ``low_open``, ``integer``), which
    the tests probe at its edges."""
    check.low, check.high, check.low_open, check.integer = low, high, low_open, integer
    return check


def count(low: int, high: int | None = None) -> Check:
    """An integer (not a bool) in ``low..high``."""
    return _bounded(lambda name, value: check_count(name, value, low, high), low, high, False, True)


def real(low: float, high: float, unit: str = "", low_open: bool = False, kind: str | None = None) -> Check:
    """A real number in ``[low, high]`` (``(low, high]`` with ``low_open``), as a float."""
    return _bounded(lambda name, value: check_real(name, value, low, high, unit, low_open, kind), low, high,
                    low_open, False)


def choice(*values: str) -> Check:
    """One of ``values``."""
    def check(name: str, value):
        if isinstance(value, str) and value in values:
            return value
        raise ValueError(f"{name} must be one of {values}, got {show(value)}")
    return check


def flag(name: str, value) -> bool:
    """True or False (a NumPy bool too)."""
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {show(value)}")


def optional(check: Check) -> Check:
    """None, or what ``check`` accepts."""
    wrapped = lambda name, value: None if value is None else check(name, value)  # noqa: E731
    if hasattr(check, "low"):
        _bounded(wrapped, check.low, check.high, check.low_open, check.integer)
    return wrapped


def fraction_below_one(name: str, value) -> float:
    if is_real(value) and 0.0 <= value < 1.0:
        return float(value)
    raise ValueError(f"{name} must be in [0, 1), got {show(value)}")


def wind(limit: float) -> Check:
    """Two finite numbers (x, y) of magnitude at most ``limit``, as a tuple of floats."""
    def check(name: str, value):
        try:
            pair = tuple(value)
        except TypeError:
            pair = ()
        if not (len(pair) == 2 and all(is_real(v) and -limit <= v <= limit for v in pair)
                and math.hypot(*map(float, pair)) <= limit):  # comparisons first: NaN fails them
            raise ValueError(f"{name} must be two finite numbers (x, y) in m/s of magnitude at most "
                             f"{show(limit)}, got {show(value)}")
        return tuple(float(v) for v in pair)
    return check


def instance_of(kind: type) -> Check:
    def check(name: str, value):
        if isinstance(value, kind):
            return value
        raise ValueError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    return check


def as_given(name: str, value):
    """Checked where it is used (a mission is resolved, reward weights are merged, seed pools are
    read by their own functions in :mod:`mset_env.sim.core`)."""
    return value


# ---------------------------------------------------------------- the settings

def _env_settings() -> tuple[Setting, ...]:
    return (
        Setting("mission", "testbed", as_given, "a built-in name, an M-SET CSV path or a `Mission`",
                "the map: arena, cells and their requirements, bases", per_run=True),
        Setting("n_drones", 4, count(1, MAX_DRONES), "integer 1..100000", "drones of the swarm", per_run=True),
        Setting("action_mode", "velocity", choice(*ACTION_MODES), "`velocity` or `waypoint`",
                "continuous velocity commands or discrete waypoints", per_run=True, flight="field"),
        Setting("max_cycles", None, optional(count(1, MAX_CYCLES)), "integer 1..10^9",
                "decisions per episode (default: the time limit / (`dt_s` x `action_repeat`))",
                per_run=True, flight="field", shown_default="the time limit's"),
        Setting("mission_seed", None, optional(count(0)), "integer >= 0", "seeds generated requirements",
                per_run=True),
        Setting("preset", CRAZYFLIE_2_1, instance_of(DronePreset), "a `DronePreset`", "the drone type",
                shown_default="`CRAZYFLIE_2_1`"),
        Setting("max_speed_mps", None, optional(real(0.0, MAX_SPEED_MPS, "m/s", low_open=True,
                                                     kind="a positive finite number")),
                "(0, 10] m/s", "overrides the preset's top speed", shown_default="the preset's"),
        Setting("n_neighbors", 4, count(0, MAX_NEIGHBORS), "integer 0..64", "nearby drones each drone observes",
                flight="keyword"),
        Setting("observation", "cells", choice(*OBSERVATIONS), "`cells` or `local`",
                "every cell of the mission, or the `n_cells_observed` nearest (size-free: any mission, any N)",
                flight="keyword"),
        Setting("n_cells_observed", 9, count(1, MAX_CELLS_OBSERVED), "integer 1..256",
                "nearest cells a drone observes with `observation=\"local\"`", flight="keyword"),
        Setting("sensed_cap", 2.0, real(1.0, 1000.0), "[1, 1000]",
                "sensed-so-far / requirement saturates here, in observations and the state", flight="keyword"),
        Setting("reward_mode", "team", choice(*REWARD_MODES), "`team` or `individual`",
                "one shared reward, or each drone's share of it"),
        Setting("reward_weights", None, as_given, "names of `DEFAULT_REWARD_WEIGHTS` to numbers in [-10^6, 10^6]",
                "overrides of the reward weights"),
        Setting("action_repeat", 1, count(1, MAX_ACTION_REPEAT), "integer 1..100000",
                "world steps one decision is held for", flight="field"),
        Setting("resample_mission", False, flag, "True or False",
                "a new requirement map of a built-in mission at every reset"),
        Setting("task", "sensing", choice(*TASKS), "`sensing` or `mission`",
                "sense for the time limit, or fly the whole mission until every drone has landed", flight="keyword"),
        Setting("waypoint_control", "direct", choice(*WAYPOINT_CONTROLS), "`direct` or `safe`",
                "fly to the cell's centre, or to the drone's own point of it giving way", flight="keyword"),
        Setting("mission_seeds", None, as_given, "a range or a list of distinct integers >= 0",
                "the pool `resample_mission` draws each episode's map from"),
    )


def _world_settings() -> tuple[Setting, ...]:
    def metres(low_open: bool) -> Check:
        return real(0.0, MAX_DISTANCE_M, "m", low_open)

    return (
        Setting("dt_s", 0.1, real(1e-3, 1.0, "s"), "[0.001, 1] s", "control period: one decision, one step"),
        Setting("substeps", 4, count(1, MAX_SUBSTEPS), "integer 1..1000, and the substep rule",
                "pymunk steps per control step"),
        Setting("risk_radius_m", 0.25, metres(True), "(0, 100] m", "D_min of the risk distance, centre to centre"),
        Setting("wall_risk_m", 0.125, metres(False), "[0, 100] m", "the same for walls and obstacles"),
        Setting("near_miss_m", 0.15, metres(False), "[0, 100] m", "pairs closer than this are near misses"),
        Setting("neighbor_radius_m", 1.0, metres(True), "(0, 100] m", "drones a drone observes"),
        Setting("hover_speed_mps", 0.02, real(0.0, MAX_SPEED_MPS, "m/s"), "[0, 10] m/s",
                "at or below it a drone hovers (senses, lands)"),
        Setting("landing_radius_m", 0.05, metres(True), "(0, 100] m", "how close to a base or pad a drone lands"),
        Setting("battery_reserve", 0.0, fraction_below_one, "[0, 1)", "fraction of the battery not usable"),
        Setting("quality", 1.0, real(0.0, 10.0), "[0, 10]", "sensing seconds per second of hover"),
        Setting("wind_mps", (0.0, 0.0), wind(MAX_WIND_MPS), "two numbers, magnitude <= 20 m/s", "mean wind"),
        Setting("gust_std_mps", 0.0, real(0.0, MAX_GUST_STD_MPS, "m/s"), "[0, 5] m/s",
                "gust standard deviation per axis"),
        Setting("gust_tau_s", 2.0, real(0.0, 3600.0, "s", True), "(0, 3600] s",
                "gust correlation time (Ornstein-Uhlenbeck)"),
        Setting("deadlock_window_s", 5.0, real(0.0, 3600.0, "s", True), "(0, 3600] s", "idle this long: deadlocked"),
        Setting("deadlock_distance_m", 0.05, metres(True), "(0, 100] m", "... within this distance of one point"),
        Setting("actuation_noise_mps", 0.002, real(0.0, 1.0, "m/s"), "[0, 1] m/s",
                "standard deviation of the command's jitter"),
        Setting("collision_slop_m", 1e-3, real(0.0, 0.1, "m", True), "(0, 0.1] m", "overlap pymunk leaves uncorrected"),
        Setting("wall_thickness_m", 0.01, metres(True), "(0, 100] m", "half the thickness of the walls"),
    )


class _Table(tuple):
    """Settings in order, also by name (``table["dt_s"]``)."""

    def __getitem__(self, key):
        if isinstance(key, str):
            for s in self:
                if s.name == key:
                    return s
            raise KeyError(key)
        return tuple.__getitem__(self, key)

    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self)


ENV_SETTINGS = _Table(_env_settings())
WORLD_SETTINGS = _Table(_world_settings())
SETTINGS = _Table(ENV_SETTINGS + WORLD_SETTINGS)


# ---------------------------------------------------------------- what is derived from them

def per_run_names() -> tuple[str, ...]:
    """The settings the benchmark sets for each run."""
    return tuple(s.name for s in ENV_SETTINGS if s.per_run)


def flight_names(kind: str) -> tuple[str, ...]:
    """The settings a trained model flies in that its training config holds as its own fields
    (``kind="field"``) or among its env keywords (``"keyword"``)."""
    return tuple(s.name for s in ENV_SETTINGS if s.flight == kind)


def recorded_settings(config) -> dict[str, Any]:
    """What a model trained with ``config`` (a training config dataclass) records of its env: its
    fields that are env settings, in the order of :data:`ENV_SETTINGS`, and its ``env_kwargs``."""
    out = {name: getattr(config, name) for name in ENV_SETTINGS.names() if hasattr(config, name)}
    out["env_kwargs"] = getattr(config, "env_kwargs", {})
    return out


def signature(before: tuple[inspect.Parameter, ...] = ()) -> inspect.Signature:
    """A constructor's signature: ``before`` (positional parameters the constructor adds, e.g.
    ``render_mode``), then every env setting as a keyword with its default, then ``**world_config``."""
    env = ENV_SETTINGS
    positional = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    for s in env[:2]:  # mission, n_drones
        positional.append(inspect.Parameter(s.name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=s.default))
    positional.append(inspect.Parameter("action_mode", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                        default=env["action_mode"].default))
    positional += list(before)
    positional.append(inspect.Parameter("max_cycles", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=None))
    taken = {p.name for p in positional}
    keywords = [inspect.Parameter(s.name, inspect.Parameter.KEYWORD_ONLY, default=s.default)
                for s in env if s.name not in taken]
    return inspect.Signature(positional + keywords
                             + [inspect.Parameter("world_config", inspect.Parameter.VAR_KEYWORD)])


def arguments_line(function: str, before: str = "") -> str:
    """``function(mission="testbed", ..., **world_config)`` as the docstrings show it (the drone
    preset by its name), wrapped to lines of at most 96 characters."""
    parts = []
    for p in signature().parameters.values():
        if p.name == "self":
            continue
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            parts.append(f"**{p.name}")
            continue
        if p.kind is inspect.Parameter.KEYWORD_ONLY and "*" not in parts:
            parts.append("*")
        if p.name == "max_cycles" and before:
            parts.append(before)
        default = "CRAZYFLIE_2_1" if p.default is CRAZYFLIE_2_1 else repr(p.default)
        parts.append(f"{p.name}={default}")
    lines, line = [], f"{function}("
    for k, part in enumerate(parts):
        piece = part + (", " if k < len(parts) - 1 else ")")
        if len(line) + len(piece.rstrip()) > 96:
            lines.append(line.rstrip())
            line = ""
        line += piece
    lines.append(line)
    return "\n".join(lines)


def _shown(setting: Setting) -> str:
    if setting.shown_default:
        return setting.shown_default
    value = setting.default
    return f"`{value}`" if isinstance(value, str) else f"`{value!r}`"


def markdown_table(table) -> str:
    """The settings of ``table`` as a Markdown table: setting, default, allowed, meaning."""
    rows = ["| Setting | Default | Allowed | Meaning |", "|---|---|---|---|"]
    for s in table:
        rows.append(f"| `{s.name}` | {_shown(s)} | {s.allowed} | {s.doc} |")
    return "\n".join(rows)


def check_all(table, values: Mapping[str, Any]) -> dict[str, Any]:
    """Every setting of ``table``: the checked value given in ``values``, or its default."""
    return {s.name: s.check(s.name, values[s.name]) if s.name in values else s.default for s in table}


if __name__ == "__main__":  # the tables of docs/environment.md: python -m mset_env.sim.settings
    print(markdown_table(ENV_SETTINGS))
    print()
    print(markdown_table(WORLD_SETTINGS))
