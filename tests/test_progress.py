"""The progress display: tqdm's bar on a terminal, plain lines anywhere else."""

import io

from mset_env.progress import Progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_it_writes_one_plain_line_per_tenth_with_rate_and_time_left():
    out = io.StringIO()
    bar = Progress(40, 4, desc="sweep", unit="runs", stream=out)
    for _ in range(36):
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and lines[0].startswith("sweep: 4/40 runs (10%), 00:00 elapsed, ? runs/s")
    assert lines[-1].startswith("sweep: 40/40 runs (100%)") and len(lines) == 10  # 10 % .. 100 %
    assert all("runs/s" in line and line.endswith(" left") for line in lines)


def test_a_job_stopped_early_ends_with_a_line_of_where_it_stopped_and_its_facts():
    out = io.StringIO()
    bar = Progress(1000, desc="training", unit="timesteps", stream=out, every_s=3600)
    bar.update(5)
    bar.set_postfix({"mismatch": "12.5% {of 1}"})  # braces are text, not a field
    bar.update(5)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[-1].startswith("training: 10/1000 timesteps (1%)")
    assert lines[-1].endswith("left, mismatch 12.5% {of 1}")


def test_on_a_terminal_it_is_a_bar_redrawn_in_place():
    out = _Terminal()
    bar = Progress(10, desc="sweep", unit="runs", stream=out)
    for _ in range(10):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert "\r" in text and "10/10" in text and " runs/s" in text


def test_nothing_to_do_shows_nothing():
    out = io.StringIO()
    Progress(0, desc="sweep", unit="runs", stream=out).close()
    assert out.getvalue() == ""
