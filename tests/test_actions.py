"""Bad actions give the documented errors; good ones are clipped (SPEC 4)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mset_env


def zeros(env):
    return {a: np.zeros(2, np.float32) for a in env.agents}


@pytest.fixture
def env():
    e = mset_env.parallel_env(n_drones=3)
    e.reset(seed=0)
    return e


@pytest.mark.parametrize("bad, pattern", [
    (np.array([np.nan, 0.0]), r"'drone_1' is not finite"),
    (np.array([np.inf, 0.0]), r"'drone_1' is not finite"),
    (np.array([0.0, -np.inf]), r"'drone_1' is not finite"),
    (np.zeros(3), r"'drone_1' has shape \(3,\), expected \(2,\)"),
    (np.zeros((2, 1)), r"'drone_1' has shape \(2, 1\), expected \(2,\)"),
    (0.5, r"'drone_1' has shape \(\), expected \(2,\)"),
    ("fast", r"'drone_1' must be real numbers \(int or float\), got 'fast'$"),
    (None, r"'drone_1' must be real numbers \(int or float\), got None$"),
])
def test_bad_velocity_actions_name_the_agent(env, bad, pattern):
    acts = zeros(env)
    acts["drone_1"] = bad
    before = env.world.pos.copy()
    with pytest.raises(ValueError, match=pattern):
        env.step(acts)
    assert np.array_equal(env.world.pos, before)  # nothing was applied
    env.step(zeros(env))  # and the env is still usable


def test_missing_and_unknown_agents(env):
    acts = zeros(env)
    del acts["drone_2"]
    with pytest.raises(ValueError, match="no action for agent 'drone_2'"):
        env.step(acts)
    acts = zeros(env)
    acts["drone_9"] = np.zeros(2)
    with pytest.raises(ValueError, match="unknown agent 'drone_9'"):
        env.step(acts)
    with pytest.raises(ValueError, match="must be a dict"):
        env.step([np.zeros(2)] * 3)


def test_out_of_range_actions_are_clipped():
    env = mset_env.parallel_env(n_drones=3, actuation_noise_mps=0.0)  # ideal actuation: exact speeds
    env.reset(seed=0)
    acts = zeros(env)
    acts["drone_0"] = np.array([50.0, 0.0])
    for _ in range(30):
        env.step(acts)
    speed = np.linalg.norm(env.world.vel[0])
    assert speed == pytest.approx(env.preset.max_speed_mps, rel=1e-6)
    acts["drone_0"] = np.array([1.0, 1.0])  # diagonal: scaled back to unit length
    for _ in range(30):
        env.step(acts)
    assert np.linalg.norm(env.world.vel[0]) == pytest.approx(env.preset.max_speed_mps, rel=1e-6)


@pytest.mark.parametrize("bad, pattern", [
    (99, r"'drone_0' is 99, outside 0\.\.7"),
    (-1, r"'drone_0' is -1, outside 0\.\.7"),
    (1.5, r"'drone_0' must be an integer waypoint"),
    (np.nan, r"'drone_0' must be an integer waypoint"),
    ("home", r"'drone_0' must be an integer waypoint"),
    (np.array([1, 2]), r"'drone_0' must be an integer waypoint"),
])
def test_bad_waypoint_actions(bad, pattern):
    env = mset_env.parallel_env(n_drones=2, action_mode="waypoint")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=pattern):
        env.step({"drone_0": bad, "drone_1": 0})
    env.step({"drone_0": np.int64(3), "drone_1": 2.0})  # integral values of any type are fine


def _three_adapters(action_mode: str):
    """The PettingZoo env, the central Gymnasium env and a vector env of two worlds, reset, with
    three drones each."""
    env = mset_env.parallel_env(n_drones=3, action_mode=action_mode)
    central = gymnasium.make("mset/TestbedCentral-v2", n_drones=3, action_mode=action_mode)
    venv = mset_env.vector_env(n_drones=3, num_envs=2, action_mode=action_mode)
    for e in (env, central, venv):
        e.reset(seed=0)
    return env, central, venv


@pytest.mark.parametrize("bad", [np.array([1 + 2j, 0.0]), [0.5, 1j], ["1", "0"], [b"1", b"0"], np.array(["1", "0"]),
                                 [0.5, None], [0.5, object()]])
def test_velocities_that_are_not_real_numbers_are_refused_by_every_adapter(bad):
    """Complex numbers would lose their imaginary part and strings would be parsed: neither is a
    velocity. Each adapter names the drone."""
    env, central, venv = _three_adapters("velocity")
    message = r"must be real numbers \(int or float\), got "
    with pytest.raises(ValueError, match=r"^action for 'drone_1' " + message):
        env.step({"drone_0": np.zeros(2), "drone_1": bad, "drone_2": np.zeros(2)})
    with pytest.raises(ValueError, match=r"^action for 'drone_1' " + message):
        central.step([0.0, 0.0, *list(bad), 0.0, 0.0])
    with pytest.raises(ValueError, match=r"^action for 'env 1, drone_1' " + message):
        venv.step([[[0.0, 0.0]] * 3, [[0.0, 0.0], list(bad), [0.0, 0.0]]])
    odd = next(v for v in bad if type(v) is not float)
    with pytest.raises(ValueError, match=r"^action for 'env 0, drone_0' " + message):  # an array of them: all bad
        venv.step(np.full((2, 3, 2), odd))


@pytest.mark.parametrize("bad", ["3", b"3", 3 + 0j, None, [3]])
def test_waypoints_that_are_not_integers_are_refused_by_every_adapter(bad):
    env, central, venv = _three_adapters("waypoint")
    message = r"must be an integer waypoint, got "
    with pytest.raises(ValueError, match=r"^action for 'drone_1' " + message):
        env.step({"drone_0": 0, "drone_1": bad, "drone_2": 0})
    if not isinstance(bad, list):  # a joint action is flat: a list in it is a shape error
        with pytest.raises(ValueError, match=r"^action for 'drone_1' " + message):
            central.step([0, bad, 0])
    with pytest.raises(ValueError, match=r"^action for 'env 1, drone_1' " + message):
        venv.step([[0, 0, 0], [0, bad, 0]])


@pytest.mark.parametrize("action_mode, plain, same", [
    ("velocity", [[1, 0], [0, -1], [0, 0]], [[np.int8(1), 0.0], [False, np.float32(-1.0)], np.zeros(2, bool)]),
    ("waypoint", [3, 1, 0], [3.0, True, np.uint8(0)]),
])
def test_integral_floats_bools_and_numpy_numbers_are_the_numbers_they_equal(action_mode, plain, same):
    """Every adapter reads them alike: a waypoint of 3.0 is waypoint 3, True is 1 (as Gymnasium's
    spaces count bools), a NumPy integer is its value."""
    first, second = _three_adapters(action_mode), _three_adapters(action_mode)
    for adapters, actions in ((first, plain), (second, same)):
        env, central, venv = adapters
        for _ in range(5):
            env.step(dict(zip(env.agents, actions)))
            central.step(np.concatenate([np.ravel(np.asarray(a, dtype=object)) for a in actions]).tolist())
            venv.step([actions, actions])
    for a, b in zip(first, second):
        core_a, core_b = getattr(a, "unwrapped", a).core, getattr(b, "unwrapped", b).core
        np.testing.assert_array_equal(core_a.world.state, core_b.world.state)
        assert core_a.world.state[..., :2].std() > 0


def test_step_before_reset_and_after_the_end():
    env = mset_env.parallel_env(n_drones=1, max_cycles=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"drone_0": np.zeros(2)})
    env.reset(seed=0)
    env.step(zeros(env))
    env.step(zeros(env))
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step({"drone_0": np.zeros(2)})


finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.text(max_size=3), st.none(), st.integers(-10, 10),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.tuples(finite, finite), anything), min_size=3, max_size=3))
def test_fuzzed_actions_are_applied_or_refused_cleanly(values):
    env = mset_env.parallel_env(n_drones=3)
    env.reset(seed=0)
    acts = dict(zip(env.agents, values))
    try:
        obs, *_ = env.step(acts)
    except ValueError as exc:
        assert any(a in str(exc) for a in env.agents)
    else:
        for a, o in obs.items():
            assert env.observation_space(a).contains(o)


def test_an_integer_beyond_float64_and_a_lone_number_say_what_is_wrong():
    env = mset_env.parallel_env(n_drones=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action for 'drone_0' must be real numbers \(int or float\) within "
                                         r"float64's range \(about 1\.8e308\), got \[an integer of 401 digits, 0\]$"):
        env.step({"drone_0": [10**400, 0]})
    with pytest.raises(ValueError, match=r"^action for 'drone_0' has shape \(\), expected \(2,\)$"):
        env.step({"drone_0": 10**20})
