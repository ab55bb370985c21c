"""The files of a sweep folder are never turned against the user: a planted link is refused or
replaced, never followed; a pipe or an oversized file is a one-line error, never a hang; only the
package's own temporary files are deleted."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
import signal

import pytest

from mset_env import bench, files
from mset_env.cli import main

pytestmark = pytest.mark.skipif(os.name != "posix", reason="links, pipes and flock are POSIX")

SMALL = ["--methods", "random", "--drones", "1", "--maps", "0-1", "--max-cycles", "5", "--workers", "1"]
TINY = bench.SweepConfig(methods=("random",), drones=(1,), maps=(0, 1), max_cycles=5)
RESULTS = ["results.csv", "results.parquet", "provenance.json", "summary.md", "figure-testbed.png"]


class _Hung(Exception):
    """Raised by the alarm: a reader waited on a file (no OSError, which the sweep would report)."""


@contextlib.contextmanager
def _deadline(seconds=20):
    def fail(*_):
        raise _Hung(f"still waiting after {seconds} s")

    previous = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _refused(capsys, command, out, *args):
    """Run ``mset <command>`` into ``out``, which must fail at once with one line on stderr."""
    with _deadline():
        assert main([command, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def target(tmp_path):
    """A file of the user's outside the sweep's folder, which a planted link points at."""
    path = tmp_path / "precious.txt"
    path.write_text("the user's own data\n")
    return path


def test_planted_links_at_every_name_of_a_sweep_leave_their_targets_untouched(tmp_path, capsys, target):
    out = tmp_path / "out"
    out.mkdir()
    for name in [".lock", "runs.jsonl", *RESULTS]:
        (out / name).symlink_to(target)
    err = _refused(capsys, "bench", out, *SMALL)
    assert f"{out / '.lock'}: cannot lock the output folder: a symbolic link, which is never written through" in err
    (out / ".lock").unlink()
    err = _refused(capsys, "bench", out, *SMALL)
    assert f"{out / 'runs.jsonl'}: cannot open the finished runs: a symbolic link, which is never written " \
        "through" in err
    (out / "runs.jsonl").unlink()
    bench.sweep(TINY, out, workers=1, progress=False, report=True)  # the results' links are replaced
    assert target.read_text() == "the user's own data\n"
    written = [".lock", "runs.jsonl", *RESULTS]
    if importlib.util.find_spec("pyarrow") is None:  # results.parquet is written only with pyarrow
        written.remove("results.parquet")
    for name in written:
        assert (out / name).is_file() and not (out / name).is_symlink(), name


def test_planted_links_in_the_demos_folder_leave_their_targets_untouched(tmp_path, capsys, target, monkeypatch):
    monkeypatch.setitem(bench.PRESETS, "quick", TINY)  # the demo's sweep, small
    out = tmp_path / "demo"
    out.mkdir()
    (out / ".lock").symlink_to(target)
    err = _refused(capsys, "demo", out, "--workers", "1", "--no-animation")
    assert f"{out / '.lock'}: cannot lock the output folder" in err and target.read_text() == "the user's own data\n"


@pytest.mark.slow
def test_the_demos_animation_replaces_a_planted_link(tmp_path, target, monkeypatch):
    monkeypatch.setitem(bench.PRESETS, "quick", TINY)
    out = tmp_path / "demo"
    out.mkdir()
    for name in [*RESULTS, "epos-pf.gif"]:
        (out / name).symlink_to(target)
    assert main(["demo", "--out", str(out), "--workers", "1"]) == 0
    assert target.read_text() == "the user's own data\n"
    assert all((out / name).is_file() and not (out / name).is_symlink() for name in [*RESULTS, "epos-pf.gif"])


@pytest.mark.parametrize("name", [".lock", "runs.jsonl"])
def test_a_pipe_in_place_of_a_file_written_in_place_is_a_one_line_error(tmp_path, capsys, name):
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / name)
    err = _refused(capsys, "bench", out, *SMALL)
    assert f"{out / name}: " in err and "not a regular file, but a pipe" in err
    # With a reader on the pipe (a process waiting on it), the pipe is still refused, not written.
    reader = os.open(out / name, os.O_RDONLY | os.O_NONBLOCK)
    try:
        err = _refused(capsys, "bench", out, *SMALL)
        assert "not a regular file, but a pipe" in err and os.read(reader, 100) == b""
    finally:
        os.close(reader)


def test_other_files_in_place_of_the_lock_and_the_runs_are_refused(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    (out / ".lock").mkdir(parents=True)
    assert "not a regular file, but a folder" in _refused(capsys, "bench", out, *SMALL)
    (out / ".lock").rmdir()
    if os.path.exists("/dev/zero"):
        (out / "runs.jsonl").symlink_to("/dev/zero")
        assert "a symbolic link, which is never written through" in _refused(capsys, "bench", out, *SMALL)
        (out / "runs.jsonl").unlink()
    (tmp_path / "backup.jsonl").write_text("")
    os.link(tmp_path / "backup.jsonl", out / "runs.jsonl")  # a hard link would write into the other name
    assert "a file with 2 names (hard links)" in _refused(capsys, "bench", out, *SMALL)
    (out / "runs.jsonl").unlink()
    bench.sweep(TINY, out, workers=1, progress=False)
    size = (out / "runs.jsonl").stat().st_size
    monkeypatch.setattr(bench, "LIMITS", dataclasses.replace(bench.LIMITS, max_runs_bytes=size - 1))
    err = _refused(capsys, "bench", out, *SMALL)
    assert f"{out / 'runs.jsonl'}: cannot open the finished runs: larger than the " in err and "limit; the file is " \
        "unchanged" in err
    with pytest.raises(bench.OutputError, match="larger than the"):
        bench.load_results(out)
    assert (tmp_path / "backup.jsonl").read_text() == "" and (out / "runs.jsonl").stat().st_size == size


def test_the_lock_holders_pid_is_read_within_its_bound(tmp_path):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_text("7" * 100_000)  # no pid a process could have
    with open(out / ".lock", "rb") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        with pytest.raises(bench.SweepBusyError, match=r"in use by another sweep \(pid unknown\)"):
            bench.sweep(TINY, out, workers=1, progress=False)
    assert (out / ".lock").read_text() == "7" * 100_000  # not emptied: the lock was not held


def test_only_the_packages_own_temporary_files_are_deleted(tmp_path, target):
    out = tmp_path / "out"
    out.mkdir()
    mine = [".results.tmp-1234.csv", ".runs.tmp-99.jsonl", "notes.txt", ".summary.md.swp"]
    for name in mine:
        (out / name).write_text("the user's")
    lookalike = files.temporary_name(out / "results.csv")  # named like the package's, but a link
    lookalike.symlink_to(target)
    stale = files.temporary_name(out / "provenance.json")  # left by a sweep killed while writing
    stale.write_text("{")
    bench.sweep(TINY, out, workers=1, progress=False)
    assert all((out / name).read_text() == "the user's" for name in mine)
    assert lookalike.is_symlink() and not stale.exists() and target.read_text() == "the user's own data\n"
