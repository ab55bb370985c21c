"""Hardware: traces, flight plans, the pre-flight validator, the cflib and dry-run backends, safety,
and energy from voltage logs. No hardware needed: cflib objects are autospec'd fakes."""

from __future__ import annotations

import csv
import re
from dataclasses import replace
from unittest import mock

import numpy as np
import pytest

import mset_env
from mset_env import hardware as hw
from mset_env.baselines.policy import make_policy
from mset_env.cli import main
from mset_env.hardware.battery import VbatLogError, estimate_energy, estimate_log, load_vbat_log
from mset_env.hardware.flight import load_telemetry, tracking_error
from mset_env.trace import record_episode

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
    assert main(["run", "--drones", "2", "--policy", "random", "--action-mode", "waypoint", "--env",
                 "action_repeat=5", "--max-cycles", "10", "--record", str(tmp_path / "t.json")]) == 2
    assert "record traces with action_repeat=1" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()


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


def _cflib_flight(trace):
    """A plan of the trace and a cflib backend on fakes, with a simulated clock."""
    pytest.importorskip("cflib")
    factory, made = _fake_factory()
    clock = hw.SimulatedClock()
    backend = hw.CflibBackend(URIS, factory=factory, clock=clock, reset_estimators=False)
    return hw.plan_waypoints(trace), backend, clock, made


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
    # Commands leave in time order: every go_to of a drone at the end of its previous leg.
    sent = [e for e in _events(tmp_path / "live") if e["event"] == "go_to" and e["drone"] == "1"]
    starts = np.cumsum([0.0] + [leg.duration_s for leg in plan.drones[1].legs[:-1]]) + plan.takeoff_s
    np.testing.assert_allclose([float(e["t_s"]) for e in sent], starts, atol=0.051)  # the flight loop ticks every 50 ms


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
    out.positions[:, 1, 1] += np.clip(np.arange(len(trace.times)) - 100, 0, None) * 0.003  # drifts away
    with pytest.raises(hw.PlanRejected, match=r"geofence: t = .* drone_1 at .* leaves the lab's geofence"):
        hw.check_plan(hw.plan_waypoints(out), URIS)
    fast = replace(plan, drones=[replace(d, legs=[replace(leg, duration_s=leg.duration_s / 20) for leg in d.legs])
                                 for d in plan.drones])
    first = hw.validate(fast, URIS)[0]
    assert first.check in ("speed", "acceleration") and "limit" in first.message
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
    assert "tolerance_m must be a positive number, got -1.0" in capsys.readouterr().err
    assert main(["fly", str(trace_file), "--margin", "-0.1", "--log", str(tmp_path / "f")]) == 2
    assert "lab margin_m must be >= 0, got -0.1" in capsys.readouterr().err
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
    instant = tmp_path / "instant.csv"  # sags and recovers within one instant: no airborne time
    instant.write_text("".join(f'{t},0,1,({v},),"idle"\n' for t, v in zip([0, 0, 1, 2, 3, 4, 5, 6],
                                                                          [3.4] + [3.8] * 7)))
    assert main(["energy", str(instant)]) == 2
    assert "drone 1: the voltage sags at t = 0 s and recovers at once" in capsys.readouterr().err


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
    (b"", r"bad.csv:0: no voltage samples"),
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
