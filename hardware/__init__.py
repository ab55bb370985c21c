"""Replaying missions on Crazyflie drones (installed as ``mset_env.hardware``).

Hardware code reads traces recorded from the simulation; it never imports the environment.
"""
