"""The validator's checks hold between samples: two drones passing closer than the separation
between two sample times are refused at their closest approach, accelerations are measured on
the commanded velocity at the command tick (inside minimum-jerk legs too), and a lab cannot check
more coarsely than the tick; the flights the package's own methods and model record are refused
only where they really come too close."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

import mset_env
from mset_env import hardware as hw
from mset_env.policies.policy import flight_env, make_policy
from mset_env.cli import main
from mset_env.hardware.validate import AIRBORNE_M, DOWNWASH_HEIGHT_M
from mset_env.policies.rollout import run_episode
from mset_env.policies.trace import Trace, TraceRecorder

MODES = ["waypoints", "setpoints"]
URIS = [f"radio://0/80/2M/E7E7E7E7E{i}" for i in range(4)]
FAST_LAB = '{"sample_hz": %s, "max_speed_mps": 3, "max_accel_mps2": 10}'


def _trace(positions, dt_s: float, landed=None, arena=(-1.1, -0.75, 1.1, 0.75), top_mps: float = 3.0) -> Trace:
    """A trace of positions ``(T, N, 2)`` whose commands are the positions' differences."""
    pos = np.asarray(positions, dtype=np.float64)
    steps, n = pos.shape[:2]
    commands = np.zeros_like(pos)
    commands[:-1] = np.diff(pos, axis=0) / dt_s
    return Trace(mission="made", arena=arena, dt_s=dt_s, altitude_m=0.5, max_speed_mps=top_mps,
                 agents=[f"drone_{i}" for i in range(n)], times=dt_s * np.arange(steps), positions=pos,
                 velocities=commands, commands=commands,
                 landed=np.zeros((steps, n), bool) if landed is None else np.asarray(landed, bool),
                 sensing_s=np.zeros((steps, n, 1)), battery=np.ones((steps, n)))


def _fly(capsys, tmp_path, trace: Trace, mode: str, *options) -> tuple[int, str]:
    """`mset fly` the trace (in a fresh log folder, ``tmp_path / "log"`` emptied): the exit code and
    the error output."""
    path = trace.save(tmp_path / "trace.json")
    log = tmp_path / "log"
    for old in log.iterdir() if log.exists() else ():
        old.unlink()
    capsys.readouterr()
    code = main(["fly", str(path), "--mode", mode, "--log", str(log), *options])
    return code, capsys.readouterr().err


def _refused(capsys, tmp_path, trace: Trace, mode: str, pattern: str, *options) -> None:
    """Assert the trace is refused with one line matching ``pattern``, and that nothing flew."""
    code, err = _fly(capsys, tmp_path, trace, mode, *options)
    assert code == 2 and re.search(pattern, err) and err.count("\n") == 1, err
    assert not list(tmp_path.glob("log/*"))  # no log opened, no command sent


def _lab(tmp_path, sample_hz) -> str:
    path = tmp_path / f"lab-{sample_hz}.json"
    path.write_text(FAST_LAB % sample_hz)
    return str(path)


def _head_on(offset_m: float, meet_s: float, speed_mps: float = 2.9, dt_s: float = 0.1) -> Trace:
    """drone_0 flies east and drone_1 west at ``speed_mps`` from trace time 0.5 s to 1.1 s, on
    lines ``offset_m`` apart, level with each other at ``meet_s``; they hover before and after."""
    t = np.clip(dt_s * np.arange(int(round(2.0 / dt_s)) + 1), 0.5, 1.1) - meet_s
    x = speed_mps * t
    return _trace(np.stack([np.column_stack([x, np.zeros_like(x)]), np.column_stack([-x, np.full_like(x, offset_m)])],
                           axis=1), dt_s)


@pytest.mark.parametrize("mode", MODES)
def test_a_head_on_crossing_between_10_hz_samples_is_refused_at_its_closest_approach(capsys, tmp_path, mode):
    # They meet at flight time 2.75 s, between the 10 Hz samples at 2.7 and 2.8 s where they are
    # 0.29 m apart either side: a 10 Hz lab passed it. No lab may check more coarsely than the
    # 20 Hz command tick, and the closest approach is found wherever it falls.
    crossing = _head_on(0.0, 0.75)
    _refused(capsys, tmp_path, crossing, mode, r"lab-10\.json: lab sample_hz must be in \[20, 100\] Hz, got 10",
             "--lab", _lab(tmp_path, 10))
    _refused(capsys, tmp_path, crossing, mode, r"plan refused: separation: t = 2.75 s: drone_0 and drone_1 are "
             r"0.000 m apart at their closest \(minimum 0.250 m\)", "--lab", _lab(tmp_path, 20))


@pytest.mark.parametrize("mode", MODES)
def test_a_close_pass_between_20_hz_samples_is_refused_at_its_closest_approach(capsys, tmp_path, mode):
    # 0.21 m apart at flight time 2.725 s; at the samples 2.70 and 2.75 s they are 0.255 m apart.
    passing = _head_on(0.21, 0.725)
    plan = hw.plan_setpoints(passing) if mode == "setpoints" else hw.plan_waypoints(passing)
    at = plan.sample([2.70, 2.725, 2.75])
    assert np.linalg.norm(at[:, 0] - at[:, 1], axis=1) == pytest.approx([0.2552, 0.21, 0.2552], abs=1e-4)
    _refused(capsys, tmp_path, passing, mode, r"plan refused: separation: t = 2.7[23] s: drone_0 and drone_1 are "
             r"0.210 m apart at their closest \(minimum 0.250 m\)", "--max-speed", "3", "--max-accel", "10")
    code, err = _fly(capsys, tmp_path, _head_on(0.26, 0.725), mode, "--max-speed", "3", "--max-accel", "10")
    assert code == 0, err  # 0.26 m apart at the closest: it flies


@pytest.mark.parametrize("mode", MODES)
def test_a_velocity_reversing_every_tick_is_measured_at_the_tick(capsys, tmp_path, mode):
    # +-1 m/s, reversing every 50 ms tick for 2 s: a 10 Hz sample sees the drone where it was.
    x = np.concatenate([np.tile([0.0, 0.05], 20), [0.0]])
    zigzag = _trace(np.column_stack([x, np.zeros_like(x)])[:, None], 0.05, top_mps=1.0)
    _refused(capsys, tmp_path, zigzag, mode, r"lab-10\.json: lab sample_hz must be in \[20, 100\] Hz, got 10",
             "--lab", _lab(tmp_path, 10))
    # Ten reversals of 2 m/s in every 0.5 s.
    _refused(capsys, tmp_path, zigzag, mode, r"plan refused: acceleration: t = 2.50 s: drone_0 accelerates at "
             r"40.00 m/s\^2 over 0.5 s, counting every change of velocity \(limit 2.00 m/s\^2\)")


@pytest.mark.parametrize("dt_s,found", [(0.1, "18.75"), (0.05, "37.50")])
def test_smooth_legs_of_a_tick_or_two_count_their_rise_and_fall(capsys, tmp_path, dt_s, found):
    # East at 0.5 m/s for 1 s, a 0.1 mm wobble keeping every step a leg of its own. Each smooth
    # leg starts and ends at rest, so at the samples it looks like constant speed; inside, its
    # speed rises to 15/8 of the mean and falls back (its peak acceleration 10/sqrt(3) times its
    # length over its duration squared: 28.9 m/s^2 for the 2-tick legs).
    k = int(round(1.0 / dt_s))
    x = np.clip(0.5 * dt_s * np.arange(k + 11), 0.0, 0.5) - 0.25
    y = np.where(np.arange(len(x)) <= k, 1e-4 * (-1.0) ** np.arange(len(x)), 1e-4 * (-1.0) ** k)
    wobble = _trace(np.column_stack([x, y])[:, None], dt_s, top_mps=1.0)
    options = ("--tolerance", "0.00005")
    _refused(capsys, tmp_path, wobble, "waypoints", rf"plan refused: acceleration: t = \d+.\d\d s: drone_0 "
             rf"accelerates at {found} m/s\^2 over 0.5 s, counting every change of velocity", "--smooth", *options)
    for mode in MODES:  # straight legs (or setpoints) fly it at constant speed
        code, err = _fly(capsys, tmp_path, wobble, mode, *options)
        assert code == 0, err


@pytest.mark.parametrize("mode", MODES)
def test_a_drone_landed_from_the_first_step_is_refused_in_one_line(capsys, tmp_path, mode):
    x = np.linspace(-0.5, 0.0, 21)
    pos = np.stack([np.column_stack([x, np.zeros_like(x)]), np.tile([0.5, 0.0], (21, 1))], axis=1)
    grounded = _trace(pos, 0.1, landed=np.tile([False, True], (21, 1)), top_mps=1.0)
    _refused(capsys, tmp_path, grounded, mode, r"^mset fly: drone_1 is landed from the trace's first step: it never "
             r"takes off in the trace, and a flight plan takes off every drone of its trace$")


def _truth(plan, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plan's trajectories sampled every ``step_s``: for each pair ``(i < j)``, the distance
    and the distance across at the moments the separation rule and the downwash rule apply (inf
    elsewhere), both ``(T, P)``."""
    pos = plan.sample(np.arange(0.0, plan.duration_s, step_s))
    iu, ju = np.triu_indices(plan.n_drones, 1)
    gap = pos[:, iu] - pos[:, ju]
    across = np.hypot(gap[..., 0], gap[..., 1])
    distance = np.hypot(across, gap[..., 2])
    airborne = pos[..., 2] > AIRBORNE_M
    either = airborne[:, iu] | airborne[:, ju]
    under = either & (np.abs(gap[..., 2]) < DOWNWASH_HEIGHT_M) & (distance >= hw.TESTBED_LAB.min_separation_m)
    return np.where(either, distance, np.inf), np.where(under, across, np.inf)


@settings(max_examples=100, deadline=None)
@given(speeds=st.tuples(st.floats(0.2, 1.0), st.floats(0.2, 1.0)), heading=st.floats(0.0, 2 * math.pi),
       at_meeting=st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)), moving_steps=st.integers(8, 12),
       dt_s=st.sampled_from([0.05, 0.1]), mode=st.sampled_from(["waypoints", "smooth", "setpoints"]),
       sample_hz=st.floats(20.0, 100.0))
# Side by side at exactly the separation: the sampled truth rounds to 0.24999999999999997 m.
@example(speeds=(0.75, 0.75), heading=0.0, at_meeting=(0.25, 0.0), moving_steps=8, dt_s=0.05, mode="waypoints",
         sample_hz=20.0)
def test_any_pass_closer_than_the_separation_is_refused_and_any_farther_is_accepted(
        speeds, heading, at_meeting, moving_steps, dt_s, mode, sample_hz):
    # Two drones cross on straight lines at up to the lab's top speed (8/15 of it for smooth legs,
    # whose peak speed is 15/8 of their mean), drone_1 at at_meeting from drone_0 when both are
    # halfway. The truth is the flown trajectory sampled every 0.5 ms: it errs by at most the
    # relative speed (6 m/s) times 0.25 ms, 1.5 mm, and only upwards (a sampled minimum is never
    # below the true one). Within a nanometre of the separation (two drones flying side by side at
    # exactly that distance) the rounding of either computation decides, so neither answer is wrong.
    top = 3.0 * (8 / 15 if mode == "smooth" else 1.0)
    moving_s = 0.1 * moving_steps  # long enough for a smooth leg to keep the lab's acceleration
    t = np.clip(dt_s * np.arange(int(round((moving_s + 1.0) / dt_s)) + 1), 0.5, 0.5 + moving_s) - 0.5 - moving_s / 2
    lines = [np.zeros(2), np.array(at_meeting)]
    ways = [np.array([1.0, 0.0]), np.array([math.cos(heading), math.sin(heading)])]
    pos = np.stack([p + top * v * w * t[:, None] for p, v, w in zip(lines, speeds, ways)], axis=1)
    arena = (-3.0, -3.0, 3.0, 3.0)
    trace = _trace(pos, dt_s, arena=arena)
    lab = hw.Lab(arena=arena, max_speed_mps=3.0, max_accel_mps2=10.0, sample_hz=sample_hz, max_deviation_m=1.0)
    plan = {"waypoints": hw.plan_waypoints, "setpoints": hw.plan_setpoints,
            "smooth": lambda tr: hw.plan_waypoints(tr, linear=False)}[mode](trace)
    violations = hw.validate(plan, URIS[:2], lab)
    distance, _ = _truth(plan, 5e-4)
    truth = float(distance.min())
    sep = lab.min_separation_m
    if truth < sep - 1e-9:
        [v] = violations
        assert v.check == "separation" and v.message.startswith("drone_0 and drone_1 are ")
        found = float(re.search(r"are (\d+\.\d+) m apart at their closest", v.message).group(1))
        below = distance[:, 0] < sep
        if np.count_nonzero(np.diff(below.astype(int)) == 1) + below[0] == 1:  # one encounter
            assert found == pytest.approx(truth, abs=2e-3)
        at = plan.sample([v.t_s])[0]  # named at the moment of its closest approach
        assert np.linalg.norm(at[0] - at[1]) == pytest.approx(found, abs=1e-3)
    elif truth > sep + 2e-3:
        assert violations == []


def _record(name: str, n: int, mission_seed: int) -> Trace:
    """A testbed mission flown by method ``name`` in its own action mode and settings, recorded
    every world step (what `mset run --record` writes)."""
    policy = make_policy(name)
    max_cycles, action_mode, env_kwargs = flight_env(policy)
    env = mset_env.parallel_env("testbed", n_drones=n, mission_seed=mission_seed, action_mode=action_mode,
                                max_cycles=max_cycles, **env_kwargs)
    recorder = TraceRecorder(env)  # every world step, also of a model that holds a decision for several
    run_episode(env, policy, seed=0, on_step=recorder.on_step)
    trace = recorder.finish(policy=name, seed=0, mission_seed=mission_seed)
    env.close()
    return trace


@pytest.mark.slow
def test_the_packages_own_flights_are_refused_only_where_they_come_too_close():
    sep = hw.TESTBED_LAB.min_separation_m
    refused = 0
    for name in ("epos", "epos-ca", "epos-pf", "greedy-pf", "ppo-testbed"):
        for n in range(1, 5):
            for k in range(10):
                trace = _record(name, n, k)
                for plan in (hw.plan_waypoints(trace), hw.plan_setpoints(trace)):
                    violations = hw.validate(plan, URIS[:n])
                    where = f"{name}, {n} drones, map {k}, {plan.mode}: {[str(v) for v in violations]}"
                    # Sampled every ms, a pair is seen at most 2 m/s x 0.5 ms = 1 mm from its closest.
                    distance, across = _truth(plan, 1e-3)
                    truth = {"separation": distance.min(initial=np.inf), "downwash": across.min(initial=np.inf)}
                    if min(truth.values()) >= sep + 1e-3:
                        assert violations == [], where  # no false refusal
                        continue
                    # A flight that comes too close is refused for it, at its closest approach (other
                    # violations may follow: a drone pushed in a contact strays from its commands).
                    named = {v.check: v for v in violations if v.check in truth}
                    for rule, closest in truth.items():
                        assert rule in named or closest >= sep - 1e-6, where
                        if rule in named:
                            shown = float(re.search(r"(\d+\.\d+) m (apart|from it across)",
                                                    named[rule].message).group(1))
                            # the first encounter's closest approach, seen in the samples
                            assert truth[rule] - 1e-3 <= shown < sep and truth[rule] < sep + 1e-3, where
                    refused += bool(violations)
    # EPOS without collision avoidance does fly drones into each other; the rest rarely come too close.
    assert 0 < refused < 200


@pytest.mark.parametrize("mode", MODES)
def test_a_take_off_and_landing_faster_than_the_limit_are_refused(capsys, tmp_path, mode):
    """A 0.5-s minimum-jerk climb to 0.5 m peaks at 15/8 m/s between the 50-ms samples (they see 1.83)."""
    hover = _trace(np.full((40, 1, 2), [-0.5, 0.0]), 0.1)
    lab = tmp_path / "lab.json"
    lab.write_text('{"sample_hz": 100, "max_speed_mps": 1.874, "max_accel_mps2": 10}')
    _refused(capsys, tmp_path, hover, mode, r"speed: t = 0\.25 s: the take-off of 0\.50 m in 0\.5 s moves at "
             r"1\.88 m/s at its fastest, 15/8 of its mean \(limit 1\.87 m/s\); give it more time \(--takeoff-s\)",
             "--lab", str(lab), "--takeoff-s", "0.5", "--land-s", "0.5")
    _refused(capsys, tmp_path, hover, mode, r"the landing of 0\.50 m in 0\.5 s moves at 1\.88 m/s",
             "--lab", str(lab), "--takeoff-s", "1", "--land-s", "0.5")
    lab.write_text('{"max_speed_mps": 1.875, "max_accel_mps2": 10}')
    code, err = _fly(capsys, tmp_path, hover, mode, "--lab", str(lab), "--takeoff-s", "0.5", "--land-s", "0.5")
    assert code == 0, err


@pytest.mark.parametrize("mode", MODES)
def test_an_acceleration_window_off_the_ticks_is_not_rounded(capsys, tmp_path, mode):
    """One 1.9 m/s jump: 10.8 m/s^2 over a 0.176-s window (it was checked as 9.5 over 0.2 s)."""
    x = np.concatenate([np.zeros(10), 1.9 * 0.05 * np.arange(1, 11), np.full(10, 0.95)]) - 0.5
    jump = _trace(np.column_stack([x, np.zeros_like(x)])[:, None], 0.05)
    lab = tmp_path / "lab.json"
    lab.write_text('{"accel_window_s": 0.176, "max_speed_mps": 3, "max_accel_mps2": 10}')
    _refused(capsys, tmp_path, jump, mode, r"acceleration: .*drone_0 accelerates at 10\.80 m/s\^2 over 0\.176 s",
             "--lab", str(lab))
    lab.write_text('{"accel_window_s": 0.2, "max_speed_mps": 3, "max_accel_mps2": 10}')
    code, err = _fly(capsys, tmp_path, jump, mode, "--lab", str(lab))
    assert code == 0, err


def test_drones_exactly_the_separation_apart_fly():
    """A formation spaced 0.25 m computes as 0.24999999999999997 m in places: that is the
    separation, not a pass closer than it."""
    start = np.array([[0.1, 0.0], [0.35, 0.0], [-0.4, 0.0]])  # 0.35 - 0.1 is 0.24999999999999997
    positions = start[None] + np.linspace(0, 0.3, 31)[:, None, None] * np.array([0.0, 1.0])
    trace = _trace(np.concatenate([positions, np.repeat(positions[-1:], 10, axis=0)]), 0.1)
    assert np.linalg.norm(trace.positions[0, 1] - trace.positions[0, 0]) < 0.25  # rounding below it
    for plan in (hw.plan_waypoints(trace), hw.plan_setpoints(trace)):
        assert hw.validate(plan, URIS[:3]) == []


@pytest.mark.parametrize("mode", MODES)
def test_the_first_of_two_encounters_is_named_with_its_own_closest_approach(mode):
    """Pads 0.2 m apart: the pair is too close from take-off until drone_1 flies off (closest
    0.200 m), then meets again much closer (0.05 m): the first encounter is named."""
    x1 = np.concatenate([np.full(10, 0.2), np.linspace(0.2, 0.5, 11), np.linspace(0.5, 0.05, 11)[1:],
                         np.full(10, 0.05)])
    p0 = np.zeros((len(x1), 2))
    trace = _trace(np.stack([p0, np.column_stack([x1, np.zeros_like(x1)])], axis=1), 0.1)
    plan = hw.plan_waypoints(trace) if mode == "waypoints" else hw.plan_setpoints(trace)
    [v] = [v for v in hw.validate(plan, URIS[:2]) if v.check == "separation"]
    assert "are 0.200 m apart at their closest" in v.message and v.t_s < 2.5, v
