"""Hardware: traces, flight plans, the pre-flight validator, the cflib and dry-run backends, safety,
and energy from voltage logs. No hardware needed: cflib objects are autospec'd fakes."""

from __future__ import annotations

import csv
import json
import math
import os
import re
from dataclasses import replace
from unittest import mock

import numpy as np
import pytest

import mset_env
from mset_env import hardware as hw
from mset_env.policies.policy import make_policy
from mset_env.cli import main
from mset_env.hardware.battery import VbatLogError, estimate_energy, estimate_log, load_vbat_log
from mset_env.hardware.flight import load_telemetry, tracking_error
from mset_env.policies.trace import record_episode

from conftest import SHARED

URIS = [f"radio://0/80/2M/E7E7E7E7E{i}" for i in range(4)]
REFERENCE_LOG = SHARED / "reference" / "mset" / "hardware" / "eval_4dronescdca_new2.log.csv"


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory):
    """A recorded 4-drone EPOS-PF testbed mission, through the CLI."""
    path = tmp_path_factory.mktemp("trace") / "pf4.json"
    assert main(["run", "--drones", "4", "--policy", "epos-pf", "--mission-seed", "0", "--seed", "0",
                 "--record", str(path), "--json"]) == 0
    return path


@pytest.fixture(scope="module")
def trace(trace_file):
    return hw.load_trace(trace_file)


def _events(folder):
    with (folder / "events.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_a_trace_round_trips_and_matches_the_episode(trace, tmp_path):
    assert trace.n_drones == 4 and trace.report["completed"] is True
    assert trace.positions.shape == (len(trace.times), 4, 2) and len(trace.actions) == len(trace.times) - 1
    env = mset_env.parallel_env("testbed", n_drones=4, mission_seed=0)
    again = record_episode(env, make_policy("epos-pf"), seed=0)
    np.testing.assert_allclose(again.positions, trace.positions, atol=1e-6)  # file rounding only
    # Commands are the velocities actually commanded (m/s, within the top speed).
    assert np.abs(trace.commands).max() <= trace.max_speed_mps + 1e-9 and np.abs(trace.commands).max() > 0
    back = hw.load_trace(trace.save(tmp_path / "t.json"))
    np.testing.assert_array_equal(back.landed, trace.landed)
    assert back.actions == trace.actions


def test_traces_are_recorded_per_world_step(tmp_path, capsys):
    """A decision held for five world steps is five rows of the trace, each with the decision's
    action and the world's command at that step; the trace replays the flight as recorded."""
    assert main(["run", "--drones", "2", "--policy", "random", "--action-mode", "waypoint", "--env",
                 "action_repeat=5", "--max-cycles", "10", "--record", str(tmp_path / "t.json")]) == 0
    trace = hw.load_trace(tmp_path / "t.json")
    assert len(trace.times) == 51 and np.allclose(np.diff(trace.times), 0.1)  # 10 decisions x 5 world steps
    assert len(trace.actions) == 50
    assert all(trace.actions[k] == trace.actions[k - k % 5] for k in range(50))  # one decision, five steps
    assert trace.actions[0] != trace.actions[5] or trace.actions[5] != trace.actions[10]
    # The recorded positions are where the recorded commands took the drones (within the tracking lag).
    flown = trace.positions[0] + np.cumsum(trace.commands[:-1] * 0.1, axis=0)
    assert np.abs(flown - trace.positions[1:]).max() < 0.05
    for mode in ("waypoints", "setpoints"):
        assert main(["fly", str(tmp_path / "t.json"), "--log", str(tmp_path / mode), "--mode", mode]) == 0


def test_waypoints_stay_within_the_tolerance_of_the_trace(trace):
    plan = hw.plan_waypoints(trace, tolerance_m=0.02)
    steps = len(trace.times)
    assert all(0 < len(d.legs) < steps / 10 for d in plan.drones)  # a real compression
    for i, d in enumerate(plan.drones):
        end = int(np.argmax(trace.landed[:, i])) if trace.landed[:, i].any() else steps - 1
        tau = trace.times[: end + 1]
        expected = plan.sample(plan.takeoff_s + tau - trace.times[0])[:, i]
        err = np.hypot(*(expected[:, :2] - trace.positions[: end + 1, i]).T)
        assert err.max() <= 0.02 + 1e-9
        assert np.allclose(expected[:, 2], plan.altitude_m)
        assert sum(leg.duration_s for leg in d.legs) == pytest.approx(tau[-1] - tau[0])
    assert hw.validate(plan, URIS) == []


def _fake_factory():
    """A cflib Swarm factory whose SyncCrazyflie and Crazyflie parts are autospec'd fakes."""
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.commander import Commander
    from cflib.crazyflie.high_level_commander import HighLevelCommander
    from cflib.crazyflie.localization import Localization
    from cflib.crazyflie.log import Log
    from cflib.crazyflie.platformservice import PlatformService
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
    from cflib.utils.callbacks import Caller

    made = {}

    class Factory:
        def construct(self, uri):
            scf = mock.create_autospec(SyncCrazyflie, instance=True)
            cf = mock.create_autospec(Crazyflie, instance=True)
            cf.link = None
            cf.high_level_commander = mock.create_autospec(HighLevelCommander, instance=True)
            cf.commander = mock.create_autospec(Commander, instance=True)
            cf.platform = mock.create_autospec(PlatformService, instance=True)
            cf.loc = mock.create_autospec(Localization, instance=True)
            cf.log = mock.create_autospec(Log, instance=True)
            cf.log.add_config.side_effect = lambda conf: setattr(conf, "cf", cf)
            cf.connection_lost = mock.create_autospec(Caller, instance=True)
            scf.cf = cf
            made[uri] = scf
            return scf

    return Factory(), made


class PadEstimates(hw.SimulatedClock):
    """A simulated clock whose first tick delivers each fake drone's position estimate through its
    log configuration, as a Crazyflie on its pad would (``pads`` by URI; None sends nothing)."""

    def __init__(self, made, pads):
        super().__init__()
        self.made, self.pads, self.sent = made, pads, False

    def sleep(self, seconds):
        super().sleep(seconds)
        if not self.sent:
            self.sent = True
            for uri, pad in self.pads.items():
                if pad is not None:
                    conf = self.made[uri].cf.log.add_config.call_args.args[0]
                    conf.data_received_cb.call(0, {"pm.vbat": 4.1, "stateEstimate.x": pad[0],
                                                   "stateEstimate.y": pad[1], "stateEstimate.z": 0.0}, conf)


def _cflib_flight(trace, pads=None):
    """A plan of the trace and a cflib backend on fakes, with a simulated clock; the drones report
    positions ``pads`` (by URI) before arming, their planned starts by default."""
    pytest.importorskip("cflib")
    factory, made = _fake_factory()
    plan = hw.plan_waypoints(trace)
    clock = PadEstimates(made, pads or {uri: d.start for uri, d in zip(URIS, plan.drones)})
    backend = hw.CflibBackend(URIS, factory=factory, clock=clock, reset_estimators=False)
    return plan, backend, clock, made


def test_cflib_backend_sends_the_exact_command_sequence(trace, tmp_path):
    plan, backend, clock, made = _cflib_flight(trace)
    result = hw.fly(plan, backend, tmp_path / "live", clock=clock)
    assert result.completed
    for uri, d in zip(URIS, plan.drones):
        scf = made[uri]
        scf.open_link.assert_called_once_with()
        scf.close_link.assert_called_once_with()
        cf = scf.cf
        cf.platform.send_arming_request.assert_called_once_with(True)
        expected = ([mock.call.takeoff(0.5, 2.0)]
                    + [mock.call.go_to(leg.x, leg.y, leg.z, 0.0, leg.duration_s, relative=False, linear=True)
                       for leg in d.legs]
                    + [mock.call.land(0.0, 2.0)])
        assert cf.high_level_commander.mock_calls == expected
        # The legs replay the trace: from the pad, at the drone's speed, to where it landed.
        i = URIS.index(uri)
        last = d.legs[-1]
        assert d.start == pytest.approx(tuple(trace.positions[0, i]))
        hops = np.diff([d.start] + [(leg.x, leg.y) for leg in d.legs], axis=0)
        speeds = np.hypot(*hops.T) / [leg.duration_s for leg in d.legs]
        assert speeds.max() <= trace.max_speed_mps * 1.05
        landed_at = trace.positions[int(np.argmax(trace.landed[:, i]))] if trace.landed[:, i].any() else None
        assert landed_at is not None and np.hypot(last.x - landed_at[i, 0], last.y - landed_at[i, 1]) < 1e-6
        cf.commander.send_notify_setpoint_stop.assert_called_once_with()
        conf = cf.log.add_config.call_args.args[0]
        assert conf.period_in_ms == 100 and [v.name for v in conf.variables] == [
            "pm.vbat", "stateEstimate.x", "stateEstimate.y", "stateEstimate.z"]
        cf.loc.send_emergency_stop.assert_not_called()
    # Commands leave in time order, on time: every go_to of a drone at the end of its previous leg
    # (legs last whole ticks of the flight loop), counted from take-off.
    assert result.start_s == pytest.approx(0.05)  # the pre-arm check waited one tick for the estimates
    sent = [e for e in _events(tmp_path / "live") if e["event"] == "go_to" and e["drone"] == "1"]
    starts = np.cumsum([0.0] + [leg.duration_s for leg in plan.drones[1].legs[:-1]]) + plan.takeoff_s
    np.testing.assert_allclose([float(e["t_s"]) - result.start_s for e in sent], starts, atol=1e-3)


def test_an_exception_mid_flight_lands_every_drone_and_keeps_the_logs(trace, tmp_path):
    plan, backend, clock, made = _cflib_flight(trace)
    made_hlc = made[URIS[2]].cf.high_level_commander
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError("radio dongle unplugged")

    made_hlc.go_to.side_effect = flaky
    with pytest.raises(OSError, match="radio dongle"):
        hw.fly(plan, backend, tmp_path / "crash", clock=clock)
    for uri in URIS:
        hlc = made[uri].cf.high_level_commander
        assert hlc.mock_calls[-1] == mock.call.land(0.0, 2.0)
        made[uri].close_link.assert_called_once_with()
    events = _events(tmp_path / "crash")
    error = next(k for k, e in enumerate(events) if e["event"] == "error")
    assert "radio dongle unplugged" in events[error]["detail"]
    assert sorted(e["drone"] for e in events[error:] if e["event"] == "land") == ["0", "1", "2", "3"]
    # The dry-run backend logs telemetry: complete up to the failure, then the drones come down.
    class Failing(hw.DryRunBackend):
        def go_to(self, i, *args):
            if self.clock.now() > 30.0:
                raise RuntimeError("lost position estimate")
            super().go_to(i, *args)

    dry = Failing(URIS, [d.start for d in plan.drones])
    with pytest.raises(RuntimeError, match="lost position estimate"):
        hw.fly(plan, dry, tmp_path / "dry-crash")
    tel = load_telemetry(tmp_path / "dry-crash" / "telemetry.csv")
    for i, rows in tel.items():
        assert np.allclose(np.diff(rows[:, 0]), 0.1, atol=1e-6)  # no gap
        assert rows[-1, 0] >= 30.0 and rows[-1, 4] == pytest.approx(0.0, abs=1e-9)  # on the ground
    assert [e["event"] for e in _events(tmp_path / "dry-crash")][-1] == "land"


def test_ctrl_c_lands_everyone_and_a_second_ctrl_c_stops_the_motors(trace, tmp_path):
    plan = hw.plan_waypoints(trace)

    class Interrupting(hw.SimulatedClock):
        def __init__(self, at):
            super().__init__()
            self.at = list(at)

        def sleep(self, seconds):
            super().sleep(seconds)
            if self.at and self.t >= self.at[0]:
                self.at.pop(0)
                raise KeyboardInterrupt

    clock = Interrupting([20.0])
    dry = hw.DryRunBackend(URIS, [d.start for d in plan.drones], clock=clock)
    with pytest.raises(KeyboardInterrupt):
        hw.fly(plan, dry, tmp_path / "once")
    names = [(c[1], c[2]) for c in dry.commands if c[0] >= 20.0]
    assert sorted(names) == [(i, "land") for i in range(4) if plan.drones[i].land_at_s > 20.0]
    assert np.allclose(dry.pos[:, 2], 0.0)

    clock = Interrupting([20.0, 21.0])
    dry = hw.DryRunBackend(URIS, [d.start for d in plan.drones], clock=clock)
    with pytest.raises(KeyboardInterrupt):
        hw.fly(plan, dry, tmp_path / "twice")
    assert sorted(c[1] for c in dry.commands if c[2] == "emergency_stop") == [0, 1, 2, 3]
    assert "second Ctrl-C: emergency stop" in {e["detail"] for e in _events(tmp_path / "twice")}


def test_low_battery_lands_that_drone_and_a_lost_link_is_handled(trace, tmp_path):
    plan = hw.plan_waypoints(trace)
    starts = [d.start for d in plan.drones]
    low = hw.DryRunBackend(URIS, starts, battery_fraction=[1.0, 0.06, 1.0, 1.0])
    result = hw.fly(plan, low, tmp_path / "low", hw.Safety(low_battery_v=3.4))
    assert result.landed_early == [1] and not result.completed
    landed = next(c[0] for c in low.commands if c[1] == 1 and c[2] == "land")
    assert landed < plan.drones[1].land_at_s - 1
    assert any("battery below 3.4 V" in e["detail"] for e in _events(tmp_path / "low"))

    cont = hw.DryRunBackend(URIS, starts, fail_links={2: 10.0})
    result = hw.fly(plan, cont, tmp_path / "cont", hw.Safety(on_link_lost="continue"))
    assert result.lost == [2]
    assert [c[0] for c in cont.commands if c[1] == 1 and c[2] == "land"] == [pytest.approx(plan.drones[1].land_at_s)]
    land = hw.DryRunBackend(URIS, starts, fail_links={2: 10.0})
    hw.fly(plan, land, tmp_path / "land", hw.Safety(on_link_lost="land"))
    assert all(c[0] < 10.2 for c in land.commands if c[2] == "land")
    assert "link_lost" in {e["event"] for e in _events(tmp_path / "land")}
    with pytest.raises(ValueError, match="on_link_lost"):
        hw.Safety(on_link_lost="panic")


def test_plans_that_break_the_rules_are_refused_naming_the_first_violation(trace):
    plan = hw.plan_waypoints(trace)
    with pytest.raises(hw.PlanRejected, match="uris: 3 URI"):
        hw.check_plan(plan, URIS[:3])
    with pytest.raises(hw.PlanRejected, match="is given to drone 0 and drone 1"):
        hw.check_plan(plan, [URIS[0]] * 2 + URIS[2:])
    with pytest.raises(hw.PlanRejected, match="'E7E7' is not a Crazyflie link URI"):
        hw.check_plan(plan, ["E7E7"] + URIS[1:])
    # Drone 1 flies drone 0's path: separation broken at take-off... from a shifted pad.
    clash = replace(trace, positions=trace.positions.copy())
    clash.positions[:, 1] = trace.positions[:, 0] + [0.1, 0.0]
    with pytest.raises(hw.PlanRejected, match=r"separation: t = 0\.\d+ s: drone_0 and drone_1 are 0\.100 m apart"):
        hw.check_plan(hw.plan_waypoints(clash), URIS)
    out = replace(trace, positions=trace.positions.copy())
    # Drone 1 drifts down, out of the lab past the wall beside it, away from the other drones (so
    # that no other rule breaks first).
    out.positions[:, 1, 1] -= np.clip(np.arange(len(trace.times)) - 100, 0, None) * 0.003
    with pytest.raises(hw.PlanRejected, match=r"geofence: t = .* drone_1 at .* leaves the lab's geofence"):
        hw.check_plan(hw.plan_waypoints(out), URIS)
    def faster(factor, ticks):
        """The plan with every leg ``factor`` times shorter, rounded up to whole ticks if ``ticks``."""
        def duration(s):
            return max(1, math.ceil(s / factor / 0.05 - 1e-6)) * 0.05 if ticks else s / factor
        return replace(plan, drones=[replace(d, legs=[replace(leg, duration_s=duration(leg.duration_s))
                                                      for leg in d.legs], land_at_s=plan.takeoff_s
                                             + sum(duration(leg.duration_s) for leg in d.legs)) for d in plan.drones])

    first = hw.validate(faster(20, ticks=True), URIS)[0]
    assert first.check in ("speed", "acceleration") and "limit" in first.message
    first = hw.validate(faster(20, ticks=False), URIS)[0]
    assert first.check == "plan" and "not a whole number of the flight loop's 0.05 s ticks" in first.message
    with pytest.raises(hw.PlanRejected, match="battery: drone_0's flight lasts .* s; 166 J"):
        hw.check_plan(plan, URIS, hw.Lab(start_charge=0.25))
    # Violations come in time order, the first one named in the message.
    many = hw.validate(hw.plan_waypoints(out), URIS[:3])
    assert many[0].check == "uris" and [v.t_s for v in many[1:]] == sorted(v.t_s for v in many[1:])


def test_a_dry_run_follows_the_trace(trace, tmp_path):
    plan = hw.plan_waypoints(trace)
    result = hw.fly(plan, hw.DryRunBackend(URIS, [d.start for d in plan.drones]), tmp_path / "dry")
    assert result.completed and result.duration_s == pytest.approx(plan.duration_s, abs=0.1)
    errors = tracking_error(trace, plan, load_telemetry(tmp_path / "dry" / "telemetry.csv"))
    assert len(errors) == 4 and all(e["rms_m"] < 0.015 and e["max_m"] <= 0.025 for e in errors.values())
    setpoints = hw.plan_setpoints(trace)
    hw.fly(setpoints, hw.DryRunBackend(URIS, [d.start for d in setpoints.drones]), tmp_path / "sp")
    errors = tracking_error(trace, setpoints, load_telemetry(tmp_path / "sp" / "telemetry.csv"))
    assert all(e["rms_m"] < 0.04 for e in errors.values())
    # The dry run's voltages give back the power model it drained the battery with.
    for d in estimate_log(tmp_path / "dry" / "telemetry.csv"):
        assert d.power_w == pytest.approx(7.93, rel=0.02) and d.resistance_ohm == pytest.approx(0.2, rel=0.05)


def test_mset_fly_cli(trace_file, tmp_path, capsys):
    assert main(["fly", str(trace_file), "--log", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("dry run: 4 drones") and out.count("RMS") == 4 and "completed" in out
    assert main(["fly", str(trace_file), "--min-separation", "0.5", "--log", str(tmp_path / "b")]) == 2
    assert "plan refused: separation" in capsys.readouterr().err and not (tmp_path / "b").exists()
    assert main(["fly", str(trace_file), "--live", "--log", str(tmp_path / "c")]) == 2
    assert "--live needs --uris" in capsys.readouterr().err
    assert main(["fly", str(trace_file), "--tolerance", "-1", "--log", str(tmp_path / "e")]) == 2
    assert "tolerance_m must be a number in (0, 1], got -1.0" in capsys.readouterr().err
    assert main(["fly", str(trace_file), "--margin", "-0.1", "--log", str(tmp_path / "f")]) == 2
    assert "lab margin_m must be in [0, 1] m, got -0.1" in capsys.readouterr().err
    assert main(["fly", str(trace_file), "--mode", "setpoints", "--uris", *URIS, "--log", str(tmp_path / "d")]) == 0


@pytest.mark.skipif(not REFERENCE_LOG.exists(), reason="needs ../shared/reference")
def test_energy_from_the_real_crazyflie_log(capsys):
    series = load_vbat_log(REFERENCE_LOG)
    assert sorted(series) == ["1", "2", "3", "4"] and all(len(t) > 100 for t, _ in series.values())
    drones = estimate_log(REFERENCE_LOG)
    by = {d.drone: d for d in drones}
    # Drone 4 leaves the ground at about 20 s and is back at about 50 s (its voltage sags and recovers).
    assert by["4"].takeoff_s == pytest.approx(19.5, abs=1.5) and by["4"].landing_s == pytest.approx(50.5, abs=1.5)
    assert all(60 < d.airborne_s < 105 for k, d in by.items() if k != "4")
    assert all(d.rms_v < 0.05 and 3.0 < d.power_w < 20.0 and 0.05 < d.resistance_ohm < 0.5 for d in drones)
    comparison = hw.compare_with_model(drones)
    assert 0.5 < sum(d.energy_j for d in drones) / sum(comparison.model_energy_j) < 2.0
    assert 0.05 < comparison.fitted_efficiency < 0.5
    assert main(["energy", str(REFERENCE_LOG)]) == 0
    out = capsys.readouterr().out
    assert "fitted to this log: efficiency" in out and out.count("\n") == 7


def test_bad_voltage_logs_name_the_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text('0.5,0,1,(3.81,),"idle"\n0.6,0,1,(volts,),"idle"\n')
    with pytest.raises(VbatLogError, match=r"bad.csv:2: expected"):
        load_vbat_log(bad)
    bad.write_text('0.5,0,1,(38.1,),"idle"\n')
    assert main(["energy", str(bad)]) == 2
    assert "bad.csv:1: battery voltage 38.1 V" in capsys.readouterr().err
    assert main(["energy", str(tmp_path / "missing.csv")]) == 2
    flat = tmp_path / "flat.csv"
    flat.write_text("".join(f'{t},0,1,(3.8,),"idle"\n' for t in range(10)))
    with pytest.raises(VbatLogError, match="drone 1: the voltage never drops"):
        estimate_log(flat)
    with pytest.raises(ValueError, match="at least 3"):
        estimate_energy([0, 1], [3.8, 3.4])
    # Sags and recovers within one instant: a log cannot say so (its times increase), an array can.
    times, volts = [0, 0, 1, 2, 3, 4, 5, 6], [3.4] + [3.8] * 7
    with pytest.raises(ValueError, match="drone 0: the voltage sags at t = 0 s and recovers at once"):
        estimate_energy(times, volts)
    instant = tmp_path / "instant.csv"
    instant.write_text("".join(f'{t},0,1,({v},),"idle"\n' for t, v in zip(times, volts)))
    assert main(["energy", str(instant)]) == 2
    assert "instant.csv:2: time '0' s of drone 1 does not follow its previous sample" in capsys.readouterr().err


TELEMETRY = "t_s,drone,uri,vbat_v,x_m,y_m,z_m\n" + "".join(
    f"{k / 10:.1f},0,radio://0/80/2M/E7E7E7E7E0,{4.1 - (0.3 if 5 <= k < 20 else 0) - k / 1000:.4f},0,0,0.5\n"
    for k in range(30))
MSET_LOG = "".join(f'{k / 2},{k},1,({3.9 - (0.3 if 4 <= k < 12 else 0) - k / 1000:.4f},),"idle"\n' for k in range(16))


@pytest.mark.parametrize("content,pattern", [
    (bytes(range(256)) * 4, r"bad.csv:2: not a text log \(byte 0x80 is not UTF-8\)"),
    (MSET_LOG.encode()[:100] + b"\xff\xfe" + MSET_LOG.encode()[100:], r"bad.csv:5: not a text log \(byte 0xff"),
    (MSET_LOG[:60].encode() + b"\x00\x00\x01" + MSET_LOG[60:].encode(), r"bad.csv:3: not a text log \(control "
                                                                          r"character '\\x00'\)"),
    (MSET_LOG[:MSET_LOG.index("(", 200) + 4].encode(), r"bad.csv:9: expected elapsed_s,count,id,\(vbat,\),status, "
                                                        r"got '4.0,8,1,\(3.5'"),
    (MSET_LOG[:MSET_LOG.index('"', 200) + 3].encode(), r"bad.csv:9: malformed CSV line \(unexpected end of data; "
                                                        r"cut short\?\)"),
    (TELEMETRY[:TELEMETRY.index("radio", 300) + 8].encode(), r"bad.csv:8: expected t_s,drone,uri,vbat_v,x_m,y_m,z_m, "
                                                              r"got '0.6,0,radio://'"),
    (TELEMETRY.replace("1.2,0", "1.2,0,,", 1).encode(), r"bad.csv:14: expected t_s,drone,uri,vbat_v"),
    (TELEMETRY.split("\n")[0].encode(), r"bad.csv:1: no voltage samples in the log's 1 line"),
    (b"", r"bad.csv: the log is empty \(no voltage samples\)"),
    (TELEMETRY.replace("4.0", "4_0", 1).encode(), r"bad.csv:\d+: expected t_s,drone,uri,vbat_v"),
    (MSET_LOG.replace("3.9", "\u0663.\u0669", 1).encode(), r"bad.csv:1: expected elapsed_s,count,id"),
])
def test_garbage_and_truncated_voltage_logs_name_the_file_and_line(tmp_path, capsys, content, pattern):
    good = tmp_path / "good.csv"
    for text in (TELEMETRY, MSET_LOG):  # the logs the cases below are cut from read fine
        good.write_text(text)
        assert len(estimate_log(good)) == 1
    bad = tmp_path / "bad.csv"
    bad.write_bytes(content)
    with pytest.raises(VbatLogError, match=pattern):
        estimate_log(bad)
    assert main(["energy", str(bad)]) == 2
    err = capsys.readouterr().err
    assert re.search(pattern, err) and "Traceback" not in err


def test_live_backend_waits_for_the_position_estimators():
    pytest.importorskip("cflib")
    from cflib.crazyflie.swarm import Swarm

    class RecordingSwarm(Swarm):  # the real Swarm, minus the estimator wait that needs live logs
        resets = 0

        def reset_estimators(self):
            type(self).resets += 1

    factory, made = _fake_factory()
    backend = hw.CflibBackend(URIS[:2], factory=factory, swarm_cls=RecordingSwarm)
    backend.open(lambda *a: None, lambda *a: None)
    assert RecordingSwarm.resets == 1
    made[URIS[0]].cf.connection_lost.add_callback.assert_called_once()
    backend.close()
    made[URIS[1]].close_link.assert_called_once_with()


def test_the_pre_arm_check_refuses_a_drone_off_its_pad_and_arms_nothing(trace, tmp_path, capsys):
    starts = [d.start for d in hw.plan_waypoints(trace).drones]
    off = dict(zip(URIS, starts))
    off[URIS[2]] = (starts[2][0] + 0.3, starts[2][1])  # put on the wrong spot
    plan, backend, clock, made = _cflib_flight(trace, off)
    with pytest.raises(hw.FlightRefused, match=r"pre-arm check: drone_2 \(radio://0/80/2M/E7E7E7E7E2\) is at "
                                               r"\(.*\) m, 0.300 m from its pad at .* nothing was armed"):
        hw.fly(plan, backend, tmp_path / "off", clock=clock)
    for uri in URIS:
        made[uri].cf.platform.send_arming_request.assert_not_called()
        assert made[uri].cf.high_level_commander.mock_calls == []
        made[uri].close_link.assert_called_once_with()
    assert [e["event"] for e in _events(tmp_path / "off")] == ["refused"]
    silent = dict(zip(URIS, starts))
    silent[URIS[3]] = None  # no position estimate ever arrives
    plan, backend, clock, made = _cflib_flight(trace, silent)
    with pytest.raises(hw.FlightRefused, match=r"no position estimate from drone_3 \(radio://0/80/2M/E7E7E7E7E3\) "
                                               r"within 10 s; nothing was armed"):
        hw.fly(plan, backend, tmp_path / "silent", clock=clock)
    assert clock.now() == pytest.approx(10.0, abs=0.06)
    # The dry run starts its drones where they are put, not necessarily on the plan's pads.
    moved = hw.DryRunBackend(URIS, [starts[0], starts[2], starts[1], starts[3]])
    with pytest.raises(hw.FlightRefused, match="drone_1 .* from its pad"):
        hw.fly(plan, moved, tmp_path / "swapped")
    assert [c[2] for c in moved.commands] == []


class Stuck(hw.DryRunBackend):
    """Simulated drones that ignore go_to legs (a stale position estimate, a controller fault)."""

    def go_to(self, i, x, y, z, duration_s, linear):
        self._record(i, "go_to", x, y, z, duration_s, linear)


class Drifting(hw.DryRunBackend):
    """Simulated drones whose legs end ``offset`` (x, y) beyond where they were sent."""

    offset = (0.0, 0.0)

    def go_to(self, i, x, y, z, duration_s, linear):
        super().go_to(i, x + self.offset[0], y + self.offset[1], z, duration_s, linear)


def test_a_flight_that_strays_from_its_plan_lands_everyone_and_fails(trace, trace_file, tmp_path, capsys,
                                                                     monkeypatch):
    plan = hw.plan_waypoints(trace)
    starts = [d.start for d in plan.drones]
    stuck = Stuck(URIS, starts)
    result = hw.fly(plan, stuck, tmp_path / "stuck")
    assert not result.completed and result.failures
    assert all(re.match(r"drone_\d is 0.1\d\d m from its recorded path at t = \d+.\d\d s \(the lab allows "
                        r"0.100 m\)", f) for f in result.failures)
    failed_at = next(float(e["t_s"]) for e in _events(tmp_path / "stuck") if e["event"] == "failure")
    assert failed_at < 20.0 and sorted(c[1] for c in stuck.commands if c[2] == "land") == [0, 1, 2, 3]
    assert all(c[0] <= failed_at + 0.1 for c in stuck.commands if c[2] == "land")
    assert np.allclose(stuck.pos[:, 2], 0.0)
    # Out of the geofence: every leg ends 0.7 m north, so the drones starting north of the centre
    # cross the fence (1.05 m) while within the widened path allowance.
    drifting = Drifting(URIS, starts)
    drifting.offset = (0.0, 0.7)
    result = hw.fly(plan, drifting, tmp_path / "fence", lab=hw.Lab(max_deviation_m=1.0))
    north = {f"drone_{i}" for i, (_, y) in enumerate(starts) if y > 0}
    assert not result.completed and result.failures
    for failure in result.failures:
        assert failure.split()[0] in north and "left the lab's geofence [-1.40, 1.40] x [-1.05, 1.05]" in failure
    # The CLI's dry run says so and exits 1.
    monkeypatch.setattr(hw.DryRunBackend, "go_to", Stuck.go_to)
    assert main(["fly", str(trace_file), "--log", str(tmp_path / "cli")]) == 1
    captured = capsys.readouterr()
    assert "ended early" in captured.out
    assert re.search(r"mset fly: failed: drone_\d is 0.1\d\d m from its recorded path", captured.err)


def test_the_log_folder_is_checked_before_anything_moves(trace_file, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["fly", str(trace_file), "--log", str(blocker / "logs")]) == 2
    err = capsys.readouterr().err
    assert f"mset fly: cannot write the log folder {blocker / 'logs'} (Not a directory); nothing flew" in err
    assert "told to land" not in err
    assert main(["fly", str(trace_file), "--log", str(blocker)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    first = tmp_path / "first"
    assert main(["fly", str(trace_file), "--log", str(first)]) == 0
    before = (first / "events.csv").read_text()
    assert main(["fly", str(trace_file), "--log", str(first), "--mode", "setpoints"]) == 2
    assert f"mset fly: the log folder {first} is not empty" in capsys.readouterr().err
    assert (first / "events.csv").read_text() == before  # the earlier flight's logs are kept
    assert main(["fly", str(trace_file), "--log", str(first), "--mode", "setpoints", "--overwrite-log"]) == 0
    assert (first / "events.csv").read_text() != before


@pytest.mark.parametrize("kind", ["device", "pipe", "folder", "huge"])
def test_files_that_are_not_bounded_regular_files_are_refused(tmp_path, capsys, kind):
    path = tmp_path / f"{kind}.json"
    if kind == "device":
        path.symlink_to("/dev/zero")
    elif kind == "pipe":
        os.mkfifo(path)
    elif kind == "folder":
        path.mkdir()
    else:
        with path.open("wb") as handle:
            handle.truncate(64 * 2**20 + 1)  # sparse: one byte over the limit
    reason = ("larger than the 64 MB limit" if kind == "huge"
              else f"not a regular file, but a {dict(device='device', pipe='pipe', folder='folder')[kind]}")
    assert main(["fly", str(path), "--log", str(tmp_path / "log")]) == 2
    assert f"{path}: cannot read the trace ({reason})" in capsys.readouterr().err
    if kind != "huge":
        assert main(["fly", "unused.json", "--lab", str(path)]) == 2
        assert f"{path}: cannot read the lab configuration ({reason})" in capsys.readouterr().err
        assert main(["energy", str(path)]) == 2
        assert f"{path}: cannot read the log ({reason})" in capsys.readouterr().err
    assert not (tmp_path / "log").exists()


def test_a_trace_with_more_cells_than_a_mission_may_have_is_refused(tmp_path):
    from mset_env.missions import MAX_CELLS

    step = {"t": 0.0, "position": [[0.0, 0.0]], "velocity": [[0.0, 0.0]], "command": [[0.0, 0.0]],
            "landed": [False], "sensing_s": [[0] * (MAX_CELLS + 1)], "battery": [1.0]}
    data = {"format": "mset-trace/1", "arena": [-1, -1, 1, 1], "dt_s": 0.1, "altitude_m": 0.5, "max_speed_mps": 1.0,
            "agents": ["drone_0"], "steps": [step, {**step, "t": 0.1}]}
    path = tmp_path / "cells.json"
    path.write_text(json.dumps(data))
    with pytest.raises(hw.TraceError, match=rf"step 0: 'sensing_s' has {MAX_CELLS + 1} cells per drone, more than "
                                            rf"the {MAX_CELLS} a mission may have"):
        hw.load_trace(path)


def test_voltage_logs_whose_times_do_not_increase_are_refused(tmp_path, capsys):
    negated = tmp_path / "negated.csv"
    rows = TELEMETRY.splitlines()
    negated.write_text("\n".join([rows[0]] + [("-" + r) if not r.startswith("0.0,") else r for r in rows[1:]]) + "\n")
    with pytest.raises(VbatLogError, match=r"negated.csv:3: time '-0.1' s of drone 0 does not follow its previous "
                                           r"sample at 0.0 s; a log's times increase"):
        load_vbat_log(negated)
    assert main(["energy", str(negated)]) == 2
    assert "negated.csv:3: time '-0.1' s" in capsys.readouterr().err
    good = tmp_path / "good.csv"
    good.write_text(TELEMETRY)
    assert len(estimate_log(good)) == 1
