"""The benchmark: resumable sweeps, the same results on processes and on Ray, figures; each run once,
one sweep per folder, whole files, clear errors, workers that end with the sweep."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mset_env import bench, files
from mset_env.policies.policy import RandomPolicy
from mset_env.cli import main

SMALL = bench.SweepConfig(methods=("epos", "greedy-pf"), drones=(1, 2), maps=(0, 1, 2), seeds=(0,))


def _comparable(rows):
    drop = {"wall_s", "plans_generated"}  # how the run was flown (time, plan cache), not what it gave
    return sorted(({k: v for k, v in r.items() if k not in drop} for r in rows), key=lambda r: r["key"])


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_rerun_skips_finished_runs(tmp_path):
    first = bench.sweep(SMALL, tmp_path, workers=1, progress=False, limit=5)
    assert len(first) == 5
    rows = bench.sweep(SMALL, tmp_path, workers=1, progress=False)
    assert len(rows) == 12
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 12 and len({json.loads(l)["key"] for l in lines}) == 12


@pytest.mark.slow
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
    assert all(re.fullmatch(r"random\|testbed\|2\|[01]\|0\|v2:[0-9a-f]{24}", r["key"]) for r in rows)
    assert {r["max_cycles"] for r in rows} == {30}
    flown = json.loads((tmp_path / "provenance.json").read_text())["flown_with"]["random"]["missions"]["testbed"]
    assert (flown["action_mode"], flown["max_cycles"], flown["action_repeat"]) == ("waypoint", 30, 5)
    assert all(r["duration_s"] <= 30 * 5 * 0.1 + 1e-9 for r in rows)
    # The team return is the episode's sum of rewards: fly the first run again by hand.
    import mset_env
    from mset_env.policies.policy import make_policy, run_episode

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
        bench.sweep(cfg, tmp_path, workers=1, progress=False, trust=True)
    with (tmp_path / "results.csv").open() as handle:
        assert [int(r["map"]) for r in csv.DictReader(handle)] == [0, 1]
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 2


# ----------------------------------------------------------------------------- integrity of a sweep folder

TINY = bench.SweepConfig(methods=("greedy-pf",), drones=(1, 2), maps=(0, 1), max_cycles=20)
GATED = bench.SweepConfig(methods=("tests.test_bench:_Gated",), drones=(1,), maps=(0, 1, 2), max_cycles=20)


class _Gated(RandomPolicy):
    """A random policy that waits in reset until the file named by $MSET_TEST_GATE exists."""

    def reset(self, env, seed=None):
        gate = os.environ["MSET_TEST_GATE"]
        while not os.path.exists(gate):
            time.sleep(0.02)
        super().reset(env, seed)


def _keys(config):
    return {run.key for run in bench.plan_runs(config, trust=True)}


def _results_keys(out):
    """The keys of results.csv, asserting that none is there twice."""
    with (out / "results.csv").open(newline="") as handle:
        keys = [row["key"] for row in csv.DictReader(handle)]
    assert len(keys) == len(set(keys)), "a run is in results.csv twice"
    return set(keys)


def _store_keys(out):
    """The keys of runs.jsonl, asserting that every line is whole and none is there twice."""
    lines = (out / "runs.jsonl").read_text().splitlines()
    keys = [json.loads(line)["key"] for line in lines]
    assert len(keys) == len(set(keys)), "a run is in runs.jsonl twice"
    return set(keys)


def _start_gated_sweep(out, gate, workers):
    code = (f"import sys; sys.path[:0] = {sys.path!r}\n"
            "from tests.test_bench import GATED, bench\n"
            f"bench.sweep(GATED, {str(out)!r}, workers={workers}, progress=False, trust=True)\n")
    return subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "MSET_TEST_GATE": str(gate)},
                            start_new_session=True)


def _wait_for(condition, what, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_a_value_given_twice_is_refused_and_no_run_is_planned_twice(tmp_path, capsys):
    for settings, message in [({"methods": ("epos", "epos")}, "methods: 'epos' is given twice"),
                              ({"methods": ("EPOS", "epos")}, "methods: 'epos' is given twice"),
                              ({"seeds": (0, 0)}, "seeds: 0 is given twice"),
                              ({"maps": "0,1,1"}, "maps: 1 is given twice"),
                              ({"drones": (2, 2)}, "drones: 2 is given twice"),
                              ({"missions": ("testbed", "testbed")}, "missions: 'testbed' is given twice")]:
        with pytest.raises(bench.SweepConfigError, match=message):
            bench.SweepConfig(**settings)
    assert main(["bench", "--methods", "epos", "epos", "--seeds", "0", "0", "--out", str(tmp_path / "x")]) == 2
    assert "methods: 'epos' is given twice" in capsys.readouterr().err and not (tmp_path / "x").exists()
    cfg = bench.SweepConfig(methods=("greedy-pf", "random"), drones=(1, 2), maps="0-1", seeds=(0, 3), max_cycles=20)
    runs = bench.plan_runs(cfg)
    assert len(runs) == len({r.key for r in runs}) == 2 * 2 * 2 * 2
    # An older runs.jsonl that holds a key twice: the copy is dropped, the table holds the run once.
    bench.sweep(TINY, tmp_path / "old", workers=1, progress=False)
    store = tmp_path / "old" / "runs.jsonl"
    first = store.read_text().splitlines()[0]
    store.write_text(store.read_text() + first + "\n")
    rows = bench.sweep(TINY, tmp_path / "old", workers=1, progress=False)
    assert len(rows) == 4 and _results_keys(tmp_path / "old") == _store_keys(tmp_path / "old") == _keys(TINY)


@pytest.mark.parametrize("settings, message", [
    ({"maps": -1}, "maps: a count of -1 maps is outside 1..100000"),
    ({"maps": 0}, "maps: a count of 0 maps is outside"),
    ({"maps": 1e9}, "maps: 1000000000.0 is not a count"),
    ({"maps": 1_000_000_000}, "maps: a count of 1000000000 maps is outside 1..100000"),
    ({"maps": "5-2"}, "maps: the range '5-2' ends before it starts"),
    ({"maps": "0-99999999999999999999"}, r"maps: 99999999999999999999 is outside 0\.\.2147483647"),
    ({"maps": "9" * 5000}, r"maps: a number of 5000 digits is outside 0\.\.2147483647"),
    ({"maps": "all"}, "maps: 'all' is not a count"),
    ({"maps": [0, -3]}, r"maps: -3 is outside 0\.\.2147483647"),
    ({"methods": []}, "methods: the list is empty"),
    ({"methods": "epos"}, "methods: expected a list of names, got 'epos'"),
    ({"methods": ["epos|x"]}, "contains '|'"),
    ({"max_cycles": -1}, r"max_cycles: -1 is outside 1\.\.1000000"),
    ({"max_cycles": 2.5}, "max_cycles: 2.5 is not a whole number"),
    ({"drones": [0]}, r"drones: 0 is outside 1\.\.256"),
    ({"drones": [1000]}, r"drones: 1000 is outside 1\.\.256"),
    ({"drones": ["2"]}, "drones: '2' is not a whole number"),
    ({"drones": [True]}, "drones: True is not a whole number"),
    ({"seeds": [-1]}, r"seeds: -1 is outside 0\.\."),
    ({"seeds": []}, "seeds: the list is empty"),
    ({"action_mode": "fly"}, "action_mode: 'fly' is not one of velocity, waypoint"),
    ({"env": {"n_drones": 3}}, "env: 'n_drones' is set by the sweep for each run"),
    ({"env": [1]}, "env: expected an object of env arguments"),
    ({"env": {"render_mode": "human"}}, "env: 'render_mode' is not for sweeps"),
    ({"maps": 100_000}, r"the sweep has 1600000 runs \(4 methods x 1 missions x 4 drone counts x 100000 maps x 1 seeds\), more "
                         r"than the limit of 100000"),
    ({"speed": 3}, r"unknown sweep setting\(s\) \['speed'\]"),
])
def test_a_bad_configuration_file_is_refused_before_any_run(tmp_path, capsys, settings, message):
    cfg = tmp_path / "sweep.json"
    cfg.write_text(json.dumps(settings))
    assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"mset bench: {cfg}: ") and re.search(message, err), err
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_the_options_are_checked_as_the_configuration_file_is(tmp_path, capsys):
    cfg = tmp_path / "sweep.json"
    for option, settings in [(["--maps=-1"], {"maps": -1}), (["--max-cycles", "0"], {"max_cycles": 0}),
                             (["--drones", "300"], {"drones": [300]}), (["--seeds=-2"], {"seeds": [-2]}),
                             (["--maps", "7-3"], {"maps": "7-3"}), (["--env", "mission_seed=4"], {"env": {"mission_seed": 4}}),
                             (["--maps", "0-99999999999999999999"], {"maps": "0-99999999999999999999"})]:
        assert main(["bench", *option, "--out", str(tmp_path / "out")]) == 2
        from_option = capsys.readouterr().err.removeprefix("mset bench: ")
        cfg.write_text(json.dumps(settings))
        assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 2
        assert capsys.readouterr().err.removeprefix(f"mset bench: {cfg}: ") == from_option
    cfg.write_text("[1, 2]")
    assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 2
    assert "must be an object of settings, got list" in capsys.readouterr().err
    cfg.write_text('{"maps": 2,')
    assert main(["bench", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 2
    assert "sweep.json:1: not JSON" in capsys.readouterr().err and not (tmp_path / "out").exists()
    # Maps as a range or a list, from the command line or a file.
    assert bench.SweepConfig.from_dict({"maps": "1000-1003"}).maps == (1000, 1001, 1002, 1003)
    assert bench.SweepConfig.from_dict({"maps": "3,7,9"}).maps == bench.SweepConfig(maps=[3, 7, 9]).maps == (3, 7, 9)
    assert main(["bench", "--methods", "greedy-pf", "--drones", "1", "--maps", "4,6", "--max-cycles", "20",
                 "--workers", "1", "--out", str(tmp_path / "ok")]) == 0
    assert {int(r["map"]) for r in bench.load_results(tmp_path / "ok")} == {4, 6}


def test_code_loading_methods_need_the_trust_flag(tmp_path, capsys):
    args = ["bench", "--methods", "tests.test_bench:_FailsOnMap2", "--drones", "1", "--maps", "2",
            "--max-cycles", "20", "--workers", "1"]
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    assert "--trust-model" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert main([*args, "--trust-model", "--out", str(tmp_path / "y")]) == 0
    assert len(_results_keys(tmp_path / "y")) == 2


def test_a_second_sweep_on_a_busy_folder_is_refused(tmp_path, capsys, monkeypatch):
    out, gate = tmp_path / "out", tmp_path / "gate"
    proc = _start_gated_sweep(out, gate, workers=1)
    try:
        lock = out / ".lock"
        _wait_for(lambda: lock.exists() and lock.read_text().strip() == str(proc.pid), "the first sweep's lock")
        with pytest.raises(bench.SweepBusyError, match=f"{re.escape(str(out))} is in use by another sweep "
                                                       f"\\(pid {proc.pid}\\)"):
            bench.sweep(GATED, out, workers=1, progress=False, trust=True)
        assert main(["bench", "--methods", "greedy-pf", "--drones", "1", "--maps", "1", "--max-cycles", "20",
                     "--workers", "1", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"in use by another sweep (pid {proc.pid})" in err and "Traceback" not in err
        assert not (out / "runs.jsonl").read_text()  # the first sweep is still waiting; nothing was flown
        gate.touch()
        assert proc.wait(timeout=120) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert _results_keys(out) == _store_keys(out) == _keys(GATED)
    monkeypatch.setenv("MSET_TEST_GATE", str(gate))
    assert len(bench.sweep(GATED, out, workers=1, progress=False, trust=True)) == 3  # the lock was released
    assert _results_keys(out) == _store_keys(out) == _keys(GATED)


class _DiskFull:
    """Stands for the ``os`` module inside mset_env.bench and mset_env.files: ``fsync`` of a file for which
    ``fails(fd)`` is true raises ENOSPC, as a full disk does."""

    def __init__(self, fails):
        self.fails = fails

    def __getattr__(self, name):
        return getattr(os, name)

    def fsync(self, fd):
        if self.fails(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        os.fsync(fd)


def test_a_full_disk_is_a_clear_error_that_keeps_every_finished_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    store = out / "runs.jsonl"
    appends = []

    def third_append(fd):
        if store.exists() and os.path.samestat(os.fstat(fd), os.stat(store)):
            appends.append(fd)
            return len(appends) == 3
        return False

    def disk(os_module):  # the store's appends (mset_env.bench) and the whole-file writes (mset_env.files)
        monkeypatch.setattr(bench, "os", os_module)
        monkeypatch.setattr(files, "os", os_module)

    disk(_DiskFull(third_append))
    args = ["bench", "--methods", "greedy-pf", "--drones", "1", "2", "--maps", "2", "--max-cycles", "20",
            "--workers", "1", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "the 2 finished run(s) are kept" in err and "Traceback" not in err
    assert len(_store_keys(out)) == 2 and _results_keys(out) == _store_keys(out)  # the cut append was undone
    # The disk stays full: the next append fails, so does rewriting the results; the last results.csv
    # stays whole and no temporary file is left.
    before = (out / "results.csv").read_bytes()
    disk(_DiskFull(lambda fd: True))
    with pytest.raises(bench.OutputError, match="cannot append the run .*: No space left on device; the 2 finished"):
        bench.sweep(TINY, out, workers=1, progress=False)
    assert (out / "results.csv").read_bytes() == before and not list(out.glob(".*tmp*"))
    assert len(_store_keys(out)) == 2
    # Everything is flown but the results cannot be written.
    disk(os)
    bench.sweep(TINY, out, workers=1, progress=False)
    before = (out / "results.csv").read_bytes()
    disk(_DiskFull(lambda fd: True))
    with pytest.raises(bench.OutputError, match="cannot write the results: No space left on device .*results.csv"):
        bench.sweep(dataclasses.replace(TINY, drones=(2,)), out, workers=1, progress=False)
    assert (out / "results.csv").read_bytes() == before and not list(out.glob(".*tmp*"))
    disk(os)
    assert len(bench.sweep(TINY, out, workers=1, progress=False)) == 4
    assert _results_keys(out) == _store_keys(out) == _keys(TINY)


def test_a_cut_last_line_is_dropped_and_that_run_flown_again(tmp_path, capsys):
    out = tmp_path / "out"
    rows = bench.sweep(TINY, out, workers=1, progress=False, limit=3)
    store = out / "runs.jsonl"
    text = store.read_text()
    store.write_text(text[:-40])  # the last run was being written when the process died
    again = bench.sweep(TINY, out, workers=1, progress=True)
    assert f"{store}:3: a cut, garbled or repeated line, dropped" in capsys.readouterr().err
    by_key = {r["key"]: r for r in again}
    assert all(by_key[r["key"]] == r for r in rows[:2])  # the good rows were kept, not flown again
    assert _results_keys(out) == _store_keys(out) == _keys(TINY)
    # A last line cut just before its newline is whole: kept, and the next run starts on its own line.
    store.write_text(store.read_text().rstrip("\n"))
    wider = dataclasses.replace(TINY, maps=(0, 1, 2))
    assert len(bench.sweep(wider, out, workers=1, progress=False)) == 6
    assert _results_keys(out) == _store_keys(out) == _keys(wider)


def test_a_bad_out_is_a_clear_error_that_keeps_what_is_done(tmp_path, capsys, monkeypatch):
    args = ["bench", "--methods", "greedy-pf", "--drones", "1", "--maps", "2", "--max-cycles", "20", "--workers", "1"]
    afile = tmp_path / "afile"
    afile.write_text("mine")
    assert main([*args, "--out", str(afile)]) == 2
    err = capsys.readouterr().err
    assert f"{afile}: not a folder" in err and "Traceback" not in err and afile.read_text() == "mine"
    assert main([*args, "--out", str(afile / "sub")]) == 2
    assert "cannot create the output folder" in capsys.readouterr().err
    if os.name == "posix" and os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert main([*args, "--out", str(locked)]) == 2
        assert "cannot write in the output folder: Permission denied" in capsys.readouterr().err
    # A folder at results.csv is never replaced: refused before anything is flown.
    out = tmp_path / "out"
    (out / "results.csv").mkdir(parents=True)
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out / 'results.csv'}: cannot write the results there: not a regular file, but a folder" in err
    assert "Traceback" not in err and not (out / "runs.jsonl").exists()
    (out / "results.csv").rmdir()
    # results.csv that cannot be written at the end (a full disk): the runs are flown and kept in runs.jsonl.
    written = bench.atomic_output

    def full(path):
        if Path(path).name == "results.csv":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return written(path)

    monkeypatch.setattr(bench, "atomic_output", full)
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot write the results" in err and "results.csv" in err and "Traceback" not in err
    assert len(_store_keys(out)) == 2
    monkeypatch.setattr(bench, "atomic_output", written)
    assert main([*args, "--out", str(out)]) == 0 and len(_results_keys(out)) == 2


def _waypoint_model(stem, seed=0):
    """A weights-only perceptron for the testbed's waypoint env (one layer, seeded random weights)."""
    import mset_env
    from mset_env.policies.models import save_model

    env = mset_env.parallel_env("testbed", n_drones=1, action_mode="waypoint")
    obs, act = env.observation_space("drone_0"), env.action_space("drone_0")
    rng = np.random.default_rng(seed)
    arrays = {"w": rng.normal(size=(act.n, obs.shape[0])), "b": rng.normal(size=act.n)}
    return save_model(stem, [{"weight": "w", "bias": "b", "activation": None}], arrays, obs, act,
                      {"action_repeat": 1}, "test", "none")


def test_one_model_or_mission_named_several_ways_is_one_value(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _waypoint_model(tmp_path / "m" / "model")
    assert bench.SweepConfig(methods=("./m/",)).methods == ("m/model.npz",)
    for spellings in [("m", "m/model.npz"), ("./m", "m/model.json"), ("m/", "m/model")]:
        with pytest.raises(bench.SweepConfigError, match="methods: 'm/model.npz' is given twice"):
            bench.SweepConfig(methods=spellings)
    same = f"methods: 'm/model.npz' and '{tmp_path}/m/model.npz' are the same file"
    with pytest.raises(bench.SweepConfigError, match=same):
        bench.SweepConfig(methods=("m", str(tmp_path / "m")))
    assert main(["bench", "--methods", "m", "m/model.npz", "./m", "m/model.json", "--drones", "1", "--maps", "1",
                 "--out", "x"]) == 2
    assert capsys.readouterr().err == ("mset bench: methods: 'm/model.npz' is given twice; list each value once "
                                       "(each run is flown once)\n")
    assert bench.SweepConfig(missions=("TestBed ",)).missions == ("testbed",)
    assert main(["bench", "--missions", "testbed", "Testbed", "--drones", "1", "--maps", "1", "--out", "x"]) == 2
    assert "missions: 'testbed' is given twice" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_a_changed_model_is_flown_again_and_its_old_results_are_not_reported(tmp_path):
    out = tmp_path / "out"
    _waypoint_model(tmp_path / "m" / "model")
    cfg = bench.SweepConfig(methods=(str(tmp_path / "m"),), drones=(1,), maps=(0, 1), max_cycles=5,
                            action_mode="waypoint")
    first = bench.sweep(cfg, out, workers=1, progress=False)
    digest = bench.model_digest(cfg.methods[0])
    assert {r["model_digest"] for r in first} == {digest}
    bench.sweep(cfg, out, workers=1, progress=False)
    assert len(_store_keys(out)) == 2  # the same model: nothing flown again
    _waypoint_model(tmp_path / "m" / "model", seed=1)  # retrained into the same folder
    second = bench.sweep(cfg, out, workers=1, progress=False)
    assert bench.model_digest(cfg.methods[0]) != digest
    assert {r["model_digest"] for r in second} == {bench.model_digest(cfg.methods[0])}
    assert _results_keys(out) == {r["key"] for r in second} == _keys(cfg)  # the table holds the new model only
    assert len(_store_keys(out)) == 4  # the old runs stay in runs.jsonl, under their own keys
    # A model that changes while its sweep runs is not flown under the key of the one planned.
    run = bench.plan_runs(cfg)[0]
    _waypoint_model(tmp_path / "m" / "model", seed=2)
    with pytest.raises(RuntimeError, match="has changed since the sweep was planned"):
        bench.run_one(run)


def test_rows_that_are_no_results_are_dropped_noted_and_flown_again(tmp_path, capsys):
    out = tmp_path / "out"
    wider = dataclasses.replace(TINY, maps=(0, 1, 2))
    bench.sweep(wider, out, workers=1, progress=False)
    store = out / "runs.jsonl"
    rows = [json.loads(line) for line in store.read_text().splitlines()]
    bad = [{"key": rows[0]["key"]}, {**rows[1], "n_drones": str(rows[1]["n_drones"])},
           {**rows[2], "energy_j": None}, {**rows[3], "completed": 1}, {**rows[4], "map": rows[4]["map"] + 7}]
    store.write_text("".join(json.dumps(row) + "\n" for row in bad + rows[5:]))
    again = bench.sweep(wider, out, workers=1, progress=True)
    err = capsys.readouterr().err
    for line, why in [(1, "a row whose 'method' is missing or not of type str"),
                      (2, "a row whose 'n_drones' is missing or not of type int"),
                      (3, "a row whose 'energy_j' is missing or not a number"),
                      (4, "a row whose 'completed' is missing or not of type bool"),
                      (5, "a row whose key does not name its method, mission, drones, map and seed")]:
        assert f"{store}:{line}: {why}, dropped (that run runs again)" in err
    assert "Traceback" not in err and len(again) == 6
    assert _results_keys(out) == _store_keys(out) == _keys(wider)
    kept = next(r for r in again if r["key"] == rows[5]["key"])
    assert kept["wall_s"] == rows[5]["wall_s"]  # the good row was kept, not flown again
    assert bench.summary_text(bench.load_results(out))


def test_a_configuration_file_is_read_strictly_and_its_sweep_checked_with_the_options(tmp_path, capsys):
    cfg, out = tmp_path / "sweep.json", tmp_path / "out"

    def refused(*args):
        assert main(["bench", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and not out.exists(), err
        return err

    cfg.write_text('{"methods": ["epos"], "methods": ["epos-pf"]}')
    assert refused("--config", str(cfg)) == f"mset bench: {cfg}: key 'methods' is given twice in one object\n"
    cfg.write_text('{"env": {"action_repeat": 1, "action_repeat": 2}}')
    assert "'action_repeat' is given twice in one object" in refused("--config", str(cfg))
    cfg.write_text('{"env": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert refused("--config", str(cfg)) == f"mset bench: {cfg}: cannot read the sweep settings (JSON nested too deeply)\n"
    if os.path.exists("/dev/zero"):
        assert refused("--config", "/dev/zero") == ("mset bench: /dev/zero: cannot read the sweep settings (not a "
                                                    "regular file, but a device)\n")
    with pytest.raises(bench.SweepConfigError, match="maps: more values than the limit of 100000"):
        bench.SweepConfig(maps=range(10**20))
    # The file's sweep is too large with the preset's methods and drones, not with the options'.
    cfg.write_text('{"maps": "0-99999", "seeds": [0, 1]}')
    assert refused("--config", str(cfg)).startswith(f"mset bench: {cfg}: the sweep has 3200000 runs")
    assert main(["bench", "--config", str(cfg), "--maps", "1", "--methods", "random", "--drones", "1",
                 "--max-cycles", "5", "--workers", "1", "--out", str(out)]) == 0
    assert len(bench.load_results(out)) == 2


def test_an_empty_out_is_refused_not_read_as_the_working_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "--methods", "random", "--drones", "1", "--maps", "1", "--out", ""]) == 2
    assert capsys.readouterr().err == "mset bench: --out is an empty path; name the sweep's folder\n"
    with pytest.raises(bench.OutputError, match="the output folder is an empty path"):
        bench.sweep(bench.SweepConfig(methods=("random",), drones=(1,), maps=(0,)), "", workers=1, progress=False)
    assert not list(tmp_path.iterdir())


def _children(pid):
    """The pids of the live processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if int(ppid) == pid and state != "Z":
                found.append(int(entry))
    return found


def _alive(pid):
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads processes from /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_end_with_a_killed_sweep(tmp_path, monkeypatch, sig):
    out, gate = tmp_path / "out", tmp_path / "gate"
    proc = _start_gated_sweep(out, gate, workers=2)
    try:
        def workers():
            return [p for p in _children(proc.pid) if "spawn_main" in open(f"/proc/{p}/cmdline").read()]

        _wait_for(lambda: len(workers()) == 2, "two worker processes")
        family = set(_children(proc.pid))
        family |= {grandchild for p in family for grandchild in _children(p)}
        os.kill(proc.pid, sig)  # the sweep's process only, as an OOM killer or `kill` would
        proc.wait(timeout=30)
        _wait_for(lambda: not any(_alive(p) for p in family), "the workers to end", timeout_s=15)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # whatever is left, if the test fails
    gate.touch()
    monkeypatch.setenv("MSET_TEST_GATE", str(gate))
    assert len(bench.sweep(GATED, out, workers=1, progress=False, trust=True)) == 3
    assert _results_keys(out) == _store_keys(out) == _keys(GATED)


def test_a_sweep_generates_each_maps_plans_once_for_all_the_methods_that_fly_them(tmp_path):
    # Two workers, two maps, three planned methods: each map's plans are generated by the first of
    # its runs and served to the others from the plan cache of the same process.
    config = bench.SweepConfig(methods=("epos", "epos-ca", "epos-pf"), drones=(2,), maps=(0, 1), max_cycles=30)
    rows = bench.sweep(config, tmp_path / "out", workers=2, progress=False)
    assert len(rows) == 6
    by_map = {m: sum(r["plans_generated"] for r in rows if r["map"] == m) for m in (0, 1)}
    assert by_map == {0: 1, 1: 1}


class _Stop(Exception):
    pass


def test_a_large_sweep_states_its_run_count_and_expected_time_before_it_starts(tmp_path, capsys, monkeypatch):
    def stop(*args):
        raise _Stop

    monkeypatch.setattr(bench, "_execute", stop)  # the note comes before any run is flown
    large = bench.SweepConfig(methods=("greedy-pf",), drones=(1, 2), maps=tuple(range(100)), max_cycles=20)
    with pytest.raises(_Stop):
        bench.sweep(large, tmp_path / "a", workers=2)
    err = capsys.readouterr().err
    expected = bench.expected_seconds(bench.plan_runs(large)) / 2
    assert "note: 200 runs to fly (0 of 200 already done): about " in err and " on 2 workers" in err
    assert f"about {expected:.0f} s on" in err  # 200 runs x 1.5 drones x 0.18 s / 2 workers
    small = dataclasses.replace(large, maps=tuple(range(99)))  # 198 runs: under the threshold
    with pytest.raises(_Stop):
        bench.sweep(small, tmp_path / "b", workers=2)
    assert "runs to fly" not in capsys.readouterr().err
