"""Moved to :mod:`bayesgrasp.models.registry`; this old import path names that same module."""

import sys

from bayesgrasp.models import registry as _moved

sys.modules[__name__] = _moved
