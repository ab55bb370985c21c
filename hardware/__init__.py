"""Replaying missions on Crazyflie drones (installed as ``mset_env.hardware``).

The path from simulation to flight: a :class:`~mset_env.policies.trace.Trace` recorded with
``mset run --record`` -> a :class:`~mset_env.hardware.plan.FlightPlan` (compressed ``go_to`` legs
or a velocity setpoint stream) -> :func:`~mset_env.hardware.validate.check_plan` against the lab's
:class:`~mset_env.hardware.validate.Lab` (geofence, altitude band, separation and downwash,
speed, acceleration, battery, deviation from the trace, URIs, commands on the flight loop's
ticks) -> :func:`~mset_env.hardware.flight.fly` (pre-arm check, run-time geofence and path checks) on a
backend (:class:`~mset_env.hardware.backends.DryRunBackend` by default, or
:class:`~mset_env.hardware.backends.CflibBackend` for real drones) with line-by-line logs and the
safety behaviour -> :mod:`~mset_env.hardware.battery` for energy from the voltage logs.
Only :class:`CflibBackend` needs cflib (the ``hardware`` extra). Traces are recorded by
:mod:`mset_env.policies.trace`; this package reads them and never imports the environment.
"""

from ..policies.trace import Trace, TraceError, load_trace
from .backends import CflibBackend, DryRunBackend, SimulatedClock, WallClock
from .battery import compare_with_model, estimate_log, load_vbat_log
from .flight import FlightRefused, FlightResult, Safety, TelemetryError, fly, schedule
from .plan import FlightPlan, plan_setpoints, plan_waypoints
from .validate import (SEPARATION_FLOOR_M, TESTBED_LAB, Lab, LabError, PlanRejected, Violation, check_plan, load_lab,
                       validate)

__all__ = ["CflibBackend", "DryRunBackend", "SimulatedClock", "WallClock", "compare_with_model", "estimate_log",
           "load_vbat_log", "FlightRefused", "FlightResult", "Safety", "TelemetryError", "fly", "schedule", "FlightPlan",
           "plan_setpoints", "plan_waypoints", "Trace", "TraceError", "load_trace", "Lab", "TESTBED_LAB", "LabError",
           "load_lab", "SEPARATION_FLOOR_M", "PlanRejected", "Violation", "check_plan", "validate"]
