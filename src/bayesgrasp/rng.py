"""Seeds and generators.  Nothing in bayesgrasp touches global RNG state.

Every stochastic function takes ``generator`` (a ``torch.Generator``) or
``rng`` (a ``numpy.random.Generator``), or an ``int`` seed.  ``None`` is refused
with a message, so a forgotten seed never silently becomes "random"; seed 0 is
a seed like any other.
"""

from __future__ import annotations

import numpy as np
import torch

SeedLike = int | torch.Generator
NumpySeedLike = int | np.random.Generator


def torch_generator(seed: SeedLike, device: torch.device | str | None = None) -> torch.Generator:
    """Return a ``torch.Generator``: ``seed`` itself, or a new one seeded with it.

    Raises:
        TypeError: ``seed`` is None or not an int / Generator.
    """
    if isinstance(seed, torch.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            "pass a torch.Generator or an int seed (seed 0 is a seed); "
            f"got {type(seed).__name__}. bayesgrasp never uses the global RNG."
        )
    g = torch.Generator(device=device if device is not None else "cpu")
    g.manual_seed(int(seed))
    return g


def numpy_rng(seed: NumpySeedLike) -> np.random.Generator:
    """Return a ``numpy.random.Generator``: ``seed`` itself, or ``default_rng(seed)``."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            "pass a numpy.random.Generator or an int seed (seed 0 is a seed); "
            f"got {type(seed).__name__}. bayesgrasp never uses the global RNG."
        )
    return np.random.default_rng(int(seed))
