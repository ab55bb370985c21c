"""Training for research: the cost constraint, several seeds, checkpoints that fly, resuming,
held-out evaluation, the logs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mset_env.train.constraint import Lagrangian


def test_the_multiplier_climbs_over_the_budget_and_falls_under_it_by_at_most_lr():
    lag = Lagrangian(budget=0.01, lr=2.0)
    assert lag.update() is None and lag.value == 0.0  # no episode ended: it stays
    lag.record([0.5, 1.5])  # 100 budgets over: the step is clipped to lr
    assert lag.update() == pytest.approx(1.0) and lag.value == pytest.approx(2.0)
    lag.record([0.015])  # half a budget over
    lag.update()
    assert lag.value == pytest.approx(3.0)
    lag.record([0.0, 0.0])  # under: down by lr at most, never below 0
    lag.update()
    assert lag.value == pytest.approx(1.0)
    lag.record([0.0])
    lag.update()
    assert lag.value == 0.0
    assert lag.state() == {"cost_budget": 0.01, "lagrangian_lr": 2.0, "lagrange_multiplier": 0.0}


@pytest.mark.parametrize("kwargs, message", [
    (dict(budget=0.0), "cost_budget must be a finite number > 0"),
    (dict(budget=float("nan")), "cost_budget"),
    (dict(budget=True), "cost_budget"),
    (dict(budget=0.1, lr=-1.0), "lagrangian_lr must be"),
    (dict(budget=0.1, value=-1.0), "the Lagrange multiplier must be in"),
])
def test_a_bad_constraint_is_refused_naming_the_setting(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Lagrangian(**kwargs)


sb3 = pytest.importorskip("stable_baselines3")
from mset_env.cli import main  # noqa: E402
from mset_env.train.sb3 import (EpisodeCosts, SB3Config, check_training_pool, make_vec_env,  # noqa: E402
                                train_seeds)


def _slots(max_cycles=8):
    return make_vec_env(SB3Config(n_drones=(1, 2), worlds_per_size=2, max_cycles=max_cycles, seed=0))


def test_penalised_rewards_are_the_rewards_minus_lambda_times_the_cost_and_episode_costs_are_kept():
    plain, costly = _slots(), EpisodeCosts(_slots(), Lagrangian(0.01, value=3.0))
    for venv in (plain, costly):
        venv.seed(5)
        venv.reset()
    rng = np.random.default_rng(0)
    sums = np.zeros(plain.num_envs)
    ended = []
    for _ in range(20):
        actions = rng.integers(0, plain.action_space.n, plain.num_envs)
        plain.step_async(actions)
        costly.step_async(actions)
        obs, rewards, dones, infos = plain.step_wait()
        obs2, rewards2, dones2, infos2 = costly.step_wait()
        cost = np.array([i["cost"] for i in infos])
        np.testing.assert_array_equal(obs, obs2)
        np.testing.assert_array_equal(rewards2, (rewards - 3.0 * cost).astype(np.float32))
        sums += cost
        ended.extend(sums[dones].tolist())
        sums[dones] = 0.0
    assert ended and costly.ended_costs == pytest.approx(ended)
    assert costly.constraint.episode_costs == pytest.approx(ended)
    # Without a constraint the rewards pass through untouched (the recipe's models stay the same).
    bare = EpisodeCosts(_slots())
    bare.seed(5)
    bare.reset()
    plain.seed(5)
    plain.reset()
    for _ in range(3):
        actions = rng.integers(0, plain.action_space.n, plain.num_envs)
        plain.step_async(actions)
        bare.step_async(actions)
        assert plain.step_wait()[1].tobytes() == bare.step_wait()[1].tobytes()
    for venv in (plain, costly, bare):
        venv.close()


@pytest.mark.parametrize("pool, kept", [((900, 1100), "1000..1999"), ((0, 2005), "1000..1999"),
                                        ((2000, 3000), "2000..2009")])
def test_a_training_pool_may_not_hold_the_judged_or_the_held_out_maps(pool, kept):
    with pytest.raises(ValueError, match=f"overlap the seeds {kept}"):
        check_training_pool(SB3Config(mission_seeds=pool))
    with pytest.raises(ValueError, match="overlap the seeds 1000..1999"):
        check_training_pool(SB3Config(mission_seeds=None, mission_seed=1003))
    check_training_pool(SB3Config(mission_seeds=(2010, 5000)))


def test_seeds_must_be_distinct_and_not_negative(tmp_path):
    for seeds in ([], [1, 1], [-2]):
        with pytest.raises(ValueError):
            train_seeds(SB3Config(timesteps=10), seeds, tmp_path)


def _log(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


TINY = ["--drones", "2", "--timesteps", "1024", "--worlds-per-size", "2", "--max-cycles", "12"]


@pytest.mark.slow
def test_seeds_budget_checkpoints_evaluation_resume_and_tensorboard_from_the_command_line(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    out = tmp_path / "runs"
    assert main(["train", "sb3", *TINY, "--cost-budget", "0.001", "--lagrangian-lr", "0.5",
                 "--checkpoint-every", "512", "--eval-every", "512", "--seeds", "0", "1", "--log", "tensorboard",
                 "--reward-weight", "risk=4", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "training: 1024/1024 timesteps (100%)" in err and " left" in err  # plain lines off a terminal
    weights = {}
    for seed in (0, 1):
        run = out / f"seed-{seed}"
        meta = json.loads((run / "model.json").read_text())
        assert meta["training"]["seed"] == seed and meta["training"]["cost_budget"] == 0.001
        assert meta["training"]["env_kwargs"]["reward_weights"] == {"risk": 4}
        assert "lagrange_multiplier" in meta["training"]
        rows = _log(run / "logs" / "progress.csv")
        for key in ("rollout/cost", "rollout/mismatch_pct", "rollout/risk_ratio", "rollout/completed",
                    "train/lagrange_multiplier", "eval/mismatch_pct", "eval/risk_ratio", "eval/risk_events"):
            assert any(r.get(key) for r in rows), key
        assert list((run / "logs").glob("events.out.tfevents.*"))
        names = {p.name for p in (run / "checkpoints").iterdir()}
        assert {"config.json", "ppo_512_steps.json", "ppo_512_steps.npz", "ppo_512_steps.zip"} <= names
        with np.load(run / "model.npz") as data:
            weights[seed] = {k: data[k] for k in data.files}
    assert any(not np.array_equal(weights[0][k], weights[1][k]) for k in weights[0])

    # A checkpoint flies like a final model, weights-only or as the SB3 zip with its settings.
    run = out / "seed-0"
    capsys.readouterr()
    assert main(["run", "--policy", str(run / "checkpoints" / "ppo_512_steps.npz"), "--drones", "2",
                 "--max-cycles", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["duration_s"] == pytest.approx(5.0)
    assert main(["run", "--policy", str(run / "checkpoints" / "ppo_512_steps.zip"), "--trust-model", "--drones", "2",
                 "--max-cycles", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["duration_s"] == pytest.approx(5.0)
    assert main(["export-model", str(run / "checkpoints" / "ppo_512_steps.zip"), str(tmp_path / "exported"),
                 "--trust-model"]) == 0
    assert json.loads((tmp_path / "exported.json").read_text())["env"]["action_repeat"] == 10
    assert main(["bench", "--methods", str(run / "checkpoints" / "ppo_512_steps.npz"), "--drones", "2",
                 "--maps", "1000-1001", "--max-cycles", "5", "--workers", "1", "--out", str(tmp_path / "bench")]) == 0

    # Resuming continues from the newest checkpoint up to the new total, its log kept.
    before = len(_log(run / "logs" / "progress.csv"))
    assert main(["train", "sb3", *TINY[:2], "--timesteps", "2048", *TINY[4:], "--cost-budget", "0.001",
                 "--checkpoint-every", "512", "--seed", "0", "--reward-weight", "risk=4", "--resume",
                 "--out", str(run)]) == 0
    meta = json.loads((run / "model.json").read_text())
    assert meta["training"]["resumed_from"].startswith("ppo_") and meta["training"]["timesteps"] == 2048
    rows = _log(run / "logs" / "progress.csv")
    assert len(rows) > before and int(float(rows[-1]["time/total_timesteps"])) >= 2048
    # Nothing to resume from is a clear error.
    assert main(["train", "sb3", *TINY, "--resume", "--out", str(tmp_path / "empty")]) == 2
    assert "no checkpoint to resume from" in capsys.readouterr().err


def test_a_model_refuses_drone_counts_and_missions_outside_its_training_unless_told_to_insist(capsys):
    import warnings

    import mset_env
    from mset_env import bench
    from mset_env.policies.policy import OutsideTrainingWarning, make_policy, run_episode

    assert main(["run", "--policy", "ppo-testbed", "--drones", "6"]) == 2
    assert "it was trained with 1-4 drones, this env has 6" in capsys.readouterr().err
    assert main(["run", "--policy", "ppo-testbed", "--drones", "4", "--mission", "grid2x3"]) == 2
    assert "trained on 'testbed' missions, this env flies 'grid2x3-random'" in capsys.readouterr().err
    with pytest.warns(OutsideTrainingWarning, match="trained with 1-4 drones, this env has 5"):
        assert main(["run", "--policy", "ppo-testbed", "--drones", "5", "--max-cycles", "3", "--insist"]) == 0
    # Inside the range nothing is said, whatever the map.
    policy = make_policy("ppo-testbed")
    env = mset_env.parallel_env("testbed", n_drones=3, mission_seed=1003, action_mode="waypoint", max_cycles=3,
                                action_repeat=10, task="mission", waypoint_control="safe")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run_episode(env, policy, seed=0)
    config = bench.SweepConfig(methods=("ppo-testbed",), drones=(2, 6), maps=bench.parse_maps("1000-1000"))
    with pytest.raises(ValueError, match="this env has 6"):
        bench.check_config(config)
    bench.check_config(bench.SweepConfig(methods=("ppo-testbed",), drones=(1, 4), maps=bench.parse_maps("1000-1000")))
    with pytest.warns(OutsideTrainingWarning):
        bench.check_config(config, insist=True)


def test_intervals_across_training_seeds_and_maps_are_seeded_and_cover_the_mean():
    from mset_env import bench

    rows = []
    rng = np.random.default_rng(1)
    for seed in (0, 1, 2):
        for k in range(10):
            rows.append({"mission": "testbed", "method": f"runs/safe/seed-{seed}/model.npz", "n_drones": 2,
                         "mismatch_pct": 20.0 + seed + rng.normal(), "risk_ratio": 0.001 * seed,
                         "risk_events_total": int(k == 0 and seed == 2), "contacts": 0, "completed": True})
        rows.append({"mission": "testbed", "method": "epos-pf", "n_drones": 2, "mismatch_pct": 40.0, "risk_ratio": 0.0,
                     "risk_events_total": 0, "contacts": 0, "completed": True})
    table = bench.interval_rows(rows)
    assert len(table) == 1 and table[0][:5] == ["testbed", "runs/safe", "2", "3", "30"]
    mean, low, high = bench.seed_interval([np.array([r["mismatch_pct"] for r in rows
                                                     if r["method"] == f"runs/safe/seed-{s}/model.npz"])
                                           for s in (0, 1, 2)])
    assert low < mean < high and table[0][5] == f"{mean:.1f} [{low:.1f}, {high:.1f}]"
    assert table[0][7].startswith("3% [")  # one mission of 30 had a risk event
    assert bench.interval_rows(rows) == table  # seeded: the same runs, the same intervals
    assert bench.interval_rows([r for r in rows if r["method"] == "epos-pf"]) == []


def test_a_folder_of_seeds_names_each_seed_model(tmp_path):
    from mset_env import bench

    for seed in (2, 0, 10):
        (tmp_path / f"seed-{seed}").mkdir()
        (tmp_path / f"seed-{seed}" / "model.npz").write_bytes(b"")
        (tmp_path / f"seed-{seed}" / "model.json").write_text("{}")
    assert bench.seed_models(str(tmp_path)) == [str(tmp_path / f"seed-{s}" / "model.npz") for s in (0, 2, 10)]
    assert bench.seed_models("epos-pf") == ["epos-pf"]
    assert bench.seed_group(str(tmp_path / "seed-2" / "model.npz")) == (str(tmp_path), 2)


def test_one_policy_trains_on_several_missions_in_the_size_free_observation(tmp_path, capsys):
    local = {**SB3Config().env_kwargs, "observation": "local"}
    config = SB3Config(missions=(("testbed", (1, 2)), ("mset-random3x3", (3,))), worlds_per_size=1, max_cycles=6,
                       env_kwargs=local, timesteps=300)
    assert config.pairs() == [("testbed", (1, 2)), ("mset-random3x3", (3,))] and config.drone_counts() == (1, 2, 3)
    venv = make_vec_env(config)
    assert venv.num_envs == 1 + 2 + 3 and venv.reset().shape == (6, 11 + 7 * 9 + 6 * 4)
    venv.close()
    with pytest.raises(ValueError, match="must share the action space.*observation='local'"):
        make_vec_env(SB3Config(missions=(("testbed", (1,)), ("grid3x3", (1,))), worlds_per_size=1))
    with pytest.raises(ValueError, match="each of missions must be"):
        SB3Config(missions=("testbed",)).pairs()
    assert main(["train", "sb3", "--train-on", "testbed:1-2", "mset-random3x3:3", "--env", "observation=local",
                 "--timesteps", "300", "--worlds-per-size", "1", "--max-cycles", "6", "--no-progress",
                 "--out", str(tmp_path / "m")]) == 0
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["env"]["mission"] == ["testbed", "mset-random3x3"] and meta["env"]["n_drones"] == [1, 2, 3]
    capsys.readouterr()
    model = str(tmp_path / "m" / "model.npz")
    for mission, n in (("mset-random3x3", 3), ("testbed", 1)):  # one model, two sizes of map
        assert main(["run", "--policy", model, "--mission", mission, "--drones", str(n), "--max-cycles", "2"]) == 0
    assert main(["run", "--policy", model, "--mission", "mset-random4x4", "--drones", "2", "--max-cycles", "2"]) == 2
    assert "trained on 'mset-random3x3' and 'testbed' missions" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # not MISSION:COUNTS
        main(["train", "sb3", "--train-on", "testbed", "--out", str(tmp_path / "x")])
    assert "is not MISSION:COUNTS" in capsys.readouterr().err


def test_the_shipped_safe_model_is_weights_only_and_flies_the_whole_mission():
    from mset_env.policies.policy import make_policy, run_episode

    import mset_env

    policy = make_policy("ppo-testbed-safe")  # no trust flag: weights-only
    training = policy.network.meta["training"]
    assert training["cost_budget"] == 0.002 and training["timesteps"] == 4_000_000 and training["seed"] == 0
    assert policy.flies_in["action_mode"] == "waypoint" and policy.flies_in["task"] == "mission"
    env = mset_env.parallel_env("testbed", n_drones=2, mission_seed=1001, action_mode="waypoint", action_repeat=10,
                                task="mission", waypoint_control="safe", reward_mode="individual")
    report = run_episode(env, policy, seed=1001)
    assert report.completed and report.contacts == 0


def test_mset_bench_refuses_a_model_outside_its_range_before_any_run_and_insists_when_told(tmp_path, capsys):
    from mset_env.policies.policy import OutsideTrainingWarning

    args = ["bench", "--methods", "ppo-testbed", "--drones", "5", "--maps", "1000-1000", "--max-cycles", "2",
            "--workers", "1"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 2
    assert "trained with 1-4 drones, this env has 5" in capsys.readouterr().err
    assert not (tmp_path / "a" / "runs.jsonl").exists()
    with pytest.warns(OutsideTrainingWarning):
        assert main([*args, "--insist", "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "b" / "runs.jsonl").read_text().count("\n") == 1


def test_the_shipped_swarm_model_flies_every_trained_map_size_with_one_network():
    from mset_env.policies.policy import make_policy, run_episode

    import mset_env

    policy = make_policy("ppo-swarm")
    assert policy.flies_in["observation"] == "local"
    assert policy.network.env["mission"] == ["testbed", "mset-random2x3", "mset-random3x3", "mset-random4x4"]
    for mission, n in (("testbed", 2), ("mset-random4x4", 16)):
        env = mset_env.parallel_env(mission, n_drones=n, mission_seed=1002, action_mode="waypoint",
                                    action_repeat=10, task="mission", waypoint_control="safe",
                                    reward_mode="individual", observation="local")
        report = run_episode(env, policy, seed=1002)
        assert report.completed and report.contacts == 0, mission
    with pytest.raises(ValueError, match="outside the model's training range"):
        policy.reset(mset_env.parallel_env("grid5x5", n_drones=4, action_mode="waypoint", action_repeat=10,
                                           task="mission", waypoint_control="safe", observation="local"))


def test_bad_training_options_are_one_line_naming_them(tmp_path, capsys):
    assert main(["train", "sb3", "--env", "bogus=1", "--timesteps", "10", "--out", str(tmp_path / "a")]) == 2
    assert "'bogus' is no env setting" in capsys.readouterr().err
    assert main(["train", "sb3", "--reward-weight", "riskk=1", "--timesteps", "10", "--out", str(tmp_path / "b")]) == 2
    assert "unknown reward weight 'riskk' (did you mean 'risk'?)" in capsys.readouterr().err
    for bad in (["--cost-budget", "-1"], ["--cost-budget", "nan"], ["--train-on", "testbed:0-2"]):
        with pytest.raises(SystemExit):
            main(["train", "sb3", *bad, "--out", str(tmp_path / "c")])
        assert "error: argument" in capsys.readouterr().err


def test_each_drone_count_can_have_its_own_number_of_worlds(tmp_path):
    venv = make_vec_env(SB3Config(n_drones=(1, 2), worlds_per_size={1: 3, 2: 1}, max_cycles=4))
    assert venv.num_envs == 3 * 1 + 1 * 2 and venv.venv.slots == [slice(0, 3), slice(3, 5)]
    venv.close()
    with pytest.raises(ValueError, match="no number of worlds for 2 drones"):
        make_vec_env(SB3Config(n_drones=(1, 2), worlds_per_size={1: 3}))
    with pytest.raises(ValueError, match="worlds_per_size must be an integer >= 1 or a mapping"):
        make_vec_env(SB3Config(n_drones=(1, 2), worlds_per_size={1: 0, 2: 1}))
    assert main(["train", "sb3", "--drones", "1", "2", "--worlds-per-size", "1:2", "2:1", "--timesteps", "64",
                 "--max-cycles", "4", "--no-progress", "--out", str(tmp_path / "w")]) == 0
    record = json.loads((tmp_path / "w" / "model.json").read_text())
    assert record["training"]["worlds_per_size"] == {"1": 2, "2": 1}
    for bad in (["1:2", "3"], ["1:x"], ["0"]):
        with pytest.raises(SystemExit):
            main(["train", "sb3", "--worlds-per-size", *bad, "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()


def test_mset_train_benchmarl_without_benchmarl_says_how_to_install_it(capsys):
    import importlib.util

    if importlib.util.find_spec("benchmarl") is not None:
        pytest.skip("benchmarl is installed here (tests/test_benchmarl.py covers it)")
    assert main(["train", "benchmarl", "algorithm=mappo"]) == 2
    assert "install the benchmarl extra in its own environment" in capsys.readouterr().err
