"""No file the package writes in a user's folder is written through a link planted at its name:
logs written line by line refuse the link (one line, exit status 2, before anything flies), whole
files replace it; the link's target is never touched."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mset_env.baselines.epos_io import read_goal, read_plans, write_goal, write_plans
from mset_env.baselines.execution import Waypoint
from mset_env.baselines.planned import load_mset_plan_file, write_mset_plan_file
from mset_env.cli import main

PRECIOUS = "someone else's file\n"


def planted_link(path, tmp_path):
    """Make ``path`` a symbolic link to a file outside its folder; returns that file."""
    target = tmp_path / "elsewhere" / f"target-of-{path.name}"
    target.parent.mkdir(exist_ok=True)
    target.write_text(PRECIOUS)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(target)
    return target


def replaced(path, target) -> bool:
    """``path`` is now a file of its own and ``target`` is as it was."""
    return path.is_file() and not path.is_symlink() and target.read_text() == PRECIOUS


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory):
    """A recorded one-drone EPOS testbed mission."""
    path = tmp_path_factory.mktemp("trace") / "one.json"
    assert main(["run", "--drones", "1", "--policy", "epos", "--record", str(path), "--json"]) == 0
    return path


@pytest.mark.parametrize("name", ["events.csv", "telemetry.csv"])
@pytest.mark.parametrize("overwrite", [[], ["--overwrite-log"]])
def test_mset_fly_never_logs_through_a_planted_link(trace_file, tmp_path, capsys, name, overwrite):
    log = tmp_path / "log"
    other = log / ({"events.csv", "telemetry.csv"} - {name}).pop()
    target = planted_link(log / name, tmp_path)
    other.write_text(earlier := "an earlier flight's log\n")
    assert main(["fly", str(trace_file), "--log", str(log), *overwrite]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    if overwrite:
        assert err == (f"mset fly: cannot write the log folder {log} (a symbolic link, which is never written "
                       f"through: {log / name}); nothing flew\n")
    else:
        assert f"mset fly: the log folder {log} is not empty" in err
    assert target.read_text() == PRECIOUS and (log / name).is_symlink()
    assert other.read_text() == earlier  # the refused flight emptied neither log


def test_mset_run_replaces_links_at_its_trace_and_animation(tmp_path, capsys):
    trace, gif = tmp_path / "out" / "trace.json", tmp_path / "out" / "run.gif"
    targets = [planted_link(trace, tmp_path), planted_link(gif, tmp_path)]
    assert main(["run", "--drones", "1", "--policy", "random", "--max-cycles", "10", "--record", str(trace),
                 "--render", str(gif)]) == 0
    assert replaced(trace, targets[0]) and replaced(gif, targets[1])
    assert json.loads(trace.read_text())["format"] == "mset-trace/1" and gif.read_bytes().startswith(b"GIF8")


def test_a_special_file_at_an_output_name_is_refused_not_replaced(tmp_path, capsys):
    """A pipe (as a device such as /dev/null given for an output) stays what it is: nothing is
    renamed over it; one line, exit status 2."""
    import os
    import stat

    pipe = tmp_path / "trace.json"
    os.mkfifo(pipe)
    assert main(["run", "--drones", "1", "--policy", "random", "--max-cycles", "5", "--record", str(pipe)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a regular file, but a pipe, which is never replaced" in err, err
    assert stat.S_ISFIFO(os.lstat(pipe).st_mode)
    assert not [p for p in tmp_path.iterdir() if p.name != "trace.json"]  # no temporary left behind


def test_mset_epos_replaces_links_at_its_outputs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    data = tmp_path / "datasets" / "mine"
    data.mkdir(parents=True)
    for i in range(3):
        write_plans(data / f"agent_{i}.plans", np.eye(3) * (i + 1), [0.1, 0.2, 0.3])
    (tmp_path / "epos.properties").write_text("dataset=mine\nnumIterations=3\n")
    names = ["global-cost.csv", "local-cost.csv", "unfairness.csv", "global-complex-cost.csv", "selected-plans.csv",
             "global-response.csv", "termination.csv", "agents-position.csv", "indexes-histogram.csv"]
    targets = {name: planted_link(tmp_path / "out" / name, tmp_path) for name in names}
    assert main(["epos", "epos.properties", "--out", "out"]) == 0
    assert all(replaced(tmp_path / "out" / name, target) for name, target in targets.items())
    assert (tmp_path / "out" / "termination.csv").read_text().startswith("Run,Terminal Iteration\n")


def test_plan_goal_and_waypoint_files_replace_a_planted_link(tmp_path):
    plans, goal, waypoints = tmp_path / "agent_0.plans", tmp_path / "goal.target", tmp_path / "plan.txt"
    targets = [planted_link(p, tmp_path) for p in (plans, goal, waypoints)]
    write_plans(plans, np.ones((2, 3)))
    write_goal(goal, [1.0, 2.0])
    home = Waypoint((0.0, 0.0), 1.0)
    write_mset_plan_file(waypoints, [[home, Waypoint((0.5, 0.5), 2.0), home]])
    assert all(replaced(p, t) for p, t in zip((plans, goal, waypoints), targets))
    assert read_plans(plans)[0].shape == (2, 3) and read_goal(goal).tolist() == [1.0, 2.0]
    assert [w.hover_s for w in load_mset_plan_file(waypoints)[0]] == [1.0, 2.0, 1.0]


def test_sb3_progress_log_refuses_a_planted_link_and_keeps_sb3s_layout(tmp_path):
    pytest.importorskip("stable_baselines3")
    from mset_env.train.sb3 import ProgressCSV

    link = tmp_path / "logs" / "progress.csv"
    target = planted_link(link, tmp_path)
    with pytest.raises(OSError, match="a symbolic link, which is never written through"):
        ProgressCSV(link)
    assert target.read_text() == PRECIOUS
    path = tmp_path / "progress.csv"
    log = ProgressCSV(path)
    log.write({"a": 1}, {"a": None})
    log.write({"a": 2, "b": "x"}, {"a": None, "b": None})  # a new key: SB3 rewrites the header
    log.write({"a": 3}, {"a": None})
    log.close()
    assert path.read_text() == 'a,b\n1,\n2,"x"\n3,\n'


def test_rllib_training_refuses_an_existing_checkpoint_before_it_starts(tmp_path, capsys):
    out = tmp_path / "rl"
    target = planted_link(out / "checkpoint", tmp_path)
    assert main(["train", "rllib", "--iterations", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out / 'checkpoint'} already exists" in err
    assert target.read_text() == PRECIOUS and not (out / "progress.csv").exists()


@pytest.mark.slow
def test_sb3_training_writes_no_output_through_a_planted_link(tmp_path, capsys):
    out = tmp_path / "run"
    run = ["train", "sb3", "--drones", "1", "--worlds-per-size", "1", "--timesteps", "128", "--max-cycles", "20",
           "--checkpoint-every", "128", "--out", str(out)]
    for folder in ("logs", "checkpoints"):  # a folder the training makes is never a planted link
        elsewhere = tmp_path / f"elsewhere-{folder}"
        elsewhere.mkdir()
        out.mkdir(exist_ok=True)
        (out / folder).symlink_to(elsewhere, target_is_directory=True)
        assert main(run) == 2
        err = capsys.readouterr().err
        assert f"{out / folder}: a symbolic link, which is never written through" in err, err
        assert not list(elsewhere.iterdir())
        shutil.rmtree(out)
    target = planted_link(out / "logs" / "progress.csv", tmp_path)
    assert main(run) == 2
    assert "a symbolic link, which is never written through" in capsys.readouterr().err
    assert target.read_text() == PRECIOUS
    (out / "logs" / "progress.csv").unlink()
    targets = [planted_link(out / name, tmp_path) for name in ("model.npz", "model.json",
                                                               "checkpoints/ppo_128_steps.zip")]
    assert main(run) == 0
    assert all(replaced(out / name, t) for name, t in zip(("model.npz", "model.json",
                                                             "checkpoints/ppo_128_steps.zip"), targets))
