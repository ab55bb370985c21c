"""The paper's four methods as policies, registered with :func:`~.policy.make_policy`.

All four plan offline the same way: each drone generates its possible plans (:mod:`.plans`),
then I-EPOS selects one plan per drone (EPOS, EPOS-PF, EPOS-CA) or each drone takes its
minimum-energy plan, a single cell (Greedy-PF). They differ in how the plans are flown:

- ``epos``: straight at cruise speed, no avoidance (drones can meet; contacts happen);
- ``epos-pf``: artificial potential fields (:mod:`.potential`), decentralised from each drone's
  own observation, with random priorities per episode;
- ``epos-ca``: offline scheduling of waits and detours on the selected plans
  (:mod:`.scheduling`), then straight flight of the schedule;
- ``greedy-pf``: minimum-energy single-cell plans flown with potential fields.
"""

from __future__ import annotations

from .planned import EposPolicy
from .policy import register_policy
from .potential import EposPfPolicy, GreedyPfPolicy
from .scheduling import EposCaPolicy

__all__ = ["EposPolicy", "EposPfPolicy", "EposCaPolicy", "GreedyPfPolicy"]

register_policy("epos", EposPolicy)
register_policy("epos-pf", EposPfPolicy)
register_policy("epos-ca", EposCaPolicy)
register_policy("greedy-pf", GreedyPfPolicy)
