"""Every env setting has a bound that keeps a run finite and the drones inside the walls (SPEC 4:
constructor values are checked with a ValueError naming the argument)."""

from __future__ import annotations

import math
import re
import time
from dataclasses import replace

import numpy as np
import pytest

import mset_env
import mset_env.sim.settings
from mset_env import CRAZYFLIE_2_1, WorldConfig
from mset_env.policies.policy import make_policy
from mset_env.policies.rollout import run_episode
from mset_env.sim.world import min_substeps, top_speed_mps


@pytest.mark.parametrize("kwargs, message", [
    ({"substeps": 10**9}, r"^substeps must be at most 1000, got 1000000000$"),
    ({"substeps": 10**400}, r"^substeps must be at most 1000, got an integer of 401 digits$"),
    ({"dt_s": 3.0}, r"^dt_s must be a positive number in \[0\.001, 1\] s, got 3$"),
    ({"wind_mps": (30.0, 0.0)}, r"^wind_mps must be two finite numbers \(x, y\) in m/s of magnitude at most 20, "
                                r"got \[30, 0\]$"),
    ({"wind_mps": (1e300, 0.0)}, r"got \[1e\+300, 0\]$"),
    ({"wind_mps": ("1", 0.0)}, r"^wind_mps must be two finite numbers"),
    ({"gust_std_mps": 10.0}, r"^gust_std_mps must be a finite number >= 0 in \[0, 5\] m/s, got 10$"),
    ({"max_speed_mps": 11.0}, r"^max_speed_mps must be a positive finite number in \(0, 10\] m/s, got 11$"),
    ({"hover_speed_mps": 1e9}, r"^hover_speed_mps must be a finite number >= 0 in \[0, 10\] m/s"),
    ({"risk_radius_m": 1e6}, r"^risk_radius_m must be a positive number in \(0, 100\] m, got 1e\+06$"),
    ({"collision_slop_m": True}, r"^collision_slop_m must be a positive number .*got True$"),
    ({"quality": "1"}, r"^quality must be a finite number >= 0 in \[0, 10\], got '1'$"),
    ({"max_cycles": 10**10}, r"^max_cycles must be at most 1000000000, got 10000000000$"),
    ({"reward_weights": [1, 2]}, r"^reward_weights must be a mapping of weight names to numbers \(known: contact, "
                                 r"energy, land, mismatch, risk, stranded, unmet\), got \[1, 2\]$"),
    ({"reward_weights": {"energy": True}}, r"^reward_weights\['energy'\] must be a finite number in "
                                           r"\[-1e\+06, 1e\+06\], got True$"),
    ({"reward_weights": {"energy": "1"}}, r"^reward_weights\['energy'\] must be a finite number"),
    ({"reward_weights": {"energy": 1j}}, r"^reward_weights\['energy'\] must be a finite number"),
    ({"reward_weights": {"risk": 1e300}}, r"^reward_weights\['risk'\] must be a finite number .*got 1e\+300$"),
])
def test_settings_beyond_their_bounds_are_refused_naming_the_argument_and_range(kwargs, message):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=message):
        mset_env.parallel_env(**kwargs)
    assert time.perf_counter() - start < 5.0  # refused at once, not after building or flying anything


def test_a_default_episode_longer_than_the_bound_says_where_it_comes_from():
    long = replace(mset_env.testbed(), time_limit_s=2e6)
    with pytest.raises(ValueError, match=r"^max_cycles must be at most 1000000000, and its default, the time limit "
                                         r"of 2e\+06 s / \(dt_s 0\.001 s x action_repeat 1\), is 2000000000: pass a "
                                         r"smaller max_cycles$"):
        mset_env.parallel_env(long, dt_s=0.001)
    mset_env.parallel_env(long, dt_s=0.001, max_cycles=1000)


@pytest.mark.parametrize("kwargs, needed", [
    ({"dt_s": 1.0}, 10),  # the longest physics substep, 0.1 s
    ({"max_speed_mps": 10.0}, 41),  # 10 m/s for half a radius (0.025 m) per substep
    ({"wind_mps": (20.0, 0.0)}, 68),  # blown at 20 - 3.23 m/s
    ({"gust_std_mps": 5.0}, 48),
])
def test_too_few_substeps_for_the_settings_are_refused_with_the_number_needed(kwargs, needed):
    settings = mset_env.sim.core.make_settings("test", **kwargs, substeps=1000)
    assert min_substeps(settings.preset, settings.world) == needed
    with pytest.raises(ValueError, match=rf"^substeps must be at least {needed} with dt_s = .*, got {needed - 1}: "
                                         r"a physics substep may last at most 0\.1 s and move a drone at most 0\.5 "
                                         r"of its radius"):
        mset_env.parallel_env(**kwargs, substeps=needed - 1)
    mset_env.parallel_env(**kwargs, substeps=needed)


def test_settings_that_need_more_than_the_most_substeps_say_what_to_lower():
    with pytest.raises(ValueError, match=r"substeps must be at least 1271 .* that is more than 1000: lower dt_s, "
                                         r"max_speed_mps, wind_mps or gust_std_mps"):
        mset_env.parallel_env(dt_s=1.0, wind_mps=(20.0, 0.0), gust_std_mps=5.0, substeps=1000)


def test_the_wind_a_drone_holds_against_is_where_drag_meets_its_acceleration_limit():
    calm = WorldConfig()
    assert top_speed_mps(CRAZYFLIE_2_1, calm) == pytest.approx(0.1 + 3 * 0.002)
    held = top_speed_mps(CRAZYFLIE_2_1, WorldConfig(wind_mps=(20.0, 0.0), substeps=1000))
    p = CRAZYFLIE_2_1.power
    drag = 0.5 * p.air_density_kgm3 * p.drag_coefficient * p.frontal_area_m2 * (20.0 - held) ** 2
    assert drag == pytest.approx(CRAZYFLIE_2_1.mass_kg * CRAZYFLIE_2_1.accel_limit_mps2)


def test_the_tables_of_the_settings_are_derived_from_their_declarations():
    from pathlib import Path

    from mset_env.sim.settings import ENV_SETTINGS, WORLD_SETTINGS, markdown_table

    page = (Path(__file__).resolve().parents[1] / "docs" / "environment.md").read_text(encoding="utf-8")
    for table in (ENV_SETTINGS, WORLD_SETTINGS):
        assert markdown_table(table) in page, "regenerate the tables of docs/environment.md: python -m mset_env.sim.settings"
    doc = "\n".join(line.strip() for line in WorldConfig.__doc__.splitlines())
    assert markdown_table(WORLD_SETTINGS) in doc
    assert "\n".join(line.strip() for line in markdown_table(ENV_SETTINGS).splitlines()) in \
        "\n".join(line.strip() for line in mset_env.MsetParallelEnv.__doc__.splitlines())
    assert set(WORLD_SETTINGS.names()) == set(WorldConfig.field_names())


def _edges(setting):
    """(accepted, refused) values at the edges of a bounded setting's range."""
    check = setting.check
    low, high = check.low, check.high
    if check.integer:
        accepted = [low] + ([high] if high is not None else [])
        refused = [low - 1] + ([high + 1] if high is not None else [])
    else:
        accepted = [high] + ([] if check.low_open else [low])
        refused = [math.nextafter(high, math.inf), low if check.low_open else math.nextafter(low, -math.inf)]
    return accepted, refused


@pytest.mark.parametrize("name", [s.name for s in mset_env.sim.settings.SETTINGS if hasattr(s.check, "low")])
def test_every_bounded_setting_takes_its_edges_and_refuses_just_beyond(name):
    """Probed through the env's own constructor check (make_settings), world and env settings alike;
    the substep rule is kept out of the way with enough substeps and a slow drone."""
    from mset_env.sim.core import make_settings
    from mset_env.sim.settings import SETTINGS

    setting = SETTINGS[name]
    accepted, refused = _edges(setting)
    base = {"substeps": 1000, "max_speed_mps": 0.1}
    for value in accepted:
        try:
            make_settings("test", **{**base, name: value})
        except ValueError as exc:  # only the substep rule may refuse an edge (a huge dt_s or speed)
            assert "substeps must be at least" in str(exc), (name, value, exc)
    for value in refused:
        with pytest.raises(ValueError, match=rf"^{name} must be"):
            make_settings("test", **{**base, name: value})


def test_a_drone_that_leaves_the_arena_stops_the_env():
    """Forty very agile drones (1000 m/s^2) pushing into a corner squeeze one through the wall;
    the world says so instead of flying on outside."""
    agile = replace(CRAZYFLIE_2_1.with_speed(0.5), accel_limit_mps2=1000.0)
    env = mset_env.parallel_env("testbed", n_drones=40, preset=agile, max_cycles=300)
    env.reset(seed=0)
    xmin, ymin, xmax, ymax = env.mission.arena
    with pytest.raises(RuntimeError, match=r"^drone_\d+ of world 0 left the arena through a wall at t = [\d.]+ s: it "
                                           r"is at \(.*\) m, outside x in \[-1\.1, 1\.1\], y in \[-0\.75, 0\.75\]; "
                                           r"a physics substep of 0\.025 s .*: raise substeps$") as caught:
        for _ in range(300):
            inside = env.world.pos.copy()
            env.step({a: np.array([1.0, 0.7]) for a in env.agents})
    assert ((inside >= [xmin, ymin]) & (inside <= [xmax, ymax])).all()  # caught on the step it left
    x, y = map(float, re.search(r"at \(([-\d.e+]+), ([-\d.e+]+)\) m", str(caught.value)).groups())
    assert not (xmin <= x <= xmax and ymin <= y <= ymax)


# ---------------------------------------------------------------------------------------------- at the edge

def _into_corners(rng, n):
    """Velocity actions of ``n`` drones flying together into a random corner, another every 50 steps."""
    while True:
        to = rng.choice([-1.0, 1.0], 2) * np.array([1.0, rng.uniform(0.3, 1.0)])
        for _ in range(50):
            yield to + rng.normal(0.0, 0.2, (n, 2))


EDGES = {  # the largest of each setting, with the fewest substeps it allows
    "dt_s": {"dt_s": 1.0, "substeps": 10},
    "substeps": {"substeps": 1000},
    "wind": {"wind_mps": (14.142, 14.142), "substeps": 68},
    "gusts": {"gust_std_mps": 5.0, "substeps": 48},
    "speed": {"max_speed_mps": 10.0, "substeps": 41},
    "all at once": {"wind_mps": (14.142, 14.142), "gust_std_mps": 5.0, "max_speed_mps": 10.0, "substeps": 128},
}


@pytest.mark.slow
@pytest.mark.parametrize("edge", EDGES)
@pytest.mark.parametrize("mission, n", [("testbed", 6), ("mset-random5x5", 16)])
def test_drones_stay_inside_the_walls_at_the_edge_of_every_bound(edge, mission, n):
    """Random velocities, every drone flying into one corner after another, random waypoints and
    the EPOS-PF planner: no drone's centre leaves the arena, at any step."""
    kwargs = EDGES[edge]
    steps = 40 if edge in ("substeps", "all at once") else 150

    def check(env, actions=None):
        w = env.unwrapped.core.world
        xmin, ymin, xmax, ymax = w.mission.arena
        assert ((w.pos >= [xmin, ymin]) & (w.pos <= [xmax, ymax])).all(), f"a drone left the arena: {w.pos}"

    rng = np.random.default_rng(0)
    corners = _into_corners(rng, n)
    for flight in ("random", "corner", "waypoint"):
        env = mset_env.parallel_env(mission, n_drones=n, action_mode="waypoint" if flight == "waypoint" else "velocity",
                                    max_cycles=steps, **kwargs)
        env.reset(seed=1)
        while env.agents:
            if flight == "waypoint":
                actions = {a: int(rng.integers(env.unwrapped.core.n_actions)) for a in env.agents}
            else:
                actions = dict(zip(env.agents, rng.uniform(-1, 1, (n, 2)) if flight == "random" else next(corners)))
            env.step(actions)
            check(env)
    env = mset_env.parallel_env(mission, n_drones=n, max_cycles=steps, **kwargs)
    run_episode(env, make_policy("epos-pf"), seed=2, on_step=check)


@pytest.mark.slow
def test_a_crowd_pressed_into_the_corners_stays_inside_at_the_longest_control_period():
    """A hundred drones in the testbed flying into one corner after another, at dt_s = 1 s with the
    10 substeps it needs (with 4, drones were squeezed 14 m through the walls)."""
    env = mset_env.parallel_env("testbed", n_drones=100, dt_s=1.0, substeps=10, max_cycles=150)
    env.reset(seed=0)
    xmin, ymin, xmax, ymax = env.mission.arena
    corners = _into_corners(np.random.default_rng(0), 100)
    for _ in range(150):
        env.step(dict(zip(env.agents, next(corners))))
        pos = env.world.pos
        assert ((pos >= [xmin, ymin]) & (pos <= [xmax, ymax])).all()


@pytest.mark.parametrize("kwargs, shown", [({"dt_s": 1.0000001}, "got 1.0000001"),
                                           ({"max_speed_mps": 10.0000001}, "got 10.0000001"),
                                           ({"gust_tau_s": 3600.0001}, "got 3600.0001"),
                                           ({"n_drones": 1.0}, "got 1.0"), ({"substeps": 4.0}, "got 4.0"),
                                           ({"reward_weights": {"energy": 1000001}}, "got 1000001")])
def test_a_value_just_beyond_its_bound_is_shown_with_the_digits_that_put_it_there(kwargs, shown):
    with pytest.raises(ValueError) as error:
        mset_env.parallel_env(**kwargs)
    assert str(error.value).endswith(shown), error.value
