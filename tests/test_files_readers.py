"""Every reader of a user's file refuses a pipe, a device and an oversized file with its own error
naming the file (never waiting on the pipe, never reading the device), and the command line says
so in one line with exit status 2; damaged archives and plan files whose numbers are not numbers
get the same treatment."""

from __future__ import annotations

import io
import os
import resource
import signal
import zipfile

import numpy as np
import pytest

from mset_env import MissionError, load_mset_csv, load_pneuma
from mset_env.baselines.epos_io import MAX_CONFIG_BYTES, MAX_DATA_BYTES, EposFileError, read_config, read_goal
from mset_env.baselines.epos_io import read_plans, write_goal, write_plans
from mset_env.baselines.planned import MAX_PLAN_FILE_BYTES, MsetPlanError, load_mset_plan_file
from mset_env.cli import main
from mset_env.hardware.battery import MAX_LOG_BYTES
from mset_env.hardware.flight import TelemetryError, load_telemetry
from mset_env.missions import MAX_MISSION_BYTES, MAX_PNEUMA_BYTES

KINDS = ["pipe", "device", "huge"]
REASON = {"pipe": "not a regular file, but a pipe", "device": "not a regular file, but a device",
          "huge": "larger than the"}


@pytest.fixture(autouse=True)
def bounded(request):
    """A reader that waited on a pipe would hang the suite, one that read a device or a huge file
    whole would exhaust the machine's memory: such a test fails with TimeoutError after 20 s, or
    with MemoryError once its process has mapped 2 GB more than when it started (Linux)."""
    def blocked(signum, frame):
        raise TimeoutError("a reader blocked on a file")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(20)
    limits = resource.getrlimit(resource.RLIMIT_AS)
    kind = getattr(request.node, "callspec", None) and request.node.callspec.params.get("kind")
    if kind in ("device", "huge") and os.path.exists("/proc/self/statm"):
        with open("/proc/self/statm") as statm:
            mapped = int(statm.read().split()[0]) * resource.getpagesize()
        cap = mapped + 2 * 2**30
        resource.setrlimit(resource.RLIMIT_AS, (cap if limits[1] == resource.RLIM_INFINITY else min(cap, limits[1]),
                                                limits[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, limits)
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def plant(path, kind: str, limit: int):
    """Make ``path`` a pipe, a link to ``/dev/zero``, or a sparse file one byte over ``limit``."""
    if kind == "pipe":
        os.mkfifo(path)
    elif kind == "device":
        path.symlink_to("/dev/zero")
    else:
        with path.open("wb") as handle:
            handle.truncate(limit + 1)
    return path


def one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith(f"mset {command}: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


# ----------------------------------------------------------------------------- pipes, devices, huge files

@pytest.mark.parametrize("kind", KINDS)
def test_mission_files_that_are_not_bounded_regular_files_are_refused(tmp_path, capsys, kind):
    path = plant(tmp_path / "m.csv", kind, MAX_MISSION_BYTES)
    with pytest.raises(MissionError, match=rf"m\.csv: cannot read the mission file \({REASON[kind]}"):
        load_mset_csv(path)
    assert main(["run", "--mission", str(path), "--drones", "1"]) == 2
    assert f"{path}: cannot read the mission file ({REASON[kind]}" in one_line_error(capsys, "run")
    out = tmp_path / "sweep"
    assert main(["bench", "--missions", str(path), "--methods", "random", "--drones", "1", "--maps", "1",
                 "--out", str(out)]) == 2
    assert f"{path}: cannot read the mission file ({REASON[kind]}" in one_line_error(capsys, "bench")
    assert not out.exists()


@pytest.mark.parametrize("kind", KINDS)
def test_pneuma_files_that_are_not_bounded_regular_files_are_refused(tmp_path, kind):
    path = plant(tmp_path / "p.csv", kind, MAX_PNEUMA_BYTES)
    with pytest.raises(MissionError, match=rf"p\.csv: cannot read the pNEUMA file \({REASON[kind]}"):
        load_pneuma(path, 2, 3)


@pytest.mark.parametrize("kind", KINDS)
def test_plan_files_that_are_not_bounded_regular_files_are_refused(tmp_path, capsys, kind):
    path = plant(tmp_path / "plan.txt", kind, MAX_PLAN_FILE_BYTES)
    with pytest.raises(MsetPlanError, match=rf"plan\.txt: cannot read the plan file \({REASON[kind]}"):
        load_mset_plan_file(path)
    assert main(["run", "--plans", str(path), "--drones", "1", "--policy", "epos"]) == 2
    assert f"{path}: cannot read the plan file ({REASON[kind]}" in one_line_error(capsys, "run")


def _epos_case(tmp_path, goal: str | None = None):
    data = tmp_path / "datasets" / "mine"
    data.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(2):
        write_plans(data / f"agent_{i}.plans", rng.random((3, 4)), rng.random(3))
    write_goal(data / "goal.target", np.arange(4.0))
    conf = tmp_path / "epos.properties"
    conf.write_text("dataset=mine\nnumIterations=2\nglobalCostFunction=RSS\n"
                    + (f"goalSignalPath={goal}\n" if goal else ""))
    return conf, data


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("which", ["plans", "goal", "properties"])
def test_epos_inputs_that_are_not_bounded_regular_files_are_refused(tmp_path, monkeypatch, capsys, kind, which):
    monkeypatch.chdir(tmp_path)
    conf, data = _epos_case(tmp_path, goal="aim.target" if which == "goal" else None)
    path = {"plans": data / "agent_1.plans", "goal": tmp_path / "aim.target", "properties": conf}[which]
    path.unlink(missing_ok=True)
    plant(path, kind, MAX_CONFIG_BYTES if which == "properties" else MAX_DATA_BYTES)
    assert main(["epos", str(conf), "--out", "out"]) == 2
    assert f"{path}: cannot read the file ({REASON[kind]}" in one_line_error(capsys, "epos")
    assert not (tmp_path / "out").exists()
    reader = {"plans": read_plans, "goal": read_goal, "properties": read_config}[which]
    with pytest.raises(EposFileError, match=REASON[kind]):
        reader(path)


@pytest.mark.parametrize("kind", KINDS)
def test_telemetry_that_is_not_a_bounded_regular_file_is_refused(tmp_path, kind):
    path = plant(tmp_path / "telemetry.csv", kind, MAX_LOG_BYTES)
    with pytest.raises(TelemetryError, match=rf"telemetry\.csv: cannot read the telemetry \({REASON[kind]}"):
        load_telemetry(path)


def test_garbled_telemetry_names_its_line(tmp_path):
    path = tmp_path / "telemetry.csv"
    path.write_text("t_s,drone,uri,vbat_v,x_m,y_m,z_m\n0.0,0,u,4.1,0,0,0\n0.1,x,u,4.1,0,0,0\n")
    with pytest.raises(TelemetryError, match=r"telemetry\.csv:3: expected a drone number and finite numbers"):
        load_telemetry(path)
    path.write_text("t_s,vbat_v\n0.0,4.1\n")
    with pytest.raises(TelemetryError, match=r"telemetry\.csv:1: expected the header t_s,drone,uri"):
        load_telemetry(path)


# ----------------------------------------------------------------------------- damaged archives

def _corrupt_zip(path, member: str) -> None:
    """A zip whose end record is sound and whose central directory is not."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr(member, b"\0" * 100)
    data = bytearray(buffer.getvalue())
    at = data.find(b"PK\x01\x02")
    data[at:at + 4] = b"XXXX"
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("trust", [[], ["--trust-model"]])
def test_a_model_zip_with_a_corrupt_directory_is_one_line(tmp_path, capsys, trust):
    pytest.importorskip("stable_baselines3")
    path = tmp_path / "x.zip"
    _corrupt_zip(path, "policy.pth")
    assert main(["run", "--policy", str(path), *trust]) == 2
    assert f"{path}: not a readable zip archive (Bad magic number for central directory)" in one_line_error(capsys,
                                                                                                            "run")


# ----------------------------------------------------------------------------- plan file numbers

@pytest.mark.parametrize("text, pattern", [
    ("[[['12', 1.0], [[0, 0], 1]]]", r"drone 0, waypoint 0: expected \[\[x, y\], wait_s\], got \['12', 1\.0\]"),
    ("[[[['1', 2], 1], [[0, 0], 1]]]", r"drone 0, waypoint 0: x '1' is not a number"),
    ("[[[[0, 0], 1], [[True, 0.5], 1]]]", r"drone 0, waypoint 1: x True is not a number"),
    ("[[[[0, 0], 1], [[0, 0], False]]]", r"drone 0, waypoint 1: wait False is not a number"),
    ("[[[{0.5, 0.0}, 1], [[0, 0], 1]]]", r"drone 0, waypoint 0: expected \[\[x, y\], wait_s\], got \[\{"),
    ("[[[[0, 0], 1], [[0, 1j], 1]]]", r"drone 0, waypoint 1: y 1j is not a number"),
    ("[[[[0, 0], 1], [[1e999, 0], 1]]]", r"drone 0, waypoint 1: the point \(inf, 0\) is not a finite coordinate"),
    ("[[[[0, 0], 1], [[2e6, 0], 1]]]", r"the point \(2000000\.0, 0\) is not a finite coordinate within 1e\+06 m"),
    ("[[[[0, 0], 1e9], [[0, 0], 1]]]", r"drone 0, waypoint 0: wait 1000000000\.0 s must be a hover time with "
                                      r"wait >= 0 and at most 86400 s"),
])
def test_plan_coordinates_must_be_real_numbers_at_sensible_magnitudes(tmp_path, text, pattern):
    path = tmp_path / "plan.txt"
    path.write_text(text)
    with pytest.raises(MsetPlanError, match=pattern):
        load_mset_plan_file(path)


def test_a_400_digit_coordinate_is_shown_briefly_in_one_line(tmp_path, capsys):
    path = tmp_path / "plan.txt"
    path.write_text("[[[[0, 0], 1], [[" + "9" * 400 + ", 0], 1]]]")
    with pytest.raises(MsetPlanError, match=r"drone 0, waypoint 1: the point \(9{21}\.\.\., 0\) is not a finite "
                                            r"coordinate"):
        load_mset_plan_file(path)
    assert main(["run", "--plans", str(path), "--drones", "1", "--policy", "epos"]) == 2
    err = one_line_error(capsys, "run")
    assert "drone 0, waypoint 1: the point (999" in err and len(err) < 300


def test_the_first_epos_input_found_is_read_or_refused_never_passed_over(tmp_path, monkeypatch, capsys):
    """The working directory wins, as for the Java tool: a pipe or folder named like the
    shuffleFile there is refused, not skipped for a copy beside the configuration; likewise a file
    named like the dataset folder."""
    conf, data = _epos_case(tmp_path / "conf")
    conf.write_text(conf.read_text() + "numAgents=2\nshuffleFile=perm.txt\n")
    (conf.parent / "perm.txt").write_text("1\n0\n")  # beside the configuration: not the one meant
    monkeypatch.chdir(tmp_path)
    os.mkfifo(tmp_path / "perm.txt")
    assert main(["epos", str(conf), "--out", "out"]) == 2
    assert f"{tmp_path / 'perm.txt'}: cannot read the file (not a regular file, but a pipe" in one_line_error(capsys,
                                                                                                           "epos")
    (tmp_path / "perm.txt").unlink()
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "mine").write_text("not a folder\n")
    assert main(["epos", str(conf), "--out", "out"]) == 2
    assert f"{tmp_path / 'datasets' / 'mine'} is not a folder" in one_line_error(capsys, "epos")
    assert not (tmp_path / "out").exists()


def test_an_invisible_character_in_an_epos_number_is_shown(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    conf, data = _epos_case(tmp_path)
    (data / "goal.target").write_text("0,1,2,3\u00a0\n")
    assert main(["epos", str(conf), "--out", "out"]) == 2
    assert "value 4 '3\\xa0' is not a number" in one_line_error(capsys, "epos")
    conf.write_text(conf.read_text().replace("numIterations=2", "numIterations=\u20072"))
    assert main(["epos", str(conf), "--out", "out"]) == 2
    assert "numIterations = '\\u20072' must be an integer" in one_line_error(capsys, "epos")


def test_code_in_a_plan_file_is_named_plainly(tmp_path, capsys):
    plan = tmp_path / "plan.txt"
    plan.write_text("[[[[0, 0], 1], [[0.1, 0.1], float('nan')]]]\n")
    assert main(["run", "--plans", str(plan), "--drones", "1", "--policy", "epos"]) == 2
    err = one_line_error(capsys, "run")
    assert f"{plan}:1: not a Python literal" in err and "a call such as float('nan') is code" in err
    assert "object at 0x" not in err


def test_a_cut_model_zip_is_named_plainly(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")  # the loader of SB3 zips (the rl extra)
    cut = tmp_path / "model.zip"
    cut.write_bytes(b"PK\x03\x04" + bytes(100))  # the start of a zip, no directory
    assert main(["run", "--policy", str(cut), "--trust-model"]) == 2
    assert f"{cut}: not a zip archive (cut short or damaged?)" in one_line_error(capsys, "run")
