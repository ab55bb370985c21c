"""``mset bench --preset mset-results``: M-SET's committed tables rebuilt at plan level."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mset_env import mset_results
from mset_env.baselines.mset_flights import MSET_HEAD
from mset_env.mset_results import MsetResultsConfig, committed_means, run, run_case, summary


def test_committed_means_name_their_source():
    data = committed_means()
    assert len(data["commit"]) == 40 and data["script"] == "scripts/mset_committed_means.py"
    for size in ("2x3", "3x3"):
        table = data["tables"][size]
        assert table["file"] == f"experiments/results/0.25 with pf improvements/random_{size}_results.csv"
        assert table["added_by"].startswith("06bfca0")
        keys = {(r["method"], r["n_drones"]) for r in table["rows"]}
        assert keys == {(m, n) for m in ("none", "ca", "pf") for n in mset_results.DRONES}
        assert all(r["maps"] == 40 for r in table["rows"])
    none_2x3 = {r["n_drones"]: r["mismatch_pct"] for r in data["tables"]["2x3"]["rows"] if r["method"] == "none"}
    assert none_2x3[1] == pytest.approx(90.38) and none_2x3[4] == pytest.approx(9.68, abs=0.01)


def test_one_case_runs_msets_three_methods_at_plan_level():
    rows = run_case("3x3", 4, 2)
    assert [r["method"] for r in rows] == ["none", "ca", "pf"]
    none, ca, pf = rows
    assert none["avoidance_steps"] == 0 and pf["avoidance_steps"] > 0
    assert ca["avoidance_steps"] > 0 and ca["resolved"]  # this map's plans meet: CA changes them, then none are left
    assert ca["mismatch_pct"] >= none["mismatch_pct"]  # CA waits over cells
    assert ca["collisions"] <= none["collisions"]
    assert run_case("3x3", 4, 2) == rows  # seeded
    assert run_case("3x3", 4, 2, MSET_HEAD) != rows


def test_the_preset_writes_its_table_resumes_and_checks_the_rows(tmp_path):
    config = MsetResultsConfig(sizes=("2x3",), drones=(1, 2), maps=(0, 1))
    rows = run(config, tmp_path, workers=1, progress=False)
    assert len(rows) == 2 * 2 * 3
    for name in ("runs.jsonl", "mset-results.csv", "mset-results.md", "mset-results.json", "mset-results.png"):
        assert (tmp_path / name).stat().st_size > 0
    store = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert len(store) == 4
    (tmp_path / "runs.jsonl").write_text("\n".join(store[:3]) + "\n" + store[3][:20])  # a run killed mid-line
    again = run(config, tmp_path, workers=1, progress=False)
    assert again == rows
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 5  # only the torn map ran again
    table = json.loads((tmp_path / "mset-results.json").read_text())["table"]
    none = {e["n_drones"]: e for e in table if e["method"] == "none"}
    committed = {r["n_drones"]: r["mismatch_pct"] for r in committed_means()["tables"]["2x3"]["rows"]
                 if r["method"] == "none"}
    for n, e in none.items():
        assert e["mset_mismatch_pct"] == committed[n]
        assert e["close"] == (abs(e["mismatch_pct"] - committed[n]) <= max(10, 0.15 * committed[n]))
    ca2 = [e for e in table if e["method"] == "ca" and e["n_drones"] == 2][0]
    assert ca2["over_senses"] == (ca2["mismatch_pct"] > none[2]["mismatch_pct"])
    assert "over_senses" not in [e for e in table if e["method"] == "ca" and e["n_drones"] == 1][0]


def test_a_summary_without_committed_means_leaves_them_out():
    rows = run_case("4x4", 2, 0)
    (none, ca, pf) = summary(rows)
    assert none["mset_mismatch_pct"] is None and "close" not in none and "over_senses" in ca


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="RxC"):
        MsetResultsConfig(sizes=("2by3",))
    with pytest.raises(ValueError, match="drone counts"):
        MsetResultsConfig(drones=(0,))
    with pytest.raises(ValueError, match="maps"):
        MsetResultsConfig(maps=(-1,))


@pytest.mark.slow
def test_the_cli_runs_the_preset_and_refuses_what_it_does_not_take(tmp_path):
    cmd = [sys.executable, "-m", "mset_env.cli", "bench", "--preset", "mset-results", "--maps", "0-1",
           "--drones", "1", "2", "--out", str(tmp_path / "r"), "--workers", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "| 3x3 | none | 2 | 2 |" in out.stdout and "'none' rows close to M-SET's committed means" in out.stdout
    assert "12 maps x drone counts" not in out.stderr and "8 maps x drone counts" in out.stderr
    bad = subprocess.run(cmd[:-2] + ["--methods", "epos"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "takes only --maps, --drones, --out and --workers, not --methods" in bad.stderr
    bad = subprocess.run(cmd[:-4] + ["--drones", "0"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "drone counts" in bad.stderr


@pytest.mark.slow
def test_sigterm_keeps_the_finished_maps_and_leaves_nothing_behind(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "mset_env.cli", "bench", "--preset", "mset-results", "--out", str(out),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    store = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    while not (store.exists() and store.read_text().count("\n") >= 2) and time.monotonic() < deadline:
        time.sleep(0.2)
    children = subprocess.run(["ps", "--ppid", str(proc.pid), "-o", "pid="], capture_output=True,
                              text=True).stdout.split()
    assert children, "the sweep runs in worker processes"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert "interrupted; the finished maps are kept" in err and "leaked" not in err and "Traceback" not in err
    kept = store.read_text().count("\n")
    assert kept >= 2
    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 10
    while any(alive(int(pid)) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in children if alive(int(pid))]  # the workers ended with the sweep
    rows = run(MsetResultsConfig(sizes=("2x3",), drones=(16,), maps=(0,)), out, workers=1, progress=False)
    assert len(rows) == 3
