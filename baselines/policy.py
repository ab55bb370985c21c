"""The policy contract and registry, now :mod:`mset_env.policies.policy`. This import path is kept for one
version: importing it gives that very module."""

from __future__ import annotations

import sys

from ..policies import policy as _policy

sys.modules[__name__] = _policy
