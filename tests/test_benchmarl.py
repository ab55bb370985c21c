"""The BenchMARL task and the batched TorchRL env under it (the benchmarl extra; skipped without it).

CI runs this file in its own environment (BenchMARL 1.5 needs TorchRL < 0.12): see ``.ci/run``.
"""

from __future__ import annotations

import csv
import importlib
import json
import pkgutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

pytest.importorskip("benchmarl")
torch = pytest.importorskip("torch")

from benchmarl.algorithms import IppoConfig, MappoConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models import MlpConfig  # noqa: E402

from mset_env.cli import main  # noqa: E402
from mset_env.train.benchmarl_task import MsetTask, MsetTaskClass  # noqa: E402

# A few iterations of a few hundred frames: enough to see every part run, not to learn.
TINY = {"max_n_iters": 2, "on_policy_collected_frames_per_batch": 120, "on_policy_n_envs_per_worker": 4,
        "on_policy_n_minibatch_iters": 1, "on_policy_minibatch_size": 60, "evaluation_interval": 120,
        "evaluation_episodes": 2, "loggers": ["csv"], "prefer_continuous_actions": False, "render": False,
        "checkpoint_at_end": True}
TINY_OVERRIDES = [f"experiment.{k}={'[csv]' if k == 'loggers' else str(v).lower() if isinstance(v, bool) else v}"
                  for k, v in TINY.items()] + ["task.max_cycles=30"]


def tiny_experiment(algorithm, folder: Path, seed: int = 0) -> Experiment:
    config = ExperimentConfig.get_from_yaml()
    for key, value in TINY.items():
        setattr(config, key, value)
    config.save_folder = str(folder)
    folder.mkdir(parents=True, exist_ok=True)
    task = MsetTask.TESTBED.get_from_yaml()
    task.config["max_cycles"] = 30
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Experiment(task=task, algorithm_config=algorithm.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
                          critic_model_config=MlpConfig.get_from_yaml(), seed=seed, config=config)


def scalars(folder: Path, name: str) -> list[list[str]]:
    (path,) = folder.rglob(f"scalars/{name}.csv")
    return list(csv.reader(path.open()))


def test_the_task_config_is_checked():
    task = MsetTask.TESTBED.get_from_yaml()
    assert isinstance(task, MsetTaskClass) and task.config["mission"] == "testbed" and task.config["n_drones"] == 4
    assert MsetTask.SWARM.get_from_yaml().config["env"]["observation"] == "local"
    good = dict(task.config)
    with pytest.raises(ValueError, match="unknown keys \\['drones'\\]"):
        MsetTask.TESTBED.get_task({**good, "drones": 3})
    with pytest.raises(ValueError, match="overlap the seeds 1000..1999 kept for judging"):
        MsetTask.TESTBED.get_task({**good, "mission_seeds": [900, 1100]})
    with pytest.raises(ValueError, match="mission_seeds must be \\[lo, hi\\]"):
        MsetTask.TESTBED.get_task({**good, "mission_seeds": [5]})
    with pytest.raises(ValueError, match="n_drones must be an integer >= 1, got 0"):
        MsetTask.TESTBED.get_task({**good, "n_drones": 0})
    with pytest.raises(ValueError, match="max_cycles must be an integer >= 1, got None"):
        MsetTask.TESTBED.get_task({**good, "max_cycles": None})
    with pytest.raises(ValueError, match="unknown keys \\['drones'\\] and no \\['n_drones'\\]"):
        MsetTask.TESTBED.get_task({**{k: v for k, v in good.items() if k != "n_drones"}, "drones": 3})
    for env in ({"mission_seed": 1005}, {"resample_mission": True, "mission_seeds": [1000, 1040]}, {"max_cycles": 5}):
        with pytest.raises(ValueError, match="env may not set"):
            MsetTask.TESTBED.get_task({**good, "env": {**good["env"], **env}})
    with pytest.raises(TypeError, match="unexpected keyword argument 'bogus'"):
        MsetTask.TESTBED.get_task({**good, "env": {"bogus": 1}}).get_env_fun(2, False, 0, "cpu")


@pytest.mark.parametrize("algorithm", [MappoConfig, IppoConfig], ids=["mappo", "ippo"])
def test_mappo_and_ippo_train_a_few_iterations_on_the_testbed(algorithm, tmp_path):
    experiment = tiny_experiment(algorithm, tmp_path)
    critic_keys = experiment.algorithm.get_critic("drone").in_keys
    # MAPPO's critic is centralised on the swarm's state; IPPO's sees each drone's own observation
    assert critic_keys == (["state"] if algorithm is MappoConfig else [("drone", "observation")])
    # landed drones are masked to one action (their decisions carry no gradient)
    assert experiment.action_mask_spec["drone", "action_mask"].shape == (4, 8)
    experiment.run()
    assert experiment.n_iters_performed == 2 and experiment.total_frames == 240
    for name in ("mset_mismatch_pct", "mset_risk_ratio", "eval_reward_episode_reward_mean",
                 "collection_drone_info_cost"):
        assert scalars(tmp_path, name), name
    (checkpoint,) = tmp_path.rglob("checkpoint_*.pt")
    # the trained actor flies in mset run and mset bench as a weights-only model, in its own settings
    model = tmp_path / "exported"
    assert main(["export-model", str(checkpoint), str(model), "--trust-model"]) == 0
    meta = json.loads((tmp_path / "exported.json").read_text())
    assert meta["framework"] == "benchmarl" and meta["algorithm"] == algorithm.__name__[:-6].upper()
    assert meta["env"]["n_drones"] == [4] and meta["env"]["max_cycles"] == 30 and meta["training"]["frames"] == 240
    assert main(["run", "--policy", f"{model}.npz", "--drones", "4", "--mission-seed", "1000"]) == 0
    assert main(["run", "--policy", f"{model}.npz", "--drones", "2"]) == 2  # outside its training range
    assert main(["bench", "--methods", f"{model}.npz", "--drones", "4", "--maps", "1000-1001",
                 "--out", str(tmp_path / "bench")]) == 0


def test_the_same_seed_trains_the_same_mappo(tmp_path):
    runs = []
    for k in range(2):
        experiment = tiny_experiment(MappoConfig, tmp_path / str(k), seed=3)
        experiment.run()
        runs.append([scalars(tmp_path / str(k), name) for name in
                     ("collection_reward_reward_mean", "train_drone_loss_critic", "mset_mismatch_pct")])
    assert runs[0] == runs[1]


def test_mset_train_benchmarl_runs_hydra_and_names_bad_input(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "benchmarl", "algorithm=ippo", *TINY_OVERRIDES]) == 0
    assert list(tmp_path.rglob("scalars/mset_mismatch_pct.csv"))
    assert main(["train", "benchmarl", "ippo"]) == 2
    assert "arguments are Hydra overrides KEY=VALUE" in capsys.readouterr().err
    assert main(["train", "benchmarl", "algorithm=mappo", "task=mset/nowhere"]) != 0
    assert main(["export-model", str(tmp_path / "checkpoint_1.pt"), str(tmp_path / "m"), "--trust-model"]) == 2
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "checkpoint_1.pt").write_bytes(b"not a checkpoint")
    assert main(["export-model", str(tmp_path / "checkpoints" / "checkpoint_1.pt"), str(tmp_path / "m"),
                 "--trust-model"]) == 2
    assert "not a BenchMARL checkpoint (no config.pkl" in capsys.readouterr().err
    (tmp_path / "config.pkl").write_bytes(b"damaged")
    assert main(["export-model", str(tmp_path / "checkpoints" / "checkpoint_1.pt"), str(tmp_path / "m"),
                 "--trust-model"]) == 2
    assert "cannot load the BenchMARL checkpoint" in capsys.readouterr().err


def _plugin_visible(cwd: Path) -> bool:
    """Whether Hydra, started in ``cwd`` (as benchmarl.run below is), lists mset-env's plugin."""
    probe = "import hydra_plugins, pkgutil; print('mset_env_benchmarl' in " \
            "[m.name for m in pkgutil.iter_modules(hydra_plugins.__path__)])"
    out = subprocess.run([sys.executable, "-c", probe], cwd=cwd, capture_output=True, text=True, timeout=60)
    return out.stdout.strip() == "True"


def test_benchmarl_run_itself_finds_the_mset_tasks(tmp_path):
    if not _plugin_visible(tmp_path):
        pytest.skip("Hydra cannot list the plugins of an editable install; install non-editable "
                    "(or editable_mode=compat), as CI does")
    out = subprocess.run([sys.executable, "-m", "benchmarl.run", "algorithm=mappo", "task=mset/testbed",
                          *TINY_OVERRIDES], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert list(tmp_path.rglob("scalars/mset_mismatch_pct.csv"))
