"""The vector envs as Gymnasium vector envs: autoreset modes, wrappers, rendering, video, state,
client libraries (TorchRL, SB3), and PettingZoo's seed tests on every id."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pettingzoo
import pytest
from gymnasium.vector import AutoresetMode

import mset_env

CENTRAL = "mset/TestbedCentral-v2"
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]


def _assert_infos_equal(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), f"{where}: {sorted(a)} != {sorted(b)}"
    for key in b:
        x, y = a[key], b[key]
        if isinstance(y, dict):
            _assert_infos_equal(x, y, f"{where}, {key}")
        elif y.dtype == object:
            assert x.dtype == object and len(x) == len(y)
            for u, v in zip(x, y):
                assert (u is None) == (v is None), f"{where}, {key}"
                if v is not None:
                    np.testing.assert_array_equal(u, v, err_msg=f"{where}, {key}")
        else:
            np.testing.assert_array_equal(x, y, err_msg=f"{where}, {key}")
            assert x.dtype == y.dtype, f"{where}, {key}"


def _no_nan(infos, where: str) -> None:
    if isinstance(infos, dict):
        for key, value in infos.items():
            _no_nan(value, f"{where}, {key}")
    elif isinstance(infos, np.ndarray) and infos.dtype.kind == "f":
        assert not np.isnan(infos).any(), where
    elif isinstance(infos, float):
        assert not math.isnan(infos), where


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
def test_make_vec_equals_sync_vector_env_in_every_autoreset_mode(mode, action_mode):
    b, seed = 4, 7
    kwargs = dict(n_drones=2, max_cycles=25, action_mode=action_mode)
    native = gymnasium.make_vec(CENTRAL, num_envs=b, vectorization_mode="vector_entry_point",
                                autoreset_mode=mode, **kwargs)
    sync = gymnasium.make_vec(CENTRAL, num_envs=b, vectorization_mode="sync",
                              vector_kwargs={"autoreset_mode": mode}, **kwargs)
    assert native.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == mode
    np.testing.assert_array_equal(native.reset(seed=seed)[0], sync.reset(seed=seed)[0])
    sync.action_space.seed(3)
    ended = 0
    for t in range(120):
        actions = sync.action_space.sample()
        a1, a2 = native.step(actions), sync.step(actions)
        for x, y in zip(a1[:4], a2[:4]):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t}")
        _assert_infos_equal(a1[4], a2[4], f"step {t}")
        _no_nan(a1[4], f"step {t}")
        done = a2[2] | a2[3]
        ended += int(done.sum())
        if mode == AutoresetMode.DISABLED and done.any():
            with pytest.raises(RuntimeError, match="Disabled: reset it first"):
                native.step(actions)
            o1, _ = native.reset(options={"reset_mask": done})
            o2, _ = sync.reset(options={"reset_mask": done})
            np.testing.assert_array_equal(o1, o2)
    assert ended >= 3 * b


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED], ids=lambda m: m.name)
def test_the_multi_agent_vector_env_is_parallel_envs_in_every_mode(mode):
    b, n, seed = 3, 2, 11
    venv = mset_env.vector_env(n_drones=n, num_envs=b, max_cycles=15, autoreset_mode=mode)
    singles = [mset_env.parallel_env(n_drones=n, max_cycles=15) for _ in range(b)]
    obs, _ = venv.reset(seed=seed)
    for i, env in enumerate(singles):
        o, _ = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], np.stack(list(o.values())))
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(50):
        actions = rng.uniform(-1, 1, (b, n, 2))
        obs, rewards, terms, truncs, infos = venv.step(actions)
        _no_nan(infos, f"step {t}")
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step({a: actions[i, k] for k, a in enumerate(env.agents)})
            np.testing.assert_array_equal(rewards[i], list(r.values()))
            np.testing.assert_array_equal(infos["cost"][i], [info[a]["cost"] for a in info])
            last = np.stack(list(o.values()))
            if te["drone_0"] or tr["drone_0"]:
                ends += 1
                report = (infos["final_info"] if mode == AutoresetMode.SAME_STEP else infos)["report"]
                assert report["mismatch_pct"][i] == info["drone_0"]["mismatch_pct"]
                if mode == AutoresetMode.SAME_STEP:
                    assert infos["_final_obs"][i]
                    np.testing.assert_array_equal(infos["final_obs"][i], last)
                    o, _ = env.reset()
                    last = np.stack(list(o.values()))
            np.testing.assert_array_equal(obs[i], last, err_msg=f"step {t}, env {i}")
        done = terms | truncs
        if mode == AutoresetMode.DISABLED and done.any():
            obs, _ = venv.reset(options={"reset_mask": done})
            for i in np.flatnonzero(done):
                o, _ = singles[i].reset()
                np.testing.assert_array_equal(obs[i], np.stack(list(o.values())))
    assert ends >= 2 * b


def test_both_vector_envs_are_gymnasium_vector_envs_with_batched_spaces():
    for venv in (mset_env.vector_env(n_drones=3, num_envs=5),
                 mset_env.vector_env(n_drones=3, num_envs=5, action_mode="waypoint"),
                 gymnasium.make_vec(CENTRAL, num_envs=5, vectorization_mode="vector_entry_point", n_drones=3)):
        assert isinstance(venv, gymnasium.vector.VectorEnv)
        assert venv.metadata["autoreset_mode"] == venv.unwrapped.autoreset_mode == AutoresetMode.NEXT_STEP
        obs, _ = venv.reset(seed=0)
        assert obs in venv.observation_space and obs[0] in venv.single_observation_space
        actions = venv.action_space.sample()
        assert actions.shape[0] == 5 and actions[0] in venv.single_action_space
        venv.step(actions)
        state = venv.unwrapped.state()
        assert state in venv.unwrapped.state_space


def test_the_state_holds_every_drones_active_command():
    venv = mset_env.vector_env(n_drones=2, num_envs=3)
    venv.reset(seed=4)
    actions = np.array([[[1.0, 0.0], [0.0, -0.5]], [[0.3, 0.4], [0.0, 0.0]], [[-1.0, 0.0], [0.6, 0.8]]])
    venv.step(actions)
    state = venv.state()
    single = mset_env.parallel_env(n_drones=2)
    single.reset(seed=5)
    single.step({"drone_0": actions[1, 0], "drone_1": actions[1, 1]})
    np.testing.assert_array_equal(state[1], single.state())
    per = state[:, 1:1 + 9 * 2].reshape(3, 2, 9)
    np.testing.assert_allclose(per[..., 7:], actions, atol=1e-7)  # the commanded velocity / top speed
    wp = mset_env.vector_env(n_drones=2, num_envs=1, action_mode="waypoint")
    wp.reset(seed=0)
    home = wp.settings.mission.n_cells + 1
    wp.step(np.array([[1, home]]))  # cell 0, and home (the pad)
    per = wp.state()[0, 1:19].reshape(2, 9)
    world = wp.core.world
    centre = (wp.settings.mission.cell_centres[0] - world.arena_centre) / world.arena_half
    pad = (world.pads[1] - world.arena_centre) / world.arena_half
    np.testing.assert_allclose(per[0, 7:], centre, atol=1e-6)
    np.testing.assert_allclose(per[1, 7:], pad, atol=1e-6)


def test_frames_are_one_per_env_drawn_when_asked_and_refused_after_a_step():
    venv = mset_env.vector_env(n_drones=2, num_envs=4, render_mode="rgb_array")
    venv.reset(seed=0)
    for _ in range(3):
        venv.step(np.full((4, 2, 2), 0.5))
    frames = venv.render()
    assert len(frames) == 4
    frame = frames[2]
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    single = mset_env.parallel_env(n_drones=2, render_mode="rgb_array")
    single.reset(seed=2)
    for _ in range(3):
        single.step(dict.fromkeys(single.agents, np.full(2, 0.5)))
    np.testing.assert_array_equal(frame, single.render())  # trails included
    grid = mset_env.tile_frames(frames[:4], cols=2)
    assert grid.shape == (2 * frame.shape[0], 2 * frame.shape[1], 3)
    venv.step(np.zeros((4, 2, 2)))
    with pytest.raises(RuntimeError, match="earlier step"):
        frames[0]
    assert mset_env.vector_env(num_envs=2).render() is None


def test_bad_autoreset_and_render_modes_are_refused():
    with pytest.raises(ValueError, match="autoreset_mode must be a gymnasium.vector.AutoresetMode"):
        mset_env.vector_env(num_envs=2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        mset_env.vector_env(num_envs=2, render_mode="human")
    venv = mset_env.vector_env(num_envs=2, autoreset_mode="same_step")
    assert venv.autoreset_mode == AutoresetMode.SAME_STEP


def test_gymnasium_vector_wrappers_on_the_central_vector_env(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers.vector import ClipAction, NormalizeObservation, RecordEpisodeStatistics, RecordVideo

    venv = gymnasium.make_vec(CENTRAL, num_envs=3, vectorization_mode="vector_entry_point", n_drones=2,
                              max_cycles=12, render_mode="rgb_array")
    wrapped = RecordVideo(ClipAction(NormalizeObservation(RecordEpisodeStatistics(venv))), str(tmp_path / "videos"),
                          episode_trigger=lambda e: e == 0, video_length=20)
    wrapped.reset(seed=0)
    wrapped.action_space.seed(0)
    returns, seen = np.zeros(3), 0
    for _ in range(30):
        obs, rewards, terms, truncs, infos = wrapped.step(wrapped.action_space.sample() * 3)  # clipped
        assert np.isfinite(obs).all()
        returns += rewards
        if "episode" in infos:
            ended = infos["_episode"]
            np.testing.assert_allclose(infos["episode"]["r"][ended], returns[ended], rtol=1e-5)
            np.testing.assert_array_equal(infos["episode"]["l"][ended], 12)
            returns[ended] = 0.0
            seen += int(ended.sum())
        returns[terms | truncs] = 0.0
    wrapped.close()
    assert seen == 6
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_record_video_and_episode_statistics_on_the_multi_agent_vector_env(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers.vector import RecordEpisodeStatistics, RecordVideo

    base = mset_env.vector_env(n_drones=3, num_envs=4, max_cycles=10, render_mode="rgb_array",
                               reward_mode="individual")
    venv = RecordVideo(RecordEpisodeStatistics(mset_env.TeamRewards(base)), str(tmp_path / "videos"),
                       episode_trigger=lambda e: e == 0, record_first_only=True)
    venv.reset(seed=1)
    venv.action_space.seed(1)
    for t in range(11):
        obs, rewards, terms, truncs, infos = venv.step(venv.action_space.sample())
        assert rewards.shape == (4,)
        if t == 9:
            np.testing.assert_allclose(infos["episode"]["r"], base.team_return, rtol=1e-9)
    venv.close()
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == 1


def test_vec_video_recorder_films_the_drone_slot_vec_env(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("moviepy")
    from stable_baselines3.common.vec_env import VecMonitor, VecVideoRecorder

    from mset_env.sim.core import make_settings
    from mset_env.train.sb3 import DroneSlotVecEnv

    slots = DroneSlotVecEnv([make_settings("test", n_drones=n, max_cycles=15) for n in (2, 3)], 2,
                            render_mode="rgb_array")
    recorder = VecVideoRecorder(VecMonitor(slots), str(tmp_path / "videos"), record_video_trigger=lambda s: s == 0,
                                video_length=20)
    recorder.seed(0)
    recorder.reset()
    rng = np.random.default_rng(0)
    for _ in range(25):
        recorder.step(rng.uniform(-1, 1, (slots.num_envs, 2)))
    frame = slots.render()
    assert frame.shape[1] == 2 * slots.get_images()[0].shape[1]  # one world of each size side by side
    recorder.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


@pytest.mark.parametrize("mode", [pytest.param("SameStep", marks=pytest.mark.slow), "Disabled"])
def test_torchrl_gym_wrapper_over_make_vec_passes_check_env_specs(mode):
    torchrl_gym = pytest.importorskip("torchrl.envs.libs.gym")
    from torchrl.envs.utils import check_env_specs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchRL's notes on versions
        for action_mode in ("velocity", "waypoint"):
            env = torchrl_gym.GymWrapper(gymnasium.make_vec(CENTRAL, num_envs=3, vectorization_mode="vector_entry_point",
                                                            n_drones=2, max_cycles=10, action_mode=action_mode,
                                                            autoreset_mode=mode))
            check_env_specs(env)
            td = env.rollout(35, break_when_any_done=False)
            assert td.batch_size == (3, 35)
            assert int(td["next", "done"].sum()) >= 6
            assert np.isfinite(td["next", "reward"].numpy()).all()


def test_every_info_is_free_of_nan_from_reset_on():
    for n in (1, 2):
        env = mset_env.parallel_env(n_drones=n, max_cycles=5)
        _, infos = env.reset(seed=0)
        assert ("min_separation_m" in infos["drone_0"]) == (n > 1)
        for _ in range(5):
            *_, infos = env.step(dict.fromkeys(env.agents, np.zeros(2)))
        for info in infos.values():
            assert all(not (isinstance(v, float) and math.isnan(v)) for v in info.values())
        assert ("min_separation_m" in infos["drone_0"]) == (n > 1)
    central = gymnasium.make(CENTRAL, n_drones=1, max_cycles=3)
    central.reset(seed=0)
    for _ in range(3):
        info = central.step(central.action_space.sample())[4]
    assert "mismatch_pct" in info and "min_separation_m" not in info
    assert not any(isinstance(v, float) and math.isnan(v) for v in info.values())


def _seed_tests(env_id: str, action_mode: str) -> None:
    from pettingzoo.test import parallel_api_test, parallel_seed_test, seed_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(pettingzoo.make("parallel", env_id, action_mode=action_mode), num_cycles=50)
        parallel_seed_test(lambda: pettingzoo.make("parallel", env_id, action_mode=action_mode))
        seed_test(lambda: pettingzoo.make("aec", env_id, action_mode=action_mode))


@pytest.mark.slow
@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
def test_pettingzoo_seed_tests_pass_on_the_testbed_id(action_mode):
    _seed_tests("mset/Testbed-v2", action_mode)


@pytest.mark.slow
@pytest.mark.parametrize("action_mode", ["velocity", "waypoint"])
@pytest.mark.parametrize("env_id", [i for i in mset_env.pettingzoo_ids() if i != "mset/Testbed-v2"])
def test_pettingzoo_seed_tests_pass_on_every_id(env_id, action_mode):
    _seed_tests(env_id, action_mode)
