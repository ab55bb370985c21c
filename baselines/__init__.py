"""The paper's methods and other policies for mset-env (installed as ``mset_env.baselines``).

Policies live outside the environment: they receive the mission (offline planners) and the
observations, never the environment's private state. :func:`.policy.make_policy` builds them by
name.

The paper's four methods all plan offline the same way: each drone generates its possible plans
(:mod:`.plans`), then I-EPOS (:mod:`.epos`) selects one plan per drone (EPOS, EPOS-PF, EPOS-CA) or
each drone takes its minimum-energy plan, a single cell (Greedy-PF). They differ in how the plans
are flown (:mod:`.planned`, :mod:`.execution`):

- ``epos``: straight at cruise speed, no avoidance (drones can meet; contacts happen);
- ``epos-pf``: artificial potential fields (:mod:`.potential`), decentralised from each drone's
  own observation, with random priorities per episode;
- ``epos-ca``: offline scheduling of waits and detours on the selected plans
  (:mod:`.scheduling`), then straight flight of the schedule;
- ``greedy-pf``: minimum-energy single-cell plans flown with potential fields.
"""
