"""Shipped model checkpoints (package data), verified before use.

``occupancy_default.pt``/``.json``: the default convolutional occupancy network
(:class:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork`, float32),
trained on simulated scenes of the dataset engine; see ``models/README.md`` for
the commands that reproduce it and ``docs/BENCHMARKS.md (section 4)`` for its
held-out IoU.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the network module imports torch: keep this package light
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

__all__ = ["MODELS_DIR", "DEFAULT_OCCUPANCY_STEM", "DEFAULT_OCCUPANCY_SHA256", "load_default_occupancy"]

MODELS_DIR: Path = Path(__file__).resolve().parent
"""Folder of the shipped checkpoints."""
DEFAULT_OCCUPANCY_STEM: Path = MODELS_DIR / "occupancy_default"
"""Stem of the default occupancy checkpoint (``.pt`` weights, ``.json`` metadata)."""
DEFAULT_OCCUPANCY_SHA256: str = "1394b600fbbd1934afbb969a935471216affd8417e728a6011684ee126b15f2f"
"""sha256 of ``occupancy_default.pt``, pinned here so that replacing both the
weights and their JSON (whose own checksum ``nre.checkpoint.load`` verifies) is
still caught."""


def load_default_occupancy() -> ConvOccupancyNetwork:
    """The shipped occupancy network, in eval mode, after checking its sha256.

    Returns:
        ConvOccupancyNetwork (float32, CPU): ``net.encode(points (B, N, 3))``
        then ``net.occupancy(planes, x (B, M, 3))`` in [0, 1].

    Raises:
        FileNotFoundError: the checkpoint files are missing.
        bayesgrasp.nre.checkpoint.CheckpointError: the weights' sha256 differs
            from :data:`DEFAULT_OCCUPANCY_SHA256` or from the JSON's record.
    """
    from bayesgrasp.nre.checkpoint import CheckpointError, load, read_metadata
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork  # noqa: F811

    pt = DEFAULT_OCCUPANCY_STEM.with_name(DEFAULT_OCCUPANCY_STEM.name + ".pt")
    if not pt.is_file():
        raise FileNotFoundError(f"the shipped occupancy checkpoint {pt} is missing")
    digest = hashlib.sha256(pt.read_bytes()).hexdigest()
    if digest != DEFAULT_OCCUPANCY_SHA256:
        raise CheckpointError(
            f"{pt} has sha256 {digest}, bayesgrasp pins {DEFAULT_OCCUPANCY_SHA256} (file corrupted or replaced)"
        )
    meta = read_metadata(DEFAULT_OCCUPANCY_STEM)
    if meta["sha256"] != DEFAULT_OCCUPANCY_SHA256:
        raise CheckpointError(f"{DEFAULT_OCCUPANCY_STEM}.json records sha256 {meta['sha256']}, "
                              f"bayesgrasp pins {DEFAULT_OCCUPANCY_SHA256}")
    net = load(DEFAULT_OCCUPANCY_STEM)
    if not isinstance(net, ConvOccupancyNetwork):
        raise CheckpointError(f"{DEFAULT_OCCUPANCY_STEM}.json describes {type(net).__name__}, "
                              "not a ConvOccupancyNetwork")
    return net.eval()
