"""The benchmark: resumable sweeps, the same results on processes and on Ray, figures."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mset_env import bench
from mset_env.baselines.policy import RandomPolicy
from mset_env.cli import main

SMALL = bench.SweepConfig(methods=("epos", "greedy-pf"), drones=(1, 2), maps=(0, 1, 2), seeds=(0,))


def _comparable(rows):
    drop = {"wall_s"}
    return sorted(({k: v for k, v in r.items() if k not in drop} for r in rows), key=lambda r: r["key"])


def test_sweep_writes_results_provenance_and_figure(tmp_path):
    rows = bench.sweep(SMALL, tmp_path, workers=1, progress=False)
    assert len(rows) == 2 * 2 * 3
    with (tmp_path / "results.csv").open() as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == 12 and {"method", "n_drones", "map", "seed", "energy_j", "risk_ratio",
                                 "risk_events_parallel", "mismatch_rss", "completed"} <= set(table[0])
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["runs"] == 12 and prov["config"]["maps"] == [0, 1, 2] and prov["machine"]["cpus"]
    png = bench.plot_figure(rows, tmp_path / "fig.png")
    assert png.stat().st_size > 10_000
    assert "| mission | method | N |" in bench.summary_markdown(rows)


def test_a_rerun_skips_finished_runs(tmp_path):
    first = bench.sweep(SMALL, tmp_path, workers=1, progress=False, limit=5)
    assert len(first) == 5
    rows = bench.sweep(SMALL, tmp_path, workers=1, progress=False)
    assert len(rows) == 12
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 12 and len({json.loads(l)["key"] for l in lines}) == 12


def test_a_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path):
    reference = bench.sweep(SMALL, tmp_path / "ref", workers=1, progress=False)
    out = tmp_path / "killed"
    code = (f"import sys; sys.path[:0] = {sys.path!r}\n"
            "from mset_env import bench\n"
            f"cfg = bench.SweepConfig(methods={SMALL.methods!r}, drones={SMALL.drones!r}, maps={SMALL.maps!r})\n"
            f"bench.sweep(cfg, {str(out)!r}, workers=2, progress=False)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    store = out / "runs.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline:
        if store.exists() and len(store.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len([l for l in store.read_text().splitlines() if l.strip()])
    assert 3 <= partial < 12, "the sweep was interrupted midway"
    with store.open("a") as handle:
        handle.write('{"key": "epos|testbed|1|0|0", "method": "ep')  # a line cut off mid-write
    rows = bench.sweep(SMALL, out, workers=1, progress=False)
    assert _comparable(rows) == _comparable(reference)
    with (out / "results.csv").open() as handle:
        keys = [r["key"] for r in csv.DictReader(handle)]
    assert len(keys) == len(set(keys)) == 12


@pytest.mark.slow
def test_ray_runner_gives_the_process_runner_results(tmp_path):
    pytest.importorskip("ray")
    cfg = bench.SweepConfig(methods=("epos", "epos-pf"), drones=(2,), maps=(0, 1), seeds=(0,))
    local = bench.sweep(cfg, tmp_path / "local", workers=2, progress=False)
    on_ray = bench.sweep(cfg, tmp_path / "ray", use_ray=True, progress=False)
    assert _comparable(local) == _comparable(on_ray)


def test_bench_cli_options_and_errors(tmp_path, capsys):
    cfg = tmp_path / "sweep.json"
    cfg.write_text(json.dumps({"methods": ["greedy-pf"], "drones": [1], "maps": 2}))
    assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "out"), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "greedy-pf" in out and "2 runs" in out and (tmp_path / "out" / "figure-testbed.png").exists()
    assert main(["bench", "--methods", "teleport", "--out", str(tmp_path / "x")]) == 2
    assert "unknown policy 'teleport'" in capsys.readouterr().err
    cfg.write_text(json.dumps({"speed": 3}))
    assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "y")]) == 2
    assert "unknown sweep setting" in capsys.readouterr().err


def test_sweeps_in_waypoint_mode_with_env_settings_and_team_return(tmp_path):
    cfg = bench.SweepConfig(methods=("random",), drones=(2,), maps=(0, 1), action_mode="waypoint",
                            max_cycles=30, env={"action_repeat": 5})
    rows = bench.sweep(cfg, tmp_path, workers=1, progress=False)
    assert [r["action_mode"] for r in rows] == ["waypoint", "waypoint"]
    assert all(r["key"].endswith('|waypoint|{"action_repeat": 5}') for r in rows)
    assert all(r["duration_s"] <= 30 * 5 * 0.1 + 1e-9 for r in rows)
    # The team return is the episode's sum of rewards: fly the first run again by hand.
    import mset_env
    from mset_env.baselines.policy import make_policy, run_episode

    env = mset_env.parallel_env("testbed", n_drones=2, mission_seed=0, max_cycles=30, action_mode="waypoint",
                                action_repeat=5)
    run_episode(env, make_policy("random"), seed=0)
    first = next(r for r in rows if r["map"] == 0)
    assert first["team_return"] == pytest.approx(env.team_return, abs=1e-6) and first["team_return"] != 0
    assert "team return" in bench.summary_text(rows)


def test_methods_that_cannot_fly_the_sweep_env_fail_before_any_run(tmp_path, capsys):
    with pytest.raises(ValueError, match="'epos-pf' cannot fly testbed .* waypoint mode"):
        bench.check_config(bench.SweepConfig(methods=("random", "epos-pf"), action_mode="waypoint"))
    assert main(["bench", "--methods", "epos", "--drones", "1", "--maps", "1", "--env", "action_repeat=2",
                 "--out", str(tmp_path / "x")]) == 2
    assert "action_repeat=2" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main(["bench", "--methods", "random", "--env", "wings=3", "--out", str(tmp_path / "y")]) == 2
    assert "wings" in capsys.readouterr().err


class _FailsOnMap2(RandomPolicy):
    """A policy whose run on map 2 fails mid-episode."""

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.fail = seed == 2
        self.steps = 0

    def act(self, observations):
        self.steps += 1
        if self.fail and self.steps > 5:
            raise RuntimeError("motor fault")
        return super().act(observations)


def test_a_failing_run_is_named_and_the_finished_runs_are_kept(tmp_path):
    cfg = bench.SweepConfig(methods=("tests.test_bench:_FailsOnMap2",), drones=(1,), maps=(0, 1, 2, 3),
                            max_cycles=20)
    with pytest.raises(bench.RunError, match=r"run tests.test_bench:_FailsOnMap2\|testbed\|1\|2\|0 failed: "
                                             r"RuntimeError: motor fault"):
        bench.sweep(cfg, tmp_path, workers=1, progress=False)
    with (tmp_path / "results.csv").open() as handle:
        assert [int(r["map"]) for r in csv.DictReader(handle)] == [0, 1]
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 2
