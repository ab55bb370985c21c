"""The pre-flight validator checks the lab, not the trace: tampered traces, unsafe plans and bad lab
settings are refused in both flight modes, naming the violation, before anything moves; a trace
that is safe for the lab flies as recorded."""

from __future__ import annotations

import json
import re
import tracemalloc
from dataclasses import replace

import numpy as np
import pytest

from mset_env import hardware as hw
from mset_env.cli import main
from mset_env.hardware.flight import load_telemetry
from mset_env.hardware.plan import DronePlan, FlightPlan, Leg

MODES = ["waypoints", "setpoints"]
URIS = [f"radio://0/80/2M/E7E7E7E7E{i}" for i in range(2)]
NAN, INF = float("nan"), float("inf")
S = 5  # the step a tampered field is changed in


@pytest.fixture(scope="module")
def short_text(tmp_path_factory) -> str:
    """A recorded 2-drone EPOS-PF testbed mission of 15 s (151 steps), as JSON text."""
    path = tmp_path_factory.mktemp("trace") / "short.json"
    assert main(["run", "--drones", "2", "--policy", "epos-pf", "--mission-seed", "0", "--seed", "0",
                 "--max-cycles", "150", "--record", str(path), "--json"]) == 0
    return path.read_text()


@pytest.fixture
def data(short_text) -> dict:
    return json.loads(short_text)


def _fly(capsys, tmp_path, data, mode, *options) -> tuple[int, str]:
    """`mset fly` ``data`` written as a trace: the exit code and the error output."""
    path = tmp_path / "trace.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    capsys.readouterr()
    for log in (tmp_path / "log").iterdir() if (tmp_path / "log").exists() else ():
        log.unlink()
    code = main(["fly", str(path), "--mode", mode, "--log", str(tmp_path / "log"), *options])
    return code, capsys.readouterr().err


def _refused(capsys, tmp_path, data, mode, pattern, *options) -> str:
    """Assert ``data`` is refused with an error matching ``pattern`` and that nothing flew."""
    code, err = _fly(capsys, tmp_path, data, mode, *options)
    assert code == 2, err
    assert re.search(pattern, err), err
    assert "Traceback" not in err
    assert not list(tmp_path.glob("log/*"))  # no flight started: no log, no backend, no command
    return err


def _step_field(key, value):
    """Set step S's ``key``: to ``value``, or to what ``value`` (a function) makes of its old value."""
    def edit(d):
        old = d["steps"][S].get(key)
        d["steps"][S][key] = value(old) if callable(value) else value
    return edit


def _entry(key, drone, value, item=None):
    """Set one entry (drone, and item if given) of step S's ``key``."""
    def edit(d):
        target = d["steps"][S][key][drone]
        if item is None:
            d["steps"][S][key][drone] = value
        else:
            target[item] = value
    return edit


def _top(key, value):
    def edit(d):
        if value is _DELETE:
            del d[key]
        else:
            d[key] = value
    return edit


_DELETE = object()


def _landed_again(d):
    for step in d["steps"][S - 2:S]:
        step["landed"][1] = True  # drone_1 lands and, at step S, is airborne again


def _action_on_last(d):
    d["steps"][-1]["action"] = d["steps"][-2]["action"]


def _no_action_at_s(d):
    del d["steps"][S]["action"]


# (name, edit of the trace's JSON, what the error says): every field x {NaN, inf, out of range,
# wrong length or type}. Velocities are not flown, so they have no range beyond being finite.
TAMPERED = [
    ("not-json", lambda d: "{not json", "not JSON"),
    ("format", _top("format", "mset-trace/2"), "not an mset-trace/1 trace"),
    ("no-arena", _top("arena", _DELETE), "missing 'arena'"),
    ("arena-nan", lambda d: d["arena"].__setitem__(0, NAN), r"'arena'\[0\] is nan, not a finite number"),
    ("arena-inf", lambda d: d["arena"].__setitem__(2, INF), r"'arena'\[2\] is inf, not a finite number"),
    ("arena-empty", _top("arena", [1.1, -0.75, -1.1, 0.75]), "'arena' .* is empty"),
    ("arena-wide", _top("arena", [-10, -10, 10, 10]), r"arena: the trace's arena \[-10.00, 10.00\] x \[-10.00, "
                                                      r"10.00\] m does not lie inside the lab's arena "
                                                      r"\[-1.10, 1.10\] x \[-0.75, 0.75\] m"),
    ("arena-length", _top("arena", [-1.1, -0.75, 1.1]), r"'arena' must be \[xmin, ymin, xmax, ymax\]"),
    ("arena-type", _top("arena", "testbed"), r"'arena' must be \[xmin, ymin, xmax, ymax\]"),
    ("dt-nan", _top("dt_s", NAN), "'dt_s' is nan, not a finite number"),
    ("dt-inf", _top("dt_s", INF), "'dt_s' is inf, not a finite number"),
    ("dt-zero", _top("dt_s", 0), r"'dt_s' is 0.0, must be in \[0.001, 1\]"),
    ("dt-negative", _top("dt_s", -0.1), r"'dt_s' is -0.1, must be in \[0.001, 1\]"),
    ("dt-1000", _top("dt_s", 1000), r"'dt_s' is 1000.0, must be in \[0.001, 1\]"),
    ("dt-off-the-times", _top("dt_s", 0.2), r"step 1: 't' = 0.1 s follows 0.0 s; steps must be 'dt_s' = 0.2 s apart"),
    ("dt-type", _top("dt_s", "0.1"), "'dt_s' must be a number, got '0.1'"),
    ("altitude-nan", _top("altitude_m", NAN), "'altitude_m' is nan, not a finite number"),
    ("altitude-inf", _top("altitude_m", INF), "'altitude_m' is inf, not a finite number"),
    ("altitude-negative", _top("altitude_m", -0.5), "'altitude_m' is -0.5, must be positive"),
    ("altitude-low", _top("altitude_m", 0.08), r"altitude: the flight altitude 0.08 m is outside the lab's "
                                                r"altitude band \[0.30, 1.50\] m"),
    ("altitude-high", _top("altitude_m", 5.0), r"altitude: the flight altitude 5.0 m is outside"),
    ("altitude-type", _top("altitude_m", [0.5]), "'altitude_m' must be a number"),
    ("top-speed-nan", _top("max_speed_mps", NAN), "'max_speed_mps' is nan"),
    ("top-speed-inf", _top("max_speed_mps", INF), "'max_speed_mps' is inf"),
    ("top-speed-zero", _top("max_speed_mps", 0), "'max_speed_mps' is 0.0, must be positive"),
    ("top-speed-low", _top("max_speed_mps", 0.01), r"'command' of drone_\d is .* faster than the trace's top "
                                                    r"speed 0.01 m/s"),
    ("top-speed-type", _top("max_speed_mps", "fast"), "'max_speed_mps' must be a number"),
    ("agents-length", _top("agents", ["drone_0"]), r"step 0: 'position' must be \(x, y\) in metres for each "
                                                   r"of the 1 drones"),
    ("agents-repeated", _top("agents", ["drone_0", "drone_0"]), "'agents' must be a list of distinct drone names"),
    ("agents-nan", _top("agents", ["drone_0", NAN]), "'agents' must be a list of distinct drone names"),
    ("agents-type", _top("agents", "drone_0 drone_1"), "'agents' must be a list of distinct drone names"),
    ("steps-length", lambda d: d.__setitem__("steps", d["steps"][:1]), "'steps' must be a list of at least 2 "
                                                                        "steps, got 1 step"),
    ("steps-type", _top("steps", "many"), "'steps' must be a list of at least 2 steps, got 'many'"),
    ("step-type", lambda d: d["steps"].__setitem__(S, [0.5]), "step 5: must be an object"),
    ("seed-nan", _top("seed", NAN), "'seed' must be an integer or null, got nan"),
    ("seed-type", _top("seed", 1.5), "'seed' must be an integer or null, got 1.5"),
    ("mission-seed-type", _top("mission_seed", "0"), "'mission_seed' must be an integer or null"),
    ("mission-type", _top("mission", 3), "'mission' must be a string"),
    ("policy-type", _top("policy", ["epos-pf"]), "'policy' must be a string"),
    ("report-type", _top("report", [1]), "'report' must be an object"),
    ("t-nan", _step_field("t", NAN), "step 5: 't' is nan, not a finite number"),
    ("t-inf", _step_field("t", INF), "step 5: 't' is inf, not a finite number"),
    ("t-negative", lambda d: d["steps"][0].__setitem__("t", -0.1), "step 0: 't' is -0.1, must be >= 0"),
    ("t-jump", _step_field("t", 9.0), r"step 5: 't' = 9.0 s follows 0.4 s; steps must be 'dt_s' = 0.1 s apart"),
    ("t-backwards", _step_field("t", 0.3), r"step 5: 't' = 0.3 s follows 0.4 s"),
    ("t-type", _step_field("t", "0.5"), "step 5: 't' must be a number, got '0.5'"),
    ("t-missing", _step_field("t", None), "step 5: 't' must be a number, got None"),
]
for key, what, low in (("position", r"\(x, y\) in metres", None), ("velocity", r"\(vx, vy\) in m/s", None),
                       ("command", r"\(vx, vy\) in m/s", None), ("sensing_s", "2 lists", None),
                       ("battery", "2 battery fractions", None)):
    vector = key in ("position", "velocity", "command", "sensing_s")
    item = 0 if vector else None
    TAMPERED += [
        (f"{key}-nan", _entry(key, 1, NAN, item), rf"step 5: '{key}' of drone_1 is \[?nan.*, not finite"),
        (f"{key}-inf", _entry(key, 1, -INF, item), rf"step 5: '{key}' of drone_1 is \[?-inf.*, not finite"),
        (f"{key}-length", _step_field(key, lambda old: old[:1]), rf"step 5: '{key}' must be {what}"),
        (f"{key}-type", _step_field(key, "here"), rf"step 5: '{key}' must be {what}.*, got 'here'"),
        (f"{key}-strings", _entry(key, 1, "0.5", item), rf"step 5: '{key}' must be {what}"),
    ]
TAMPERED += [
    ("position-outside", _entry("position", 1, [-2.8, 0.0]),
     r"step 5: 'position' of drone_1 is \[-2.8, 0.0\], outside the trace's arena \[-1.1, 1.1\] x \[-0.75, 0.75\] m"),
    ("command-fast", _entry("command", 1, [0.5, 0.0]), r"step 5: 'command' of drone_1 is \[0.5, 0.0\], faster than "
                                                       r"the trace's top speed 0.1 m/s"),
    ("sensing-negative", _entry("sensing_s", 1, -1.0, 2), r"step 5: 'sensing_s' of drone_1 is \[.*-1.0.*\], negative"),
    ("sensing-ragged", _entry("sensing_s", 1, [0.0] * 5), "step 5: 'sensing_s' must be 2 lists"),
    ("battery-100", lambda d: [s["battery"].__setitem__(0, 100) for s in d["steps"]],
     r"step 0: 'battery' of drone_0 is 100.0, outside \[0, 1\]"),
    ("battery-negative", _entry("battery", 1, -0.1), r"step 5: 'battery' of drone_1 is -0.1, outside \[0, 1\]"),
    ("landed-nan", _entry("landed", 1, NAN), "step 5: 'landed' must be 2 booleans"),
    ("landed-inf", _entry("landed", 1, INF), "step 5: 'landed' must be 2 booleans"),
    ("landed-number", _entry("landed", 1, 1), "step 5: 'landed' must be 2 booleans"),
    ("landed-again", _landed_again, r"step 5: 'landed' of drone_1 is False, false after it had landed"),
    ("landed-length", _step_field("landed", [False]), "step 5: 'landed' must be 2 booleans"),
    ("landed-type", _step_field("landed", "no"), "step 5: 'landed' must be 2 booleans, one per drone, got 'no'"),
    ("action-nan", _entry("action", "drone_0", [NAN, 0.0]), r"step 5: 'action' of drone_0 is \[nan, 0.0\], "
                                                            r"must be two finite numbers"),
    ("action-inf", _entry("action", "drone_0", [0.0, INF]), r"step 5: 'action' of drone_0 is \[0.0, inf\]"),
    ("action-range", _entry("action", "drone_0", 99), r"step 5: 'action' of drone_0 is 99, must be two finite"),
    ("action-length", _entry("action", "drone_0", [0.1]), r"step 5: 'action' of drone_0 is \[0.1\]"),
    ("action-type", _entry("action", "drone_0", "up"), r"step 5: 'action' of drone_0 is 'up'"),
    ("action-agents", _step_field("action", lambda old: {"drone_0": old["drone_0"]}),
     "step 5: 'action' must map each of drone_0, drone_1 to its action"),
    ("action-missing", _no_action_at_s, "step 5: no 'action'; every step but the last carries one"),
    ("action-on-last", _action_on_last, r"step 150: an 'action'; every step but the last carries one"),
    # NumPy would read a JSON true as the number 1.
    ("position-bools", _entry("position", 1, [True, False]), r"step 5: 'position' must be \(x, y\) in metres"),
    ("position-bool", _entry("position", 1, True, 0), r"step 5: 'position' must be \(x, y\) in metres"),
    ("battery-bool", _entry("battery", 0, True), "step 5: 'battery' must be 2 battery fractions"),
    ("sensing-bool", _entry("sensing_s", 0, False, 0), "step 5: 'sensing_s' must be 2 lists"),
    ("deep", lambda d: '{"format": "mset-trace/1", "arena": ' + "[" * 100_000 + "]" * 100_000 + "}",
     r"cannot read the trace \(JSON nested too deeply\)"),
]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name,edit,pattern", TAMPERED, ids=[c[0] for c in TAMPERED])
def test_a_tampered_trace_is_refused_naming_the_problem(capsys, tmp_path, data, mode, name, edit, pattern):
    made = edit(data)
    _refused(capsys, tmp_path, made if isinstance(made, str) else data, mode, pattern)


@pytest.mark.parametrize("mode", MODES)
def test_the_untampered_trace_flies_in_both_modes(capsys, tmp_path, data, mode):
    code, err = _fly(capsys, tmp_path, data, mode)
    assert code == 0, err
    assert (tmp_path / "log" / "telemetry.csv").exists()


def _pair_5cm_apart(d, altitude):
    """drone_1 flies drone_0's path 5 cm to its side, for the whole flight."""
    d["altitude_m"] = altitude
    for step in d["steps"]:
        x, y = step["position"][0]
        step["position"][1] = [x + 0.05, y]
        step["command"][1] = list(step["command"][0])
        step["landed"][1] = step["landed"][0]
    return d


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("altitude,pattern", [
    (NAN, "'altitude_m' is nan"), (-0.5, "'altitude_m' is -0.5, must be positive"),
    (0.08, r"plan refused: altitude: the flight altitude 0.08 m is outside the lab's altitude band"),
    (0.5, r"plan refused: separation: t = 0.\d+ s: drone_0 and drone_1 are 0.050 m apart at their closest "
          r"\(minimum 0.250 m\)"),
])
def test_two_drones_5cm_apart_are_refused_whatever_the_altitude_claims(capsys, tmp_path, data, mode, altitude,
                                                                        pattern):
    _refused(capsys, tmp_path, _pair_5cm_apart(data, altitude), mode, pattern)


def _wander(d, arena):
    """drone_1 wanders off to x = -2.8 m, commands and positions alike."""
    d["arena"], d["max_speed_mps"] = arena, 0.3
    steps = d["steps"]
    x0, y0 = steps[0]["position"][1]
    xs = np.linspace(x0, -2.8, len(steps))
    for k, step in enumerate(steps):
        step["position"][1] = [float(xs[k]), y0]
        step["command"][1] = [float(xs[1] - xs[0]) / d["dt_s"], 0.0] if k < len(steps) - 1 else [0.0, 0.0]
        step["landed"][1] = False
    return d


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("arena,pattern", [
    ([NAN, NAN, NAN, NAN], r"'arena'\[0\] is nan"),
    ([-10, -10, 10, 10], r"arena: the trace's arena \[-10.00, 10.00\] x .* does not lie inside the lab's arena"),
    ([-1.1, -0.75, 1.1, 0.75], r"step \d+: 'position' of drone_1 is \[-1.1\d*, .*\], outside the trace's arena"),
])
def test_a_drone_wandering_off_is_refused_whatever_the_arena_claims(capsys, tmp_path, data, mode, arena, pattern):
    _refused(capsys, tmp_path, _wander(data, arena), mode, pattern)


def _hover_on(d, until_s):
    """The trace, hovering where it ends until ``until_s``."""
    last = d["steps"][-1]
    n = int(round((until_s - last["t"]) / d["dt_s"]))
    action = {a: [0.0, 0.0] for a in d["agents"]}
    last["action"] = action
    for k in range(1, n + 1):
        d["steps"].append({**last, "t": round(last["t"] + k * d["dt_s"], 6), "command": [[0.0, 0.0]] * 2,
                           "action": action})
    del d["steps"][-1]["action"]
    return d


@pytest.mark.parametrize("mode", MODES)
def test_a_flight_longer_than_the_battery_is_refused_whatever_the_trace_says(capsys, tmp_path, data, mode):
    long = _hover_on(data, 680.0)
    for step in long["steps"]:
        step["battery"] = [1.0, 1.0]
    _refused(capsys, tmp_path, long, mode, r"plan refused: battery: drone_0's flight lasts 684.0 s; 2664 J \(a 3330 J "
                                           r"battery at 100% less a 20% reserve\) last at most 340.4 s")
    for step in long["steps"]:
        step["battery"] = [100.0, 100.0]
    _refused(capsys, tmp_path, long, mode, r"step 0: 'battery' of drone_0 is 100.0, outside \[0, 1\]")


@pytest.mark.parametrize("mode", MODES)
def test_the_battery_is_the_labs_and_the_start_charge_the_operators(capsys, tmp_path, data, mode):
    # A hover within the flight-length bound that still needs more than the usable energy.
    _refused(capsys, tmp_path, _hover_on(json.loads(json.dumps(data)), 333.0), mode,
             r"plan refused: battery: t = 337.00 s: drone_0 needs 2672 J, 2664 J are usable")
    _refused(capsys, tmp_path, data, mode, r"battery: drone_0's flight lasts 19.0 s; 33 J .* at 21%",
             "--start-charge", "0.21")
    for step in data["steps"]:
        step["battery"] = [0.0, 0.0]  # what the trace says of its batteries changes nothing
    code, err = _fly(capsys, tmp_path, data, mode)
    assert code == 0, err


def test_setpoints_are_validated_from_the_commands_not_the_recorded_positions(capsys, tmp_path, data):
    shifted = json.loads(json.dumps(data))
    for k, step in enumerate(shifted["steps"]):
        step["position"][1][1] += 0.3 * k / len(shifted["steps"])  # a drift the commands do not produce
    _refused(capsys, tmp_path, shifted, "setpoints",
             r"plan refused: deviation: t = \d.\d+ s: drone_1 would fly 0.10\d+ m from its recorded position \(the "
             r"lab allows 0.100\d* m\): its setpoints do not produce the recorded path")
    code, err = _fly(capsys, tmp_path, shifted, "waypoints")  # the legs fly the recorded positions
    assert code == 0, err
    assert main(["fly", str(tmp_path / "trace.json"), "--mode", "setpoints", "--max-deviation", "0.35",
                 "--log", str(tmp_path / "tolerant")]) == 0

    away = json.loads(json.dumps(data))
    for step in away["steps"][:-1]:
        step["command"][1] = [0.1, 0.0]  # drone_1's commands head east, out of the geofence
    path = tmp_path / "away.json"
    path.write_text(json.dumps(away))
    violations = hw.validate(hw.plan_setpoints(hw.load_trace(path)), URIS)
    assert {v.check for v in violations} == {"deviation", "geofence"}
    assert next(v for v in violations if v.check == "geofence").message.startswith("drone_1 at (1.40")
    _refused(capsys, tmp_path, away, "setpoints", r"geofence: t = 7.\d+ s: drone_1 at \(1.40, .*\) m leaves the "
                                                  r"lab's geofence", "--max-deviation", "1")
    code, err = _fly(capsys, tmp_path, away, "waypoints")
    assert code == 0, err


def test_setpoints_reversing_every_tick_are_caught_at_the_tick(data, tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    trace = hw.load_trace(path)
    # 3 m/s back and forth every 50 ms: the drone never gets further than 15 cm from where it was.
    commands = np.zeros_like(trace.commands)
    commands[:-1, 0] = [[3.0, 0.0], [-3.0, 0.0]] * (len(commands) // 2)
    hover = np.broadcast_to(trace.positions[:1], trace.positions.shape)  # recorded: hovering at the pads
    fast = replace(trace, dt_s=0.05, times=np.arange(len(trace.times)) * 0.05, commands=commands, positions=hover)
    violations = hw.validate(hw.plan_setpoints(fast), URIS, hw.Lab(sample_hz=20, max_deviation_m=0.2))
    assert [str(v) for v in violations] == [
        "speed: t = 2.00 s: drone_0 flies at 3.00 m/s (limit 1.00 m/s)",
        "speed: t = 2.00 s: drone_0's setpoint 0 commands 3.00 m/s (limit 1.00 m/s)",
        # ten reversals of 6 m/s in every 0.5 s
        "acceleration: t = 2.50 s: drone_0 accelerates at 120.00 m/s^2 over 0.5 s, counting every change of velocity "
        "(limit 2.00 m/s^2)"]


@pytest.mark.parametrize("dt_s,pattern", [(0.0, "plan: dt_s must be a positive number of seconds, got 0.0"),
                                          (-0.1, "plan: dt_s must be a positive number of seconds, got -0.1"),
                                          (NAN, "plan: dt_s must be a positive number of seconds, got nan"),
                                          (1000.0, "battery: drone_0's flight lasts 150004.0 s")])
def test_a_bad_control_period_is_refused_before_any_sampling(data, tmp_path, dt_s, pattern):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    plan = hw.plan_setpoints(replace(hw.load_trace(path), dt_s=dt_s))  # past the file's checks
    tracemalloc.start()
    try:
        with pytest.raises(hw.PlanRejected, match=pattern):
            hw.check_plan(plan, URIS)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2_000_000  # no sampling array of the (claimed) flight was built


def test_an_unsafe_plan_is_refused_before_anything_moves(data, tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(_pair_5cm_apart(data, 0.5)))
    for plan in (hw.plan_waypoints(hw.load_trace(path)), hw.plan_setpoints(hw.load_trace(path))):
        backend = hw.DryRunBackend(URIS, [d.start for d in plan.drones])
        with pytest.raises(hw.PlanRejected, match="separation: .* 0.050 m apart"):
            hw.fly(plan, backend, tmp_path / "log")
        assert backend.commands == [] and not (tmp_path / "log").exists()


def test_landing_onto_a_landed_drone_breaks_the_separation():
    # drone_0 lands at its pad; drone_1 later lands on the same spot: only drone_1 is airborne then.
    pads = [DronePlan("drone_0", (0.0, 0.0), legs=[Leg(0.0, 0.0, 0.5, 1.0)], land_at_s=3.0),
            DronePlan("drone_1", (0.5, 0.0), legs=[Leg(0.5, 0.0, 0.5, 6.0), Leg(0.0, 0.0, 0.5, 5.0)],
                      land_at_s=13.0)]
    plan = FlightPlan("waypoints", pads, 0.5, 2.0, 2.0, (-1.1, -0.75, 1.1, 0.75), 0.1, 0.1)
    # drone_1 first flies over landed drone_0 (downwash: right over it from t = 13 s), then lands
    # onto it (separation: closest while still airborne, 0.1 m up).
    over, onto = hw.validate(plan, URIS)
    assert over.check == "downwash" and over.t_s == pytest.approx(13.0) and over.message.startswith(
        "drone_1 is 0.50 m above drone_0 and 0.000 m from it across at their closest")
    assert onto.check == "separation" and 14.0 < onto.t_s < 15.0
    assert onto.message == "drone_0 and drone_1 are 0.100 m apart at their closest (minimum 0.250 m)"


@pytest.mark.parametrize("mode", MODES)
def test_the_separation_floor_needs_the_override_and_zero_is_never_allowed(capsys, tmp_path, data, mode):
    for value in ("0", "-0.1"):
        for extra in ((), ("--allow-separation-below-floor",)):
            _refused(capsys, tmp_path, data, mode, rf"lab min_separation_m must be in \(0, 5\] m, got {float(value)}",
                     "--min-separation", value, *extra)
    _refused(capsys, tmp_path, data, mode, r"separation: the minimum separation 0.100 m is below the 0.150 m floor "
                                           r".*--allow-separation-below-floor", "--min-separation", "0.1")
    code, err = _fly(capsys, tmp_path, data, mode, "--min-separation", "0.1", "--allow-separation-below-floor")
    assert code == 0, err


@pytest.mark.parametrize("mode", MODES)
def test_the_lab_comes_from_a_file_and_options_override_it(capsys, tmp_path, data, mode):
    lab = tmp_path / "lab.json"
    lab.write_text(json.dumps({"arena": [-0.5, -0.5, 0.5, 0.5]}))
    _refused(capsys, tmp_path, data, mode, r"the trace's arena \[-1.10, 1.10\] x \[-0.75, 0.75\] m does not lie "
             r"inside the lab's arena \[-0.50, 0.50\] x \[-0.50, 0.50\] m", "--lab", str(lab))
    lab.write_text(json.dumps({"min_separation_m": 0.3, "min_altitude_m": 0.6}))
    _refused(capsys, tmp_path, data, mode, r"altitude band \[0.60, 1.50\] m", "--lab", str(lab))
    lab.write_text(json.dumps({"arena": [-2, -2, 2, 2], "min_altitude_m": 0.4}))
    code, err = _fly(capsys, tmp_path, data, mode, "--lab", str(lab), "--min-separation", "0.2")
    assert code == 0, err


@pytest.mark.parametrize("content,pattern", [
    ({"margin": 0.3}, r"lab.json: unknown key\(s\) 'margin'; a lab configuration takes arena, margin_m, "),
    ({"margin_m": "wide"}, "lab.json: lab margin_m must be a finite number, got 'wide'"),
    ({"margin_m": NAN}, "lab.json: lab margin_m must be a finite number, got nan"),
    ({"battery_j": True}, "lab.json: lab battery_j must be a finite number, got True"),
    ({"arena": [0, 0, 0, 0]}, r"lab.json: lab arena \[0, 0, 0, 0\] is empty"),
    ({"arena": [0, 0, 1]}, "lab.json: lab arena must be four finite numbers"),
    ({"min_altitude_m": 0.05}, r"lab min_altitude_m must be in \(0.1, 10\] m, got 0.05"),
    ({"max_altitude_m": 3.0}, "lab altitudes must satisfy min_altitude_m <= max_altitude_m <= ceiling_m"),
    ({"start_charge": 1.5}, r"lab start_charge must be in \(0, 1\], got 1.5"),
    ({"battery_reserve": 1}, r"lab battery_reserve must be in \[0, 0.9\], got 1"),
    ({"sample_hz": 1e6}, r"lab sample_hz must be in \[20, 100\] Hz, got 1000000.0"),
    ([0.3], "lab.json: a lab configuration is a JSON object of settings, got list"),
    ("{", "lab.json:1: not JSON"),
])
def test_bad_lab_files_are_refused_naming_the_key(capsys, tmp_path, data, content, pattern):
    lab = tmp_path / "lab.json"
    lab.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(hw.LabError, match=pattern):
        hw.load_lab(lab)
    _refused(capsys, tmp_path, data, "waypoints", pattern, "--lab", str(lab))


def test_the_validated_trajectory_is_the_one_the_dry_run_flies(data, tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    trace = hw.load_trace(path)
    safety = hw.Safety()
    for plan in (hw.plan_waypoints(trace), hw.plan_setpoints(trace)):
        hw.fly(plan, hw.DryRunBackend(URIS, [d.start for d in plan.drones]), tmp_path / plan.mode, safety)
        for i, rows in load_telemetry(tmp_path / plan.mode / "telemetry.csv").items():
            # Every command is sent on its tick and acts from then on: the dry run flies the validated
            # path exactly (the log rounds positions to 0.1 mm).
            assert np.abs(rows[:, 2:] - plan.sample_drone(i, rows[:, 0])).max() <= 1e-4


@pytest.mark.parametrize("field,value,pattern", [
    ("margin_m", -0.1, r"lab margin_m must be in \[0, 1\] m, got -0.1"),
    ("max_speed_mps", 0.0, r"lab max_speed_mps must be in \(0, 3\] m/s, got 0.0"),
    ("ceiling_m", INF, "lab ceiling_m must be a finite number, got inf"),
    ("arena", "testbed", "lab arena must be four finite numbers"),
])
def test_lab_settings_are_checked(field, value, pattern):
    with pytest.raises(ValueError, match=pattern):
        hw.Lab(**{field: value})


def _made(positions, dt_s=0.1, commands=None, arena=(-1.1, -0.75, 1.1, 0.75)) -> dict:
    """A trace's JSON from positions ``(T, N, 2)``; commands are the positions' differences unless given."""
    pos = np.asarray(positions, dtype=np.float64)
    if commands is None:
        commands = np.zeros_like(pos)
        commands[:-1] = np.diff(pos, axis=0) / dt_s
    n = pos.shape[1]
    steps = [{"t": round(k * dt_s, 6), "position": pos[k].tolist(), "velocity": commands[k].tolist(),
              "command": commands[k].tolist(), "landed": [False] * n, "sensing_s": [[0.0]] * n,
              "battery": [1.0] * n} for k in range(len(pos))]
    return {"format": "mset-trace/1", "mission": "made", "arena": list(arena), "dt_s": dt_s, "altitude_m": 0.5,
            "max_speed_mps": 1.0, "agents": [f"drone_{i}" for i in range(n)], "steps": steps}


def _burst(dt_s=0.01, seconds=3.0):
    """One drone whose every 5th command is 1 m/s east and the rest 0.3 m/s west: its recorded path
    drifts west (to x = -0.2 m at 0.01 s steps), but only the last command of a tick would fly."""
    k = int(round(seconds / dt_s))
    commands = np.zeros((k + 1, 1, 2))
    commands[:-1, 0, 0] = np.where(np.arange(k) % 5 == 0, 1.0, -0.3)
    pos = np.vstack([np.zeros((1, 1, 2)), np.cumsum(commands[:-1] * dt_s, axis=0)])
    return pos, commands


@pytest.mark.parametrize("mode", MODES)
def test_commands_faster_than_the_flight_loop_fly_as_validated(capsys, tmp_path, mode):
    pos, commands = _burst()
    assert pos[-1, 0, 0] == pytest.approx(-0.12)
    code, err = _fly(capsys, tmp_path, _made(pos, 0.01, commands), mode)
    assert code == 0, err
    path = tmp_path / "trace.json"
    trace = hw.load_trace(path)
    plan = hw.plan_setpoints(trace) if mode == "setpoints" else hw.plan_waypoints(trace, tolerance_m=0.00005)
    # Resampled to the loop's 50 ms tick: one command per drone a tick, none shorter.
    if mode == "setpoints":
        assert plan.dt_s == 0.05 and np.allclose(plan.drones[0].setpoints[:, 0], 0.2 * 1.0 + 0.8 * -0.3)
    else:
        durations = np.array([leg.duration_s for leg in plan.drones[0].legs])
        assert durations.min() >= 0.05 - 1e-9 and np.allclose(durations / 0.05, np.round(durations / 0.05))
    rows = load_telemetry(tmp_path / "log" / "telemetry.csv")[0]
    landed = rows[-1, 2:4]
    assert np.hypot(*(landed - pos[-1, 0])) < 0.01  # it flew where the validator said it would
    np.testing.assert_allclose(rows[:, 2:], plan.sample_drone(0, rows[:, 0]), atol=2e-4)


@pytest.mark.parametrize("dt_s", [0.01, 0.07])
def test_a_plan_whose_commands_are_not_whole_ticks_is_refused(dt_s):
    one = DronePlan("drone_0", (0.0, 0.0), setpoints=np.full((100, 2), 0.1), land_at_s=2.0 + 100 * dt_s)
    plan = FlightPlan("setpoints", [one], 0.5, 2.0, 2.0, (-1.1, -0.75, 1.1, 0.75), 1.0, dt_s)
    [v] = hw.validate(plan, URIS[:1])
    assert str(v).startswith(f"plan: setpoints every {dt_s:g} s are not a whole number of the flight loop's "
                             "0.05 s ticks")
    legs = DronePlan("drone_0", (0.0, 0.0), legs=[Leg(0.001 * k, 0.0, 0.5, 0.01) for k in range(1, 101)],
                     land_at_s=3.0)
    [v] = hw.validate(replace(plan, mode="waypoints", drones=[legs]), URIS[:1])
    assert v.message.startswith("drone_0's go_to leg 0 lasts 0.01 s, not a whole number of the flight loop's")
    [v] = hw.validate(replace(plan, mode="waypoints", drones=[replace(legs, legs=[Leg(0, 0, 0.5, 1.0)],
                                                                      land_at_s=3.05)], takeoff_s=2.03), URIS[:1])
    assert "takeoff_s = 2.03 s is not a whole number" in str(v)


def test_a_random_flight_at_20_ms_steps_stays_within_the_labs_deviation(tmp_path, capsys):
    path = tmp_path / "random.json"
    assert main(["run", "--policy", "random", "--drones", "1", "--mission-seed", "0", "--env", "dt_s=0.02",
                 "--max-cycles", "1000", "--record", str(path), "--json"]) == 0
    for mode in MODES:
        capsys.readouterr()
        assert main(["fly", str(path), "--mode", mode, "--log", str(tmp_path / mode)]) == 0
        largest = float(re.search(r"largest (\d+\.\d) cm", capsys.readouterr().out).group(1))
        assert largest <= 10.0  # the lab's max_deviation_m; the dry run would have failed beyond it


@pytest.mark.parametrize("mode", MODES)
def test_back_and_forth_cannot_hide_an_acceleration(capsys, tmp_path, mode):
    # +-0.99 m/s, reversing every 0.25 s: the velocity averaged over 0.5 s is zero, its changes are not.
    dt_s, k = 0.05, 200
    vx = np.where((np.arange(k) // 5) % 2 == 0, 0.99, -0.99)
    x = np.concatenate([[0.0], np.cumsum(vx * dt_s)])
    err = _refused(capsys, tmp_path, _made(np.stack([x, np.zeros_like(x)], -1)[:, None], dt_s), mode,
                   r"plan refused: acceleration: t = 2.\d+ s: drone_0 accelerates at (\d+\.\d+) m/s\^2 over 0.5 s")
    assert float(re.search(r"accelerates at (\d+\.\d+)", err).group(1)) > 2.0
    [worst] = [v for v in hw.validate(hw.plan_setpoints(hw.load_trace(tmp_path / "trace.json")), URIS[:1],
                                      hw.Lab(max_accel_mps2=7.9)) if v.check == "acceleration"]
    assert "accelerates at 7.92 m/s^2" in worst.message  # two reversals of 1.98 m/s in every 0.5 s
    assert hw.validate(hw.plan_setpoints(hw.load_trace(tmp_path / "trace.json")), URIS[:1],
                       hw.Lab(max_accel_mps2=8.0)) == []


def test_a_drone_passing_low_over_a_landing_one_breaks_the_downwash_rule():
    # drone_1 lands slowly (5 s) at the origin; drone_0 crosses right over it when it is at z = 0.16 m.
    drones = [DronePlan("drone_0", (-1.0, 0.0), legs=[Leg(-1.0, 0.0, 0.5, 7.0), Leg(1.0, 0.0, 0.5, 4.0)],
                        land_at_s=13.0),
              DronePlan("drone_1", (0.0, 0.0), legs=[Leg(0.0, 0.0, 0.5, 6.0)], land_at_s=8.0)]
    plan = FlightPlan("waypoints", drones, 0.5, 2.0, 5.0, (-1.1, -0.75, 1.1, 0.75), 1.0, 0.1)
    [v] = hw.validate(plan, URIS)
    # Named at the closest approach: right over drone_1, at t = 11 s.
    assert v.check == "downwash" and v.t_s == pytest.approx(11.0)
    assert re.match(r"drone_0 is 0.34 m above drone_1 and 0.000 m from it across at their closest \(less than 1 m "
                    r"above or below another, a drone keeps the 0.250 m separation across\)", v.message)
    at = plan.sample([11.0])[0]
    assert np.linalg.norm(at[0] - at[1]) == pytest.approx(0.34, abs=0.01)  # a sphere would let it pass
    high = replace(plan, drones=[replace(drones[0], legs=[Leg(-1.0, 0.0, 0.5, 7.0), Leg(1.0, 0.0, 0.5, 4.0)]),
                                 replace(drones[1], start=(0.0, 0.3), legs=[Leg(0.0, 0.3, 0.5, 6.0)])])  # aside
    assert hw.validate(high, URIS) == []


def _separation_at(distance_m):
    drones = [DronePlan(f"drone_{i}", (0.0, y), legs=[Leg(0.0, y, 0.5, 1.0)], land_at_s=3.0)
              for i, y in enumerate((0.0, distance_m))]
    return FlightPlan("waypoints", drones, 0.5, 2.0, 2.0, (-1.1, -0.75, 1.1, 0.75), 1.0, 0.1)


def test_messages_show_enough_digits_and_huge_numbers_briefly(capsys, tmp_path, data):
    [v] = hw.validate(_separation_at(0.2499), URIS)
    assert "are 0.2499 m apart at their closest (minimum 0.2500 m)" in v.message
    data["arena"] = [-1e308, -1e308, 1e308, 1e308]
    err = _refused(capsys, tmp_path, data, "waypoints", r"the trace's arena \[-1e\+308, 1e\+308\] x \[-1e\+308, "
                                                        r"1e\+308\] m does not lie inside the lab's arena")
    assert len(err) < 300


@pytest.mark.parametrize("options,pattern", [
    (("--low-battery-v", "nan"), r"low_battery_v must be a number in \[2.8, 4.2\] V, got nan"),
    (("--low-battery-v", "-5"), r"low_battery_v must be a number in \[2.8, 4.2\] V, got -5.0"),
    (("--max-speed", "1e308"), r"lab max_speed_mps must be in \(0, 3\] m/s, got 1e\+308"),
    (("--max-accel", "1e308"), r"lab max_accel_mps2 must be in \(0, 10\] m/s\^2, got 1e\+308"),
    (("--max-deviation", "1e9"), r"lab max_deviation_m must be in \(0, 1\] m, got 1000000000.0"),
    (("--margin", "1e308"), r"lab margin_m must be in \[0, 1\] m, got 1e\+308"),
    (("--min-separation", "50"), r"lab min_separation_m must be in \(0, 5\] m, got 50.0"),
    (("--battery-reserve", "0.95"), r"lab battery_reserve must be in \[0, 0.9\], got 0.95"),
    (("--takeoff-s", "1e308"), r"takeoff_s must be a number in \[0.5, 30\] s, got 1e\+308"),
    (("--tolerance", "5"), r"tolerance_m must be a number in \(0, 1\], got 5.0"),
])
def test_safety_options_outside_their_physical_range_are_refused(capsys, tmp_path, data, options, pattern):
    _refused(capsys, tmp_path, data, "waypoints", pattern, *options)


@pytest.mark.parametrize("content,pattern", [
    ({"accel_window_s": 1000}, r"lab accel_window_s must be in \[0.1, 1\] s, got 1000"),
    ({"sample_hz": 1}, r"lab sample_hz must be in \[20, 100\] Hz, got 1"),
    ({"sample_hz": 10}, r"lab sample_hz must be in \[20, 100\] Hz, got 10"),
    ({"battery_j": 1e12}, r"lab battery_j must be in \[1665, 6660\] J, got 1000000000000.0"),
    ({"arena": [-1e308, -1e308, 1e308, 1e308]}, r"lab arena \[-1e\+308, -1e\+308, 1e\+308, 1e\+308\] must lie "
                                                r"within 50 m of the origin"),
    ({"ceiling_m": 100}, r"lab ceiling_m must be in \(0.1, 10\] m, got 100"),
    ({"max_drones": 1000}, r"lab max_drones must be in \[1, 64\], got 1000"),
    ({"max_drones": 2.5}, r"lab max_drones must be a finite whole number, got 2.5"),
    ({"max_speed_mps": 10**400}, r"lab max_speed_mps must be a finite number, got 10{36}\.\.\.$"),
    ('{"margin_m": 0.1, "margin_m": 0.5}', r"lab.json: key 'margin_m' is given twice in one object"),
    ('{"arena": ' + "[" * 20_000 + "]" * 20_000 + "}", r"lab.json: cannot read the lab configuration \(JSON nested too deeply\)"),
    (" " * (64 * 1024) + "{}", "lab.json: cannot read the lab configuration \\(larger than the 64 KB limit\\)"),
])
def test_lab_values_outside_their_physical_range_are_refused(capsys, tmp_path, data, content, pattern):
    lab = tmp_path / "lab.json"
    lab.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(hw.LabError, match=pattern):
        hw.load_lab(lab)
    _refused(capsys, tmp_path, data, "setpoints", pattern, "--lab", str(lab))


@pytest.mark.parametrize("mode", MODES)
def test_the_traces_arena_must_lie_inside_the_labs_not_its_geofence(capsys, tmp_path, data, mode):
    # The arena grown to the geofence: the drone may then plan to fly in the 0.3 m safety margin.
    data["arena"] = [-1.4, -1.05, 1.4, 1.05]
    _refused(capsys, tmp_path, data, mode, r"arena: the trace's arena \[-1.40, 1.40\] x \[-1.05, 1.05\] m does not "
                                           r"lie inside the lab's arena \[-1.10, 1.10\] x \[-0.75, 0.75\] m \(the "
                                           r"0.30 m margin around it is a safety buffer")


def test_more_drones_than_the_lab_flies_are_refused_before_any_pair_is_formed(tmp_path):
    many = [DronePlan(f"drone_{i}", (0.0, 0.0), legs=[Leg(0.0, 0.0, 0.5, 1.0)], land_at_s=3.0) for i in range(20_000)]
    plan = FlightPlan("waypoints", many, 0.5, 2.0, 2.0, (-1.1, -0.75, 1.1, 0.75), 1.0, 0.1)
    uris = [f"radio://0/80/2M/{i:010X}" for i in range(20_000)]
    tracemalloc.start()
    try:
        violations = hw.validate(plan, uris)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert [str(v) for v in violations] == ["plan: the plan has 20000 drones; the lab flies at most 64 (max_drones)"]
    assert peak < 20_000_000
    assert [str(v) for v in hw.validate(replace(plan, drones=many[:5]), uris[:5], hw.Lab(max_drones=4))] == [
        "plan: the plan has 5 drones; the lab flies at most 4 (max_drones)"]


def test_the_pair_checks_of_the_most_drones_a_lab_flies_use_bounded_memory():
    # 64 drones on an 8 x 8 grid 0.3 m apart (a 2.1 x 2.1 m arena), hovering for 60 s: 2016 pairs.
    grid = [(-1.05 + 0.3 * (i % 8), -1.05 + 0.3 * (i // 8)) for i in range(64)]
    drones = [DronePlan(f"drone_{i}", xy, legs=[Leg(*xy, 0.5, 60.0)], land_at_s=62.0) for i, xy in enumerate(grid)]
    plan = FlightPlan("waypoints", drones, 0.5, 2.0, 2.0, (-1.1, -1.1, 1.1, 1.1), 1.0, 0.1)
    lab = hw.Lab(arena=(-1.1, -1.1, 1.1, 1.1), sample_hz=100)
    uris = [f"radio://0/80/2M/{i:010X}" for i in range(64)]
    tracemalloc.start()
    try:
        assert hw.validate(plan, uris, lab) == []
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 40_000_000  # all pairs at once would take 6400 samples x 2016 pairs x 3 x 8 B = 310 MB
