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
    from bayesgrasp.planning.posterior import GraspModel

__all__ = [
    "DEFAULT_GRASP_SHA256",
    "DEFAULT_OCCUPANCY_SHA256",
    "DEFAULT_OCCUPANCY_STEM",
    "MODELS_DIR",
    "default_grasp_stem",
    "load_default_grasp_model",
    "load_default_occupancy",
]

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
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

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


DEFAULT_GRASP_SHA256: dict[int, str] = {
    4: "d489f62d3efc2837dc120f098ea50b97dcdc67b25893399265e90fcadcbf63b6",
    6: "67eaa24862f7cc3658c5f10063510c128a4e27416e9dae01e6e75fdb45a48abb",
}
"""sha256 of ``grasp{4,6}_default.pt`` per DoF (the trained GraspModel: occupancy
network + ratio ensemble); see ``models/README.md`` for the commands that made them."""


def default_grasp_stem(dof: int) -> Path:
    """Stem of the shipped grasp model of ``dof`` (4 or 6)."""
    if dof not in (4, 6):
        raise ValueError(f"dof must be 4 or 6, got {dof!r}")
    return MODELS_DIR / f"grasp{dof}_default"


def load_default_grasp_model(dof: int = 4) -> GraspModel:
    """The shipped :class:`~bayesgrasp.planning.posterior.GraspModel` of ``dof``, checksum-verified, eval mode.

    Raises:
        FileNotFoundError: this build ships no model of that DoF.
        bayesgrasp.nre.checkpoint.CheckpointError: the weights' sha256 differs
            from :data:`DEFAULT_GRASP_SHA256` or from the JSON's record.
    """
    from bayesgrasp.nre.checkpoint import CheckpointError, load, read_metadata
    from bayesgrasp.planning.posterior import GraspModel

    stem = default_grasp_stem(dof)
    pt = stem.with_name(stem.name + ".pt")
    if not pt.is_file() or dof not in DEFAULT_GRASP_SHA256:
        raise FileNotFoundError(f"no shipped {dof}-DoF grasp model ({pt})")
    digest = hashlib.sha256(pt.read_bytes()).hexdigest()
    if digest != DEFAULT_GRASP_SHA256[dof]:
        raise CheckpointError(f"{pt} has sha256 {digest}, bayesgrasp pins {DEFAULT_GRASP_SHA256[dof]} (file corrupted or replaced)")
    meta = read_metadata(stem)
    if meta["sha256"] != digest:
        raise CheckpointError(f"{stem}.json records sha256 {meta['sha256']}, the weights have {digest}")
    model = load(stem)
    if not isinstance(model, GraspModel):
        raise CheckpointError(f"{stem}.json describes {type(model).__name__}, not a GraspModel")
    return model.eval()


def load_grasp_model(dof: int, stem: str | Path | None = None, *, option: str = "--model",
                     dof_option: str | None = None) -> GraspModel:
    """The grasp model of ``dof``: the checkpoint ``stem`` (``STEM.pt`` + ``STEM.json``), or the shipped one.

    Args:
        dof: 4 or 6; the model's DoF must match.
        stem: a checkpoint written by ``bayesgrasp.nre.checkpoint.save`` (a trailing
            ``.pt``/``.json`` is accepted); None for :func:`load_default_grasp_model`.
        option, dof_option: the command-line flags to name in error messages.

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model of that DoF.
        TypeError: the checkpoint is not a GraspModel.
        ValueError: the checkpoint's model has another DoF (or its weights were altered).
    """
    if dof not in (4, 6):
        raise ValueError(f"dof must be 4 or 6, got {dof!r}")
    if stem is None:
        try:
            return load_default_grasp_model(dof)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{err}; train one or pass {option} STEM (a GraspModel checkpoint)") from None
    from bayesgrasp.nre.checkpoint import load
    from bayesgrasp.planning.posterior import GraspModel

    base = Path(stem)
    if base.suffix in (".pt", ".json"):
        base = base.with_suffix("")
    missing = [str(base.with_name(base.name + ext)) for ext in (".pt", ".json") if not base.with_name(base.name + ext).is_file()]
    if missing:
        raise FileNotFoundError(f"{option} {stem}: checkpoint file(s) not found: {', '.join(missing)}")
    model = load(base)  # verifies the weights against the sha256 its JSON records
    if not isinstance(model, GraspModel):
        raise TypeError(f"{option} {stem} holds a {type(model).__name__}, not a GraspModel")
    if int(model.dof) != dof:
        hint = f"; pass {dof_option} {model.dof}" if dof_option else ""
        raise ValueError(f"{option} {stem} is a {model.dof}-DoF grasp model, {dof}-DoF needed{hint}")
    return model.eval()
