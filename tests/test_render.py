"""Rendering runs headless; frames show the world; animations are written (SPEC 4)."""

from __future__ import annotations

import numpy as np
import pytest

import mset_env
from mset_env.envs.render import Renderer, save_animation


def test_rgb_array_frames():
    env = mset_env.parallel_env(n_drones=4, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    for _ in range(30):
        env.step({a: np.array([1.0, 1.0], np.float32) for a in env.agents})
    later = env.render()
    assert later.shape == first.shape and not np.array_equal(first, later)
    env.close()


def test_sensing_progress_is_drawn():
    from conftest import open_mission

    env = mset_env.parallel_env(open_mission([(0.0, 0.0)], cells=[(0.0, 0.0)], arena=(-1, -1, 1, 1)),
                                n_drones=1, render_mode="rgb_array")
    env.reset(seed=0)
    renderer = Renderer(env.mission)
    green = np.array([120, 190, 120])
    before = np.all(renderer.frame(env.world) == green, axis=2).sum()
    for _ in range(5):
        env.step({"drone_0": np.zeros(2, np.float32)})
    after = np.all(renderer.frame(env.world) == green, axis=2).sum()
    assert before == 0 and after > 0


def test_potential_field_arrows_are_drawn():
    env = mset_env.parallel_env(n_drones=1)
    env.reset(seed=0)
    r = Renderer(env.mission)
    pts = np.array([[0.0, 0.0], [0.2, 0.2]])
    plain = r.frame(env.world)
    arrows = r.frame(env.world, arrows=[(pts, np.array([[1.0, 0.0], [0.0, 1.0]]))])
    assert (plain != arrows).any()


def test_gif_export(tmp_path):
    env = mset_env.parallel_env(n_drones=2, render_mode="rgb_array")
    env.reset(seed=0)
    frames = [env.render()]
    for _ in range(5):
        env.step({a: np.array([1.0, 0.0], np.float32) for a in env.agents})
        frames.append(env.render())
    path = save_animation(frames, tmp_path / "episode.gif")
    from PIL import Image

    with Image.open(path) as im:
        assert im.n_frames == 6
    with pytest.raises(ValueError, match="unsupported animation format"):
        save_animation(frames, tmp_path / "episode.avi")
    with pytest.raises(ValueError, match="no frames"):
        save_animation([], tmp_path / "x.gif")


def test_human_mode_runs_headless():
    pytest.importorskip("pygame")
    env = mset_env.parallel_env(n_drones=2, render_mode="human")
    env.reset(seed=0)
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    env.close()


def test_render_without_mode_warns_and_returns_none():
    env = mset_env.parallel_env(n_drones=1)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        mset_env.parallel_env(render_mode="ascii")


def test_frames_carry_a_heads_up_display_with_the_label_and_every_drone():
    from mset_env.envs.render import Hud, Renderer

    env = mset_env.parallel_env("testbed", n_drones=6, render_mode="rgb_array")
    env.reset(seed=0)
    renderer = Renderer(env.unwrapped.mission)
    plain = renderer.frame(env.unwrapped.world)
    labelled = renderer.frame(env.unwrapped.world, hud=Hud("epos-pf", 3))
    assert labelled.shape[0] == plain.shape[0] + renderer.hud_height(6) and renderer.hud_height(6) > renderer.hud_height(4)
    np.testing.assert_array_equal(labelled[:plain.shape[0]], plain)
    unlabelled = renderer.frame(env.unwrapped.world, hud=Hud())
    assert not np.array_equal(labelled, unlabelled)  # the label and the risk events are written
    env.unwrapped.render_label = "mine"
    frame = env.render()
    assert frame.shape == labelled.shape and len(np.unique(frame[plain.shape[0]:].reshape(-1, 3), axis=0)) > 6
    env.close()


def test_recordings_are_timed_by_simulated_time(tmp_path):
    from PIL import Image

    from mset_env.envs.render import Recording

    rec = Recording(speed=2.0, fps=20)  # a frame at most every 0.1 s of the mission
    frame = np.zeros((4, 4, 3), np.uint8)
    for k in range(50):  # decisions every 0.05 s: every other one is kept
        rec.add(frame + k, 0.05 * k)
    assert len(rec.frames) == 25 and rec.durations_s() == pytest.approx([0.05] * 25)
    slow = Recording(speed=2.0)
    for k in range(10):  # decisions every second: each kept, shown for half a second
        slow.add(frame, float(k))
    assert len(slow.frames) == 10 and slow.durations_s()[:9] == pytest.approx([0.5] * 9)
    path = slow.save(tmp_path / "a.gif")
    with Image.open(path) as gif:
        total = 0
        for i in range(gif.n_frames):
            gif.seek(i)
            total += gif.info["duration"]
    assert total == pytest.approx(1000 * slow.playback_s, abs=30)
    with pytest.raises(ValueError, match="playback speed"):
        Recording(speed=0)


@pytest.mark.parametrize("policy", ["ppo-testbed", pytest.param("epos-pf", marks=pytest.mark.slow)])
def test_mset_run_renders_at_least_ten_seconds_of_playback(policy, tmp_path):
    from PIL import Image

    from mset_env.cli import main

    path = tmp_path / f"{policy}.gif"
    assert main(["run", "--policy", policy, "--render", str(path)]) == 0
    with Image.open(path) as gif:
        total_ms = 0
        for i in range(gif.n_frames):
            gif.seek(i)
            total_ms += gif.info["duration"]
        assert gif.size[1] > 450  # the map and its heads-up display
    assert total_ms >= 10_000
