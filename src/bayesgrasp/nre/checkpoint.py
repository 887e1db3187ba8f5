"""Moved to :mod:`bayesgrasp.models.checkpoint`; this old import path names that same module."""

import sys

from bayesgrasp.models import checkpoint as _moved

sys.modules[__name__] = _moved
