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
                                                      r"10.00\] m does not lie inside the lab's geofence "
                                                      r"\[-1.40, 1.40\] x \[-1.05, 1.05\] m"),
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
    (0.5, r"plan refused: separation: t = 0.\d+ s: drone_0 and drone_1 are 0.050 m apart \(minimum 0.250 m\)"),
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
    ([-10, -10, 10, 10], r"arena: the trace's arena \[-10.00, 10.00\] x .* does not lie inside the lab's geofence"),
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
             r"plan refused: deviation: t = \d.\d+ s: drone_1 would fly 0.10\d m from its recorded position \(the "
             r"lab allows 0.100 m\): its setpoints do not produce the recorded path")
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
                                                  r"lab's geofence", "--max-deviation", "5")
    code, err = _fly(capsys, tmp_path, away, "waypoints")
    assert code == 0, err


def test_setpoints_faster_than_the_samples_are_still_caught(data, tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(data))
    trace = hw.load_trace(path)
    # 3 m/s back and forth every 25 ms: each 50 ms sample sees the drone where it was.
    commands = np.zeros_like(trace.commands)
    commands[:-1, 0] = [[3.0, 0.0], [-3.0, 0.0]] * (len(commands) // 2)
    hover = np.broadcast_to(trace.positions[:1], trace.positions.shape)  # recorded: hovering at the pads
    fast = replace(trace, dt_s=0.025, times=np.arange(len(trace.times)) * 0.025, commands=commands, positions=hover)
    violations = hw.validate(hw.plan_setpoints(fast), URIS)
    assert [str(v) for v in violations] == ["speed: t = 2.00 s: drone_0's setpoint 0 commands 3.00 m/s "
                                            "(limit 1.00 m/s)"]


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
    [v] = hw.validate(plan, URIS)
    assert v.check == "separation" and 13.0 < v.t_s < 15.0 and "drone_0 and drone_1" in v.message


@pytest.mark.parametrize("mode", MODES)
def test_the_separation_floor_needs_the_override_and_zero_is_never_allowed(capsys, tmp_path, data, mode):
    for value in ("0", "-0.1"):
        for extra in ((), ("--allow-separation-below-floor",)):
            _refused(capsys, tmp_path, data, mode, f"lab min_separation_m must be positive, got {float(value)}",
                     "--min-separation", value, *extra)
    _refused(capsys, tmp_path, data, mode, r"separation: the minimum separation 0.100 m is below the 0.15 m floor "
                                           r".*--allow-separation-below-floor", "--min-separation", "0.1")
    code, err = _fly(capsys, tmp_path, data, mode, "--min-separation", "0.1", "--allow-separation-below-floor")
    assert code == 0, err


@pytest.mark.parametrize("mode", MODES)
def test_the_lab_comes_from_a_file_and_options_override_it(capsys, tmp_path, data, mode):
    lab = tmp_path / "lab.json"
    lab.write_text(json.dumps({"arena": [-0.5, -0.5, 0.5, 0.5]}))
    _refused(capsys, tmp_path, data, mode, r"the trace's arena \[-1.10, 1.10\] x \[-0.75, 0.75\] m does not lie "
             r"inside the lab's geofence \[-0.80, 0.80\] x \[-0.80, 0.80\] m", "--lab", str(lab))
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
    ({"min_altitude_m": 0.05}, "lab min_altitude_m must be above the airborne threshold 0.1 m"),
    ({"max_altitude_m": 3.0}, "lab altitudes must satisfy min_altitude_m <= max_altitude_m <= ceiling_m"),
    ({"start_charge": 1.5}, "lab start_charge must be at most 1"),
    ({"battery_reserve": 1}, "lab battery_reserve must be below 1"),
    ({"sample_hz": 1e6}, r"lab sample_hz must be in \[1, 1000\]"),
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
            # The flight loop hands a command to the dry run at its tick, up to one tick early (legs
            # fly within 5 % of the top speed).
            lag_m = 1.05 * trace.max_speed_mps * safety.period_s
            assert np.abs(rows[:, 2:] - plan.sample_drone(i, rows[:, 0])).max() <= lag_m + 1e-4


@pytest.mark.parametrize("field,value,pattern", [
    ("margin_m", -0.1, "lab margin_m must be >= 0, got -0.1"),
    ("max_speed_mps", 0.0, "lab max_speed_mps must be positive, got 0.0"),
    ("ceiling_m", INF, "lab ceiling_m must be a finite number, got inf"),
    ("arena", "testbed", "lab arena must be four finite numbers"),
])
def test_lab_settings_are_checked(field, value, pattern):
    with pytest.raises(ValueError, match=pattern):
        hw.Lab(**{field: value})
