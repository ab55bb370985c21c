"""The batched core: a vector env of B worlds is B single envs, bit for bit; Gymnasium's make_vec."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env


def _actions(rng, mode, b, n, n_actions):
    if mode == "velocity":
        return rng.uniform(-1.3, 1.3, (b, n, 2)).astype(np.float32)  # some out of range: clipped
    return rng.integers(0, n_actions, (b, n))


@pytest.mark.parametrize("mode", ["velocity", pytest.param("waypoint", marks=pytest.mark.slow)])
def test_each_env_of_a_batch_equals_a_single_env_seeded_s_plus_i(mode):
    b, n, steps, seed = 8, 3, 500, 40
    kwargs = dict(mission="testbed", n_drones=n, action_mode=mode, max_cycles=50)
    if mode == "waypoint":
        kwargs["action_repeat"] = 2
    venv = mset_env.vector_env(num_envs=b, **kwargs)
    singles = [mset_env.parallel_env(**kwargs) for _ in range(b)]
    obs, _ = venv.reset(seed=seed)
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    for i in range(b):
        np.testing.assert_array_equal(obs[i], np.stack([single_obs[i][a] for a in venv.agents]))
    rng = np.random.default_rng(0)
    n_actions = mset_env.missions.testbed().n_cells + 2
    ends = 0
    for t in range(steps):
        actions = _actions(rng, mode, b, n, n_actions)
        resetting = venv.batch.ended.copy()
        obs, rewards, terms, truncs, infos = venv.step(actions)
        for i, env in enumerate(singles):
            if resetting[i]:  # NEXT_STEP: this step resets env i (no seed) and ignores its actions
                o, _ = env.reset()
                r, te, tr, cost = dict.fromkeys(env.possible_agents, 0.0), False, False, np.zeros(n)
            else:
                act = {a: actions[i, k] for k, a in enumerate(env.agents)}
                o, r, te_d, tr_d, info = env.step(act)
                te, tr = te_d["drone_0"], tr_d["drone_0"]
                cost = np.array([info[a]["cost"] for a in env.possible_agents])
                if te or tr:
                    ends += 1
                    assert venv.report(i) == env.report()
                    assert infos["_report"][i]
                    assert infos["report"]["mismatch_pct"][i] == env.report().mismatch_pct
            np.testing.assert_array_equal(obs[i], np.stack([o[a] for a in env.possible_agents]), err_msg=f"step {t}")
            np.testing.assert_array_equal(rewards[i], [r[a] for a in env.possible_agents])
            assert (terms[i], truncs[i]) == (te, tr)
            np.testing.assert_array_equal(infos["cost"][i], cost)
    assert ends >= 3 * b  # every env autoreset several times
    for i, env in enumerate(singles):
        assert venv.report(i) == env.report()


def test_partial_reset_and_seeds_as_numpy_integers():
    venv = mset_env.vector_env(n_drones=2, num_envs=3)
    obs, _ = venv.reset(seed=np.int64(5))
    single = mset_env.parallel_env(n_drones=2)
    o, _ = single.reset(seed=np.uint32(6))
    np.testing.assert_array_equal(obs[1], np.stack([o[a] for a in single.agents]))
    venv.step(np.zeros((3, 2, 2)))
    before = venv.step(np.zeros((3, 2, 2)))[0]
    after, _ = venv.reset(seed=[0, 1, 2], options={"reset_mask": np.array([False, True, False])})
    np.testing.assert_array_equal(after[0], before[0])
    o, _ = single.reset(seed=1)
    np.testing.assert_array_equal(after[1], np.stack([o[a] for a in single.agents]))


def test_vector_actions_are_checked_naming_the_env_and_drone():
    venv = mset_env.vector_env(n_drones=2, num_envs=3)
    venv.reset(seed=0)
    bad = np.zeros((3, 2, 2))
    bad[2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="env 2, drone_1.*not finite"):
        venv.step(bad)
    with pytest.raises(ValueError, match=r"shape \(3, 2\), expected \(3, 2, 2\)"):
        venv.step(np.zeros((3, 2)))
    wp = mset_env.vector_env(n_drones=2, num_envs=2, action_mode="waypoint")
    wp.reset(seed=0)
    with pytest.raises(ValueError, match="env 1, drone_0.*outside 0..7"):
        wp.step(np.array([[0, 1], [8, 0]]))
    with pytest.raises(ValueError, match="env 0, drone_1.*integer waypoint"):
        wp.step(np.array([[0, 1.5], [0, 0]]))


def test_a_batch_is_its_single_envs_in_a_cramped_arena():
    """A vector env of three worlds of four drones and three single envs, in a cramped arena with
    an obstacle (risk events, near misses, wall risk, sensing, landings), agree bit for bit."""
    from mset_env import Mission

    mission = Mission(name="cramped", cell_centres=np.array([[0.0, -0.5], [-0.5, 0.5]]),
                      cell_sizes=np.array([0.6, 0.6]), requirements=np.array([3.0, 3.0]),
                      bases=np.array([[-0.2, -0.5], [-0.07, -0.5], [0.07, -0.5], [0.2, -0.5]]),
                      arena=(-0.8, -0.8, 0.8, 0.8),
                      obstacles=(np.array([[0.4, -0.1], [0.6, -0.1], [0.6, 0.1], [0.4, 0.1]]),))
    b, n, seed, steps = 3, 4, 11, 400
    kwargs = dict(n_drones=n, max_cycles=steps, hover_speed_mps=0.2)
    venv = mset_env.vector_env(mission, num_envs=b, **kwargs)
    singles = [mset_env.parallel_env(mission, **kwargs) for _ in range(b)]
    obs, _ = venv.reset(seed=seed)
    for i, env in enumerate(singles):
        o, _ = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], np.stack([o[a] for a in env.possible_agents]))
    rng = np.random.default_rng(5)
    reports = [None] * b
    for t in range(steps):
        if t % 40 == 0:  # a new heading every 4 s, for half the drones a crawl (they hover and sense)
            heading = rng.uniform(-1, 1, (b, n, 2)) * rng.choice([1.0, 0.1], (b, n, 1))
        actions = (heading + rng.uniform(-0.05, 0.05, (b, n, 2))).astype(np.float32)
        obs, rewards, terms, truncs, _ = venv.step(actions)
        for i, env in enumerate(singles):
            if reports[i] is not None:  # its episode is over (the vector env's world i goes on)
                continue
            o, r, *_ = env.step({a: actions[i, k] for k, a in enumerate(env.agents)})
            single = np.stack([o[a] for a in env.possible_agents])
            assert obs[i].tobytes() == single.tobytes(), f"step {t}"  # bit for bit: signs of zeros too
            np.testing.assert_array_equal(rewards[i], [r[a] for a in env.possible_agents])
            assert (not env.agents) == bool(terms[i] or truncs[i])
            if not env.agents:
                reports[i] = env.report()
                assert venv.report(i) == reports[i]
    assert all(r is not None for r in reports)
    assert sum(sum(r.risk_events.values()) for r in reports) > 0
    assert sum(r.near_misses for r in reports) > 0
    assert sum(sum(r.sensing) for r in reports) > 0
    assert sum(r.wall_contacts for r in reports) > 0
    assert sum(r.risk_events["multi"] for r in reports) > 0
    assert sum(sum(r.landed_at_base) for r in reports) > 0


@pytest.mark.parametrize("mode", ["velocity", "waypoint"])
def test_a_vector_env_of_few_drones_equals_single_envs_across_autoresets(mode):
    """Two worlds of four drones: the vector env takes the few-drone paths when both worlds step
    and the array paths when one of them is resetting (NEXT_STEP; in waypoint mode world 1's
    drones fly home early, so its episodes end out of step with world 0's), handing the metrics'
    state between the two; it stays equal to two single envs, byte for byte."""
    b, n, seed = 2, 4, 40
    kwargs = dict(mission="testbed", n_drones=n, action_mode=mode, max_cycles=30)
    if mode == "waypoint":
        kwargs["action_repeat"] = 5
    venv = mset_env.vector_env(num_envs=b, **kwargs)
    singles = [mset_env.parallel_env(**kwargs) for _ in range(b)]
    venv.reset(seed=seed)
    for i, env in enumerate(singles):
        env.reset(seed=seed + i)
    rng = np.random.default_rng(0)
    ends = subset_steps = 0
    for t in range(300):
        if mode == "velocity":  # some drones crawl: they hover, sense and land
            actions = (rng.uniform(-1, 1, (b, n, 2)) * rng.choice([1.0, 0.05], (b, n, 1))).astype(np.float32)
        else:  # world 1's drones mostly fly home: its episodes end early, out of step with world 0's
            m = mset_env.missions.testbed().n_cells
            actions = rng.integers(0, m + 2, (b, n))
            actions[1] = rng.integers(1, m + 1, n) if venv.core.num_cycles[1] < 6 else m + 1
        resetting = venv.batch.ended.copy()
        subset_steps += bool(resetting.any() and not resetting.all())
        obs, rewards, *_ = venv.step(actions)
        for i, env in enumerate(singles):
            if resetting[i]:
                o, _ = env.reset()
                r = dict.fromkeys(env.possible_agents, 0.0)
            else:
                o, r, te, tr, _ = env.step({a: actions[i, k] for k, a in enumerate(env.agents)})
                if te["drone_0"] or tr["drone_0"]:
                    ends += 1
                    assert venv.report(i) == env.report()
            assert obs[i].tobytes() == np.stack([o[a] for a in env.possible_agents]).tobytes(), f"step {t}"
            assert rewards[i].tolist() == [r[a] for a in env.possible_agents]
    assert ends >= 10
    assert mode == "velocity" or subset_steps >= 20  # steps of one world while the other resets


@pytest.mark.parametrize("n_cells", [2, 18])  # few cells: a one-hot per drone; many: the bucket index
def test_a_drone_in_two_touching_cells_senses_the_lower_numbered_one(n_cells):
    """Cells may overlap by up to the loader's tolerance (1e-9 m). A drone hovering in the sliver
    senses one cell, the lower-numbered, on the few-drone path, the array path and the bucket
    index alike."""
    from mset_env import Mission

    sliver = 0.5e-9
    centres = [[0.0, 0.0], [1.0 - sliver, 0.0]] + [[k - 16.0, 3.0] for k in range(n_cells - 2)]
    x = 0.5 - sliver / 2  # inside both cell 0 and cell 1
    mission = Mission(name="touching", cell_centres=np.array(centres), cell_sizes=np.array([1.0, 1.0]),
                      requirements=np.full(n_cells, 5.0), bases=np.array([[x, 0.0], [-0.3, -2.0], [0.3, -2.0]]),
                      arena=(-17.0, -3.0, 3.0, 4.0))
    kwargs = dict(n_drones=3, max_cycles=20, actuation_noise_mps=0.0)
    single = mset_env.parallel_env(mission, **kwargs)
    venv = mset_env.vector_env(mission, num_envs=3, **kwargs)  # 9 drones: the array paths
    single.reset(seed=0)
    obs, _ = venv.reset(seed=0)
    for _ in range(10):
        o, *_ = single.step({a: np.zeros(2, np.float32) for a in single.agents})
        obs, *_ = venv.step(np.zeros((3, 3, 2), np.float32))
        assert obs[0].tobytes() == np.stack([o[a] for a in single.possible_agents]).tobytes()
    sensing = single.report().sensing
    assert sensing[0] == pytest.approx(1.0) and sensing[1] == 0.0  # 10 steps of 0.1 s, in cell 0 only
    assert venv.report(0).sensing == sensing
    assert single.unwrapped.core.world.cell_of[0].tolist() == [0, -1, -1]
