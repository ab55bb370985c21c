"""Power model, battery and running out (SPEC 3.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mset_env
from conftest import open_mission
from mset_env.sim.energy import CRAZYFLIE_2_1, PowerModel


def test_crazyflie_hovers_at_about_7_9_watts():
    assert CRAZYFLIE_2_1.power.hover_power_w() == pytest.approx(7.93, abs=0.02)
    assert CRAZYFLIE_2_1.battery_j == pytest.approx(3330.0)


def test_hover_power_matches_a_hand_computation():
    # T = m g = 0.032 * 9.81; A = 4 pi (0.047 / 2)^2; P = T^1.5 / (eta sqrt(2 rho A)).
    model = PowerModel(mass_kg=0.032, n_rotors=4, rotor_diameter_m=0.047, frontal_area_m2=0.0025,
                       drag_coefficient=1.0, efficiency=0.5)
    thrust = 0.032 * 9.81
    area = 4 * math.pi * 0.0235**2
    assert area == pytest.approx(6.9398e-3, rel=1e-4)
    assert model.hover_power_w() == pytest.approx(thrust**1.5 / (0.5 * math.sqrt(2 * 1.225 * area)), rel=1e-12)
    assert model.power_w(0.0) == pytest.approx(model.hover_power_w(), rel=1e-12)


def test_forward_flight_power_solves_the_induced_velocity_equation():
    model = PowerModel(mass_kg=1.5, n_rotors=4, rotor_diameter_m=0.25, frontal_area_m2=0.05,
                       drag_coefficient=1.2, efficiency=0.7)
    v = 8.0
    drag = 0.5 * 1.225 * 1.2 * 0.05 * v * v
    thrust = math.hypot(1.5 * 9.81, drag)
    alpha = math.atan2(drag, 1.5 * 9.81)
    area = model.disc_area_m2
    # Solve v_i = T / (2 rho A sqrt((v cos a)^2 + (v sin a + v_i)^2)) by bisection, by hand.
    lo, hi = 0.0, 20.0
    for _ in range(200):
        vi = (lo + hi) / 2
        residual = vi - thrust / (2 * 1.225 * area * math.hypot(v * math.cos(alpha), v * math.sin(alpha) + vi))
        lo, hi = (vi, hi) if residual < 0 else (lo, vi)
    expected = thrust * (v * math.sin(alpha) + vi) / 0.7
    assert model.power_w(v) == pytest.approx(expected, rel=1e-9)
    # Vectorised calls agree with scalar ones; power first falls (translational lift), then rises.
    speeds = np.array([0.0, 2.0, 8.0, 25.0])
    powers = model.power_w(speeds)
    assert powers == pytest.approx([model.power_w(s) for s in speeds], rel=1e-12)
    assert powers[1] < powers[0] and powers[3] > powers[2]


def test_energy_helper_adds_flight_and_hover():
    p = CRAZYFLIE_2_1.power
    e = p.energy_j(flight_m=2.0, speed_mps=0.1, hover_s=10.0)
    assert e == pytest.approx(p.power_w(0.1) * 20.0 + p.hover_power_w() * 10.0)


def test_hovering_crazyflie_empties_its_battery_in_about_seven_minutes():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([cell], cells=[cell]), n_drones=1, max_cycles=10_000)
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, terms, _, infos = env.step({"drone_0": np.zeros(2, np.float32)})
        steps += 1
    minutes = steps * env.config.dt_s / 60
    assert 6.8 <= minutes <= 7.2
    report = env.report()
    assert infos["drone_0"]["energy_j"] == report.energy_j
    assert report.energy_j == pytest.approx(3330.0, abs=1.0)
    assert report.battery_depleted == ["drone_0"]
    assert terms["drone_0"] and not report.completed
    # It stopped sensing when it landed: sensing equals the time it flew.
    assert report.sensing[0] == pytest.approx(report.duration_s, abs=1e-6)


def test_depleted_drone_lands_where_it_is_and_stops_sensing():
    cell = (0.0, 0.0)
    env = mset_env.parallel_env(open_mission([cell, (1.0, 1.0)], cells=[cell]), n_drones=2,
                                battery_reserve=0.99)  # usable: 33.3 J, about 4.2 s of hover
    env.reset(seed=0)
    sensed_when_landed = None
    while env.agents:
        env.step({"drone_0": np.zeros(2, np.float32), "drone_1": np.array([-1.0, 0.0], np.float32)})
        if env.world.landed[0] and sensed_when_landed is None:
            sensed_when_landed = env.world.sensing_s[0]
    w = env.world
    assert w.landed.all() and w.depleted.all()
    assert not w.landed_at_base.any()
    report = env.report()
    assert report.sensing[0] == pytest.approx(4.2, abs=0.15)
    assert report.sensing[0] == sensed_when_landed  # nothing sensed after landing
    assert set(report.battery_depleted) == {"drone_0", "drone_1"}
    assert not report.completed


def test_env_energy_integrates_the_power_model():
    env = mset_env.parallel_env(open_mission([(-1.5, 0.0)]), n_drones=1, actuation_noise_mps=0.0)
    env.reset(seed=0)
    for _ in range(50):
        env.step({"drone_0": np.array([1.0, 0.0], np.float32)})
    w = env.world
    p = env.preset.power
    # After the 0.2 s acceleration phase the drone cruises at 0.1 m/s.
    cruise_steps = 50 - 3
    assert w.energy_j[0] == pytest.approx(cruise_steps * 0.1 * p.power_w(0.1) + 3 * 0.1 * p.hover_power_w(), rel=1e-3)
