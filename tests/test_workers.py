"""Vector envs sharded over worker processes: the same bytes for every number of workers, a dead
worker raises in the parent, and no process outlives its env or its parent."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import mset_env
from mset_env.envs.workers import WorkerError, shard_bounds


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie not yet reaped counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _run(venv, mode: str, steps: int, seed: int) -> list[bytes]:
    """Everything the env returns, step by step, as bytes (infos and reports pickled)."""
    b, n = venv.num_envs, venv.n_drones
    rng = np.random.default_rng(seed)
    out = [pickle.dumps(venv.reset(seed=seed))]
    n_actions = venv.settings.mission.n_cells + 2
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (b, n, 2)) if mode == "velocity" else rng.integers(0, n_actions, (b, n))
        obs, rewards, terms, truncs, infos = venv.step(actions)
        out.append(obs.tobytes() + rewards.tobytes() + terms.tobytes() + truncs.tobytes() + pickle.dumps(infos))
    reports = json.dumps([venv.report(i).to_dict() for i in range(b)])  # exact: floats as their repr
    out.append(reports.encode() + venv.state().tobytes() + venv.team_return.tobytes())
    return out


def _same_bytes(mode: str, steps: int, counts: tuple[int, ...]) -> None:
    kwargs = dict(n_drones=3, num_envs=12, action_mode=mode, max_cycles=60)
    if mode == "waypoint":
        kwargs["action_repeat"] = 2
    runs = {}
    for workers in (1, *counts):
        venv = mset_env.vector_env(num_workers=workers, **kwargs)
        runs[workers] = _run(venv, mode, steps, seed=21)
        venv.close()
    assert len(runs[1]) == steps + 2
    for workers in counts:
        for t, (a, b) in enumerate(zip(runs[1], runs[workers])):
            assert a == b, f"{workers} workers differ at step {t}"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["velocity", "waypoint"])
def test_one_two_and_three_workers_give_the_same_bytes_for_500_steps_with_autoresets(mode):
    _same_bytes(mode, 500, (2, 3))


@pytest.mark.parametrize("mode", ["velocity", "waypoint"])
def test_two_workers_give_the_same_bytes_across_an_autoreset(mode):
    _same_bytes(mode, 70, (2,))


def test_steps_started_over_the_socket_give_the_same_bytes(monkeypatch):
    """Where the platform has no eventfd, a step starts over the worker's socket like any command."""
    from mset_env.envs import workers

    monkeypatch.setattr(workers, "_EVENTFD", False)
    venv = mset_env.vector_env(n_drones=3, num_envs=12, max_cycles=60, num_workers=2)
    assert venv.batch._go == []  # nothing but the sockets
    _same_bytes_as_one_worker(venv, "velocity", 70)


def _same_bytes_as_one_worker(venv, mode: str, steps: int) -> None:
    one = mset_env.vector_env(num_workers=1, n_drones=venv.n_drones, num_envs=venv.num_envs, max_cycles=60)
    try:
        assert _run(venv, mode, steps, seed=21) == _run(one, mode, steps, seed=21)
    finally:
        venv.close()
        one.close()


@pytest.mark.parametrize("autoreset", [AutoresetMode.SAME_STEP, AutoresetMode.DISABLED], ids=lambda m: m.name)
def test_the_central_vector_env_with_workers_is_the_in_process_one(autoreset):
    kwargs = dict(num_envs=5, vectorization_mode="vector_entry_point", n_drones=2, max_cycles=15,
                  autoreset_mode=autoreset)
    one = gymnasium.make_vec("mset/TestbedCentral-v2", **kwargs)
    two = gymnasium.make_vec("mset/TestbedCentral-v2", num_workers=2, **kwargs)
    np.testing.assert_array_equal(one.reset(seed=2)[0], two.reset(seed=2)[0])
    one.action_space.seed(0)
    for t in range(40):
        actions = one.action_space.sample()
        a, b = one.step(actions), two.step(actions)
        assert pickle.dumps(a) == pickle.dumps(b), f"step {t}"
        done = a[2] | a[3]
        if autoreset == AutoresetMode.DISABLED and done.any():
            np.testing.assert_array_equal(one.reset(options={"reset_mask": done})[0],
                                          two.reset(options={"reset_mask": done})[0])
    two.close()


def test_rendering_and_errors_reach_across_the_workers():
    venv = mset_env.vector_env(n_drones=2, num_envs=4, num_workers=2, render_mode="rgb_array")
    local = mset_env.vector_env(n_drones=2, num_envs=4, render_mode="rgb_array")
    for env in (venv, local):
        env.reset(seed=3)
        for _ in range(4):
            env.step(np.full((4, 2, 2), 0.4))
    np.testing.assert_array_equal(venv.render()[3], local.render()[3])
    bad = np.zeros((4, 2, 2))
    bad[3, 1, 1] = np.inf
    with pytest.raises(ValueError, match="env 3, drone_1.*not finite"):
        venv.step(bad)
    with pytest.raises(IndexError):
        venv.report(4)
    assert venv.mission_start(2)["priorities"].tolist() == local.mission_start(2)["priorities"].tolist()
    venv.close()
    with pytest.raises(RuntimeError, match="closed"):
        venv.step(np.zeros((4, 2, 2)))


def test_a_killed_worker_raises_in_the_parent_within_5_s_and_no_process_is_left():
    venv = mset_env.vector_env(n_drones=2, num_envs=6, num_workers=3)
    venv.reset(seed=0)
    pids = venv.batch.pids
    assert len(pids) == 3 and all(_alive(p) for p in pids)
    venv.step(np.zeros((6, 2, 2)))
    os.kill(pids[1], signal.SIGKILL)
    start = time.monotonic()
    with pytest.raises(WorkerError, match=r"worker 1 \(pid \d+, envs 2\.\.3\) died during 'step'.*closed"):
        venv.step(np.zeros((6, 2, 2)))
    assert time.monotonic() - start < 5.0
    assert not any(_alive(p) for p in pids)


def test_workers_exit_when_their_parent_is_killed(tmp_path):
    script = textwrap.dedent("""
        import sys, time, numpy as np, mset_env
        venv = mset_env.vector_env(n_drones=2, num_envs=4, num_workers=2)
        venv.reset(seed=0)
        venv.step(np.zeros((4, 2, 2)))
        print(*venv.batch.pids, flush=True)
        time.sleep(60)
    """)  # no __main__ guard: the workers never run the user's script
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 5.0
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids)


def test_closing_frees_the_workers_and_the_shared_memory():
    venv = mset_env.vector_env(n_drones=2, num_envs=3, num_workers=2)
    name = venv.batch._shared.shm.name
    pids = venv.batch.pids
    venv.close()
    assert not any(_alive(p) for p in pids)
    assert not os.path.exists(f"/dev/shm/{name.lstrip('/')}")


def test_shards_and_bad_worker_counts():
    assert shard_bounds(12, 3) == [(0, 4), (4, 8), (8, 12)]
    assert shard_bounds(7, 3) == [(0, 3), (3, 5), (5, 7)]
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="num_workers"):
            mset_env.vector_env(num_envs=4, num_workers=bad)
    venv = mset_env.vector_env(num_envs=2, num_workers=5)  # at most one worker per world
    assert venv.batch.num_workers == 2
    venv.close()


def _slot_envs(sizes: tuple[int, ...], max_cycles: int, seed: int):
    """The drone-slot VecEnv of 3 worlds per swarm size, in this process and over 2 workers, seeded."""
    pytest.importorskip("stable_baselines3")
    from mset_env.sim.core import make_settings
    from mset_env.train.sb3 import DroneSlotVecEnv

    settings = [make_settings("test", n_drones=n, max_cycles=max_cycles) for n in sizes]
    pair = DroneSlotVecEnv(settings, 3), DroneSlotVecEnv(settings, 3, num_workers=2)
    for venv in pair:
        venv.seed(seed)
    return pair


def test_the_drone_slot_vec_env_with_workers_is_the_in_process_one():
    one, two = _slot_envs((2, 3), max_cycles=20, seed=5)
    np.testing.assert_array_equal(one.reset(), two.reset())
    rng = np.random.default_rng(1)
    ends = 0
    for t in range(45):
        actions = rng.uniform(-1, 1, (one.num_envs, 2))
        a, b = one.step(actions), two.step(actions)
        assert pickle.dumps(a) == pickle.dumps(b), f"step {t}"
        ends += int(a[2].sum())
    assert ends >= 2 * one.num_envs
    assert two.get_attr("n", [0, 6]) == [2, 3]
    with pytest.raises(RuntimeError, match="worker processes"):
        two.env_method("set_max_cycles", 9)
    two.close()


def test_workers_run_blas_on_one_thread_unless_the_user_chose(monkeypatch):
    from mset_env.envs import workers

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    seen = {}

    class Popen:  # records the environment a worker would start with
        def __init__(self, args, env=None, **kwargs):
            seen.update(env)
            raise OSError("not started")

    monkeypatch.setattr(workers.subprocess, "Popen", Popen)
    with pytest.raises(OSError):
        workers._start_worker(((),), -1)
    assert seen["OPENBLAS_NUM_THREADS"] == "1" and seen["MKL_NUM_THREADS"] == "1"
    assert seen["OMP_NUM_THREADS"] == "3"  # the user's choice stands


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="Linux's SCHED_BATCH policy is not on this platform")
def test_workers_run_under_the_batch_policy_and_the_parent_keeps_its_own():
    # Waking a batch-policy worker does not preempt the parent, which goes on to wake the others.
    allowed = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_BATCH, "
                              "os.sched_param(0))"], capture_output=True).returncode == 0
    if not allowed:  # a sandbox that refuses the call: the workers keep the default policy
        pytest.skip("this system refuses sched_setscheduler(SCHED_BATCH)")
    parent_policy = os.sched_getscheduler(0)
    venv = mset_env.vector_env("testbed", n_drones=2, num_envs=4, num_workers=2)
    try:
        venv.reset(seed=0)
        assert [os.sched_getscheduler(p) for p in venv.batch.pids] == [os.SCHED_BATCH] * 2
        assert os.sched_getscheduler(0) == parent_policy
    finally:
        venv.close()


def test_a_refused_action_of_one_swarm_size_steps_no_world_of_any_size():
    # Every size's actions are checked before any shard is woken, so a refused step changes
    # nothing: one worker and two give the same bytes after it.
    one, two = _slot_envs((1, 2), max_cycles=5, seed=0)
    for venv in (one, two):
        venv.reset()
    rng = np.random.default_rng(0)
    for t in range(8):
        actions = rng.uniform(-1, 1, (one.num_envs, 2))
        if t == 2:
            bad = actions.copy()
            bad[-1] = np.nan  # the last slot belongs to the second size
            for venv in (one, two):
                with pytest.raises(ValueError, match="not finite"):
                    venv.step(bad)
        assert pickle.dumps(one.step(actions)) == pickle.dumps(two.step(actions)), f"step {t}"
    for venv in (one, two):
        venv.close()
        with pytest.raises(RuntimeError, match="closed"):
            venv.step(np.zeros((venv.num_envs, 2)))


def test_an_interrupted_step_closes_the_env_with_the_reason_and_stops_the_workers(monkeypatch):
    from mset_env.envs import workers

    venv = mset_env.vector_env(n_drones=2, num_envs=4, num_workers=2)
    venv.reset(seed=0)
    pids = venv.batch.pids

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(workers, "wait", interrupted)  # Ctrl-C while the parent waits for the replies
    with pytest.raises(KeyboardInterrupt):
        venv.step(np.zeros((4, 2, 2)))
    monkeypatch.undo()
    for call in (lambda: venv.reset(seed=0), lambda: venv.step(np.zeros((4, 2, 2))), venv.state):
        with pytest.raises(RuntimeError, match=r"closed \('step' was interrupted before every worker had answered\)"):
            call()
    assert not any(_alive(p) for p in pids)
    venv.close()


def test_a_dead_worker_is_reported_within_5_s_while_the_others_are_stopped():
    venv = mset_env.vector_env(n_drones=2, num_envs=6, num_workers=3)
    venv.reset(seed=0)
    pids = venv.batch.pids
    os.kill(pids[0], signal.SIGSTOP)
    os.kill(pids[1], signal.SIGSTOP)
    os.kill(pids[2], signal.SIGKILL)
    start = time.monotonic()
    with pytest.raises(WorkerError, match="worker 2"):
        venv.step(np.zeros((6, 2, 2)))
    assert time.monotonic() - start < 5.0
    assert not any(_alive(p) for p in pids)


def test_an_env_with_workers_refuses_to_be_pickled_or_copied_and_stays_usable():
    import copy

    venv = mset_env.vector_env(n_drones=2, num_envs=4, num_workers=2)
    venv.reset(seed=0)
    for attempt in (pickle.dumps, copy.deepcopy):
        with pytest.raises(TypeError, match="worker processes cannot be pickled or copied.*num_workers=1"):
            attempt(venv)
    venv.step(np.zeros((4, 2, 2)))
    venv.close()


def test_settings_that_do_not_reach_a_worker_are_explained_in_the_parent(tmp_path):
    # A class defined in a script's __main__ does not exist in a worker's fresh interpreter.
    script = tmp_path / "main_class.py"
    script.write_text(textwrap.dedent("""
        import dataclasses
        import mset_env

        class MyMission(mset_env.Mission):
            pass

        base = mset_env.testbed()
        mission = MyMission(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
        mset_env.vector_env(mission, num_envs=2).reset(seed=0)  # in this process: fine
        try:
            mset_env.vector_env(mission, num_envs=2, num_workers=2)
        except RuntimeError as exc:
            print(exc)
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert "could not load the env's settings (AttributeError" in out.stdout, out.stdout + out.stderr
    assert "define them in an importable module, or use num_workers=1" in out.stdout


@pytest.mark.parametrize("workers", [1, 2])
def test_a_closed_vector_env_refuses_to_step_reset_or_observe_in_process_or_over_workers(workers):
    venv = mset_env.vector_env(n_drones=2, num_envs=2, num_workers=workers)
    venv.reset(seed=0)
    venv.close()
    for call in (lambda: venv.step(np.zeros((2, 2, 2))), lambda: venv.reset(seed=0), venv.batch.observe):
        with pytest.raises(RuntimeError, match="the vector env is closed"):
            call()
