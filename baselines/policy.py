"""The policy contract and registry, now :mod:`mset_env.policy`. This import path is kept for one
version: importing it gives that very module."""

from __future__ import annotations

import sys

from .. import policy as _policy

sys.modules[__name__] = _policy
