"""Where the project's shared, never-committed data lies: the standard object sets, baseline weights, reference outcomes.

Third-party assets (VGN's weights, the clutter benchmark's object meshes, the
reference simulator's recorded outcomes) are read where they lie, never copied
into the package.  They live in one ``shared`` folder: ``$BAYESGRASP_SHARED``
if set, else ``shared/`` beside a source checkout (the repository root's
parent).  Each consumer finds its file with :func:`shared_path` and skips or
refuses cleanly where it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["SHARED_ENV", "shared_path", "shared_root"]

#: Environment variable naming the shared folder.
SHARED_ENV = "BAYESGRASP_SHARED"


def shared_root() -> Path:
    """``$BAYESGRASP_SHARED``, else ``<repo root>/../shared`` (the folder may not exist)."""
    env = os.environ.get(SHARED_ENV)
    if env:
        return Path(env)
    # <root>/src/bayesgrasp/_shared.py: the repository root is two levels above the package.
    return Path(__file__).resolve().parents[2].parent / "shared"


def shared_path(*parts: str) -> Path:
    """``shared_root() / parts...`` (may not exist: callers check and say what is missing)."""
    return shared_root().joinpath(*parts)
