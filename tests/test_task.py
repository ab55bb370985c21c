"""The task on top of the world: observation bounds, individual rewards, constructor checks."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from conftest import open_mission
from mset_env.sim.task import Observer


def test_raw_observations_lie_inside_the_space_before_any_clipping(monkeypatch):
    """What the encoder returns (its documented saturations included; nothing clips after it) lies
    in the observation space, over episodes with contacts, wind gusts and empty batteries."""
    seen = []
    real = Observer.observe

    def spy(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        seen.append(out)
        return out

    monkeypatch.setattr(Observer, "observe", spy)
    for mission, n, wind in (("testbed", 6, (0.0, 0.0)), ("grid3x3", 4, (0.3, -0.2))):
        env = mset_env.parallel_env(mission, n_drones=n, max_cycles=400, wind_mps=wind, gust_std_mps=0.2,
                                    battery_reserve=0.9)
        space = env.observation_space("drone_0")
        env.reset(seed=1)
        rng = np.random.default_rng(0)
        while env.agents:
            env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})
        stacked = np.concatenate([s.reshape(-1, s.shape[-1]) for s in seen])
        assert (stacked >= space.low).all() and (stacked <= space.high).all()
        seen.clear()


def test_the_encoder_saturates_where_documented_and_nowhere_else():
    env = mset_env.parallel_env(open_mission([(-0.3, 0.0), (0.3, 0.0)]), n_drones=2)
    env.reset(seed=0)
    w, vmax = env.core.world, env.preset.max_speed_mps
    w.state[0, 0, 2:] = (5 * vmax, -5 * vmax)  # pushed far beyond top speed
    w.energy_j[0, 1] = 2 * env.preset.battery_j  # more than the battery holds
    w.sensing_s[0, 0] = 10 * env.mission.required_s[0]
    obs = env.core.observe()[0]
    assert obs[0, 2:4].tolist() == [1.0, -1.0]
    assert obs[1, 6] == 0.0
    assert obs[0, 11 + env.mission.n_cells] == 2.0
    nb = obs[1, 11 + 2 * env.mission.n_cells:][:6]  # drone_1 sees drone_0 rushing at it
    assert nb[5] == 1.0 and nb[2] == 1.0 and nb[3] == -1.0
    w.state[0, 0, 2:] = (0.5 * vmax, 0.0)
    assert env.core.observe()[0][0, 2] == pytest.approx(0.5)


def test_individual_rewards_sum_to_the_team_reward_and_credit_the_drone_that_sensed():
    cell = (0.0, 0.0)
    kwargs = dict(mission=open_mission([cell, (-1.0, 0.0)], cells=[cell], req=[20.0]), n_drones=2)
    team = mset_env.parallel_env(**kwargs)
    ind = mset_env.parallel_env(reward_mode="individual", **kwargs)
    for env in (team, ind):
        env.reset(seed=0)
    hover = {"drone_0": np.zeros(2, np.float32), "drone_1": np.array([0.0, 1.0], np.float32)}
    for _ in range(40):
        _, rt, *_ = team.step(hover)
        _, ri, *_ = ind.step(hover)
        assert sum(ri.values()) == pytest.approx(rt["drone_0"], abs=1e-12)
    # drone_0 hovers in the cell and senses; drone_1 only flies.
    assert ri["drone_0"] > 0 > ri["drone_1"]
    w = team.reward_weights
    energy = team.world.step_energy_j
    assert ri["drone_1"] == pytest.approx(-w["energy"] * energy[1])
    improvement = 0.1 / 20.0  # 0.1 s of sensing out of 20 required units
    assert ri["drone_0"] == pytest.approx(w["mismatch"] * improvement - w["energy"] * energy[0])


def test_two_drones_sensing_one_cell_share_its_improvement():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([(-0.1, 0.0), (0.1, 0.0)], cells=[cell], size=0.6, req=[100.0]),
                                n_drones=2, reward_mode="individual", actuation_noise_mps=0.0)
    env.reset(seed=0)
    for _ in range(5):
        _, r, *_ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert r["drone_0"] == pytest.approx(r["drone_1"], rel=1e-9) and r["drone_0"] > 0


def test_infos_hold_only_numbers_and_the_report_numbers_at_the_end():
    env = mset_env.parallel_env(n_drones=2, max_cycles=5)
    _, infos = env.reset(seed=0)
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        for info in infos.values():
            assert all(isinstance(v, (int, float)) for v in info.values()), info
    assert infos["drone_0"]["mismatch_pct"] == env.report().mismatch_pct
    assert infos["drone_1"]["drone_energy_j"] == env.report().energy_per_drone_j[1]
    assert "energy_per_drone_j_1" not in infos["drone_1"]  # per-drone lists stay in the report


@pytest.mark.parametrize("kwargs,message", [
    ({"max_speed_mps": 0.0}, "max_speed_mps must be a positive finite number"),
    ({"max_speed_mps": float("nan")}, "max_speed_mps must be a positive finite number"),
    ({"max_cycles": 0}, "max_cycles must be an integer >= 1"),
    ({"max_cycles": 2.5}, "max_cycles must be an integer >= 1"),
    ({"n_drones": 0}, "n_drones must be an integer >= 1"),
    ({"n_drones": True}, "n_drones must be an integer >= 1"),
    ({"action_repeat": 0}, "action_repeat must be an integer >= 1"),
    ({"n_neighbors": -1}, "n_neighbors must be an integer >= 0"),
    ({"n_neighbors": 10**8}, "n_neighbors must be at most 64, got 100000000"),
    ({"n_drones": 10**6}, "n_drones must be at most 100000"),
    ({"action_repeat": 10**9}, "action_repeat must be at most 100000"),
    ({"mission_seed": -3}, "mission_seed must be an integer >= 0"),
    ({"dt_s": float("inf")}, "dt_s must be a positive number"),
    ({"dt_s": -0.1}, "dt_s must be a positive number"),
    ({"risk_radius_m": float("nan")}, "risk_radius_m must be a positive number"),
    ({"hover_speed_mps": -1.0}, "hover_speed_mps must be a finite number >= 0"),
    ({"substeps": 0}, "substeps must be an integer >= 1"),
    ({"battery_reserve": 1.0}, "battery_reserve must be in"),
    ({"wind_mps": (float("nan"), 0.0)}, "wind_mps must be two finite numbers"),
    ({"wind_mps": 3.0}, "wind_mps must be two finite numbers"),
    ({"reward_weights": {"energy": float("inf")}}, "reward_weights\\['energy'\\] must be a finite number"),
    ({"reward_weights": {"speed": 1.0}}, "unknown reward weight 'speed'"),
    ({"action_mode": "teleport"}, "action_mode must be one of"),
    ({"reward_mode": "solo"}, "reward_mode must be one of"),
    ({"render_mode": "ascii"}, "render_mode must be None or one of"),
])
def test_bad_constructor_values_name_the_argument(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mset_env.parallel_env(**kwargs)


def test_observations_too_large_for_memory_are_refused_before_allocating():
    with pytest.raises(ValueError, match=r"1024 world\(s\) x 100 drones x 10000 cells make 2051584000 observation "
                                         r"values per step, more than 500000000"):
        mset_env.vector_env("grid100x100", 100, num_envs=1024)


@pytest.mark.parametrize("factory", [mset_env.parallel_env, mset_env.vector_env])
def test_unknown_keywords_raise_pythons_standard_type_error(factory):
    with pytest.raises(TypeError, match=r"__init__\(\) got an unexpected keyword argument 'frameskip'"):
        factory(frameskip=4)


def test_gymnasium_make_raises_the_standard_type_error_too():
    import gymnasium

    with pytest.raises(TypeError, match="got an unexpected keyword argument 'frameskip'"):
        gymnasium.make("mset/TestbedCentral-v2", frameskip=4)


def test_seeds_accept_numpy_integers_and_refuse_the_rest():
    env = mset_env.parallel_env(n_drones=2)
    a, _ = env.reset(seed=np.int64(3))
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a["drone_0"], b["drone_0"])
    for bad in (-1, 1.5, "3"):
        with pytest.raises(ValueError, match="seed must be None or an integer >= 0"):
            env.reset(seed=bad)


def test_old_ids_name_the_new_version():
    import gymnasium
    import pettingzoo

    for old in ("v0", "v1"):
        with pytest.raises(gymnasium.error.DeprecatedEnv, match="mset/TestbedCentral-v2"):
            gymnasium.make(f"mset/TestbedCentral-{old}")
        with pytest.raises(Exception, match="v2"):
            pettingzoo.make("parallel", f"mset/Testbed-{old}")


def test_the_contract_is_on_the_env_classes_with_a_version_history():
    for cls in (mset_env.MsetParallelEnv, mset_env.MsetCentralEnv, mset_env.MsetVectorEnv):
        doc = cls.__doc__
        assert "## Version History" in doc and "- v2:" in doc and "- v1:" in doc and "- v0:" in doc
    assert "| Index" in mset_env.MsetParallelEnv.__doc__
