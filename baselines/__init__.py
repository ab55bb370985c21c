"""The paper's methods and other policies for mset-env (installed as ``mset_env.baselines``).

Policies live outside the environment: they receive the mission (offline planners) and the
observations, never the environment's private state.
"""
