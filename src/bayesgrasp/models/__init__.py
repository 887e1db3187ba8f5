"""How networks are stored, and the ones bayesgrasp ships (package data), verified before use.

This is the lowest layer of the package (docs/ARCHITECTURE.md): it imports no
other subpackage, so that every layer can save and load.
:mod:`~bayesgrasp.models.checkpoint` is the checkpoint format (a state dict and
a JSON that rebuilds the module); :mod:`~bayesgrasp.models.registry` is the
explicit list of classes a checkpoint may name, imported by name when a
checkpoint names one.

``occupancy_default.pt``/``.json``: the default convolutional occupancy network
(:class:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork`, float32),
trained on simulated scenes of the dataset engine; see ``models/README.md`` for
the commands that reproduce it and ``docs/BENCHMARKS.md (section 4)`` for its
held-out IoU.

Every shipped model is pinned twice in this module: the sha256 of its ``.pt``
(``DEFAULT_*_SHA256``) and the checksum of its ``.json`` (``DEFAULT_*_CHECKSUM``,
:data:`SHIPPED_CHECKSUMS`), which covers the class, the config (planning
parameters included) and the weights' hash (see
:func:`bayesgrasp.models.checkpoint.content_checksum`).  The loaders here refuse a
file that differs from either pin, and so does
:func:`bayesgrasp.models.checkpoint.load` for any checkpoint in this folder.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the bottom layer imports no other subpackage, not even for type names:
    # the loaders return the registered classes (ConvOccupancyNetwork, GraspModel) as nn.Module.
    from torch import nn

__all__ = [
    "SHIPPED_AMORTISED_HEADS",
    "find_amortised_head",
    "load_amortised_head",
    "DEFAULT_GRASP_CHECKSUM",
    "DEFAULT_GRASP_NAME",
    "DEFAULT_GRASP_SHA256",
    "DEFAULT_OCCUPANCY_CHECKSUM",
    "DEFAULT_OCCUPANCY_SHA256",
    "DEFAULT_OCCUPANCY_STEM",
    "DEFAULT_THREE_FINGER_CHECKSUM",
    "DEFAULT_THREE_FINGER_SHA256",
    "DEFAULT_THREE_FINGER_STEM",
    "DEFAULT_SCENE6_CHECKSUM",
    "DEFAULT_SCENE6_SHA256",
    "DEFAULT_SCENE6_STEM",
    "MODELS_DIR",
    "SHIPPED_CHECKSUMS",
    "default_grasp_stem",
    "load_default_grasp_model",
    "load_default_occupancy",
    "load_default_three_finger_model",
    "load_default_scene6_model",
    "load_grasp_model",
    "pinned_checksum",
]

MODELS_DIR: Path = Path(__file__).resolve().parent
"""Folder of the shipped checkpoints."""
DEFAULT_OCCUPANCY_STEM: Path = MODELS_DIR / "occupancy_default"
"""Stem of the default occupancy checkpoint (``.pt`` weights, ``.json`` metadata)."""
DEFAULT_OCCUPANCY_SHA256: str = "1394b600fbbd1934afbb969a935471216affd8417e728a6011684ee126b15f2f"
"""sha256 of ``occupancy_default.pt``, pinned here so that replacing both the
weights and their JSON (whose own checksum ``models.checkpoint.load`` verifies) is
still caught."""
DEFAULT_OCCUPANCY_CHECKSUM: str = "d0c6e54b87144181a143d830eaa801327226a11a5b8ae3a4406fc8824a254520"
"""Checksum of ``occupancy_default.json`` (its ``checksum`` field: class, config and weights' sha256)."""


def load_default_occupancy() -> nn.Module:
    """The shipped occupancy network, in eval mode, after checking its sha256.

    Returns:
        ConvOccupancyNetwork (float32, CPU): ``net.encode(points (B, N, 3))``
        then ``net.occupancy(planes, x (B, M, 3))`` in [0, 1].

    Raises:
        FileNotFoundError: the checkpoint files are missing.
        bayesgrasp.models.checkpoint.CheckpointError: the weights' sha256 differs
            from :data:`DEFAULT_OCCUPANCY_SHA256` or from the JSON's record, or
            the JSON was edited (its checksum differs from
            :data:`DEFAULT_OCCUPANCY_CHECKSUM` or from its content).
    """
    from bayesgrasp.models.checkpoint import CheckpointError, load

    pt = DEFAULT_OCCUPANCY_STEM.with_name(DEFAULT_OCCUPANCY_STEM.name + ".pt")
    if not pt.is_file():
        raise FileNotFoundError(f"the shipped occupancy checkpoint {pt} is missing")
    _verify_shipped(DEFAULT_OCCUPANCY_STEM, DEFAULT_OCCUPANCY_SHA256, DEFAULT_OCCUPANCY_CHECKSUM)
    net = load(DEFAULT_OCCUPANCY_STEM)
    if not _instance_of(net, "ConvOccupancyNetwork"):
        raise CheckpointError(f"{DEFAULT_OCCUPANCY_STEM}.json describes {type(net).__name__}, "
                              "not a ConvOccupancyNetwork")
    return net.eval()


DEFAULT_GRASP_NAME: dict[int, str] = {4: "grasp4_r9", 6: "grasp6_r7p"}
"""Name (stem in :data:`MODELS_DIR`) of the default grasp model per DoF.  The 6-DoF default is
``grasp6_r7p`` (issue 13's product model: the ten members of ``grasp6_r7`` and ``grasp6_r7c``, combined by the
mean of their log probabilities, so it plans with the geometric mean of the strict and the benchmark's labels;
``approach_kappa`` 2 and its own optimum calibrator), which matched ``grasp6_r7`` on the same 500 packed
benchmark rounds and beat it on the same 500 pile rounds (docs/BENCHMARKS.md sections 11.19-11.20).  The earlier
defaults stay shipped by name: ``grasp6_r7`` (the default of 11.18-11.19), ``grasp6_r5`` (the default of
11.16-11.17, the proposal of round 7's data), ``grasp6_r3`` (the default of 11.13-11.15), ``grasp6_r1`` (the
proposal of the round-2 data; the default until 11.13) and ``grasp6_r0`` (it was ``grasp6_default``; the
proposal of the round-1 data and the plan-equivalence test need it).  The 4-DoF default is ``grasp4_r9``
(issue 13's first 4-DoF model on the standard training objects: the success classifier through ``grasp6_r7``'s
occupancy encoder on 46,300 top-down lift tests, with its own optimum calibrator), which beat the first 4-DoF model
(``random_urdfs``, the earlier lift test; shipped by name as ``grasp4_r0``, its file was ``grasp4_default``, a name
that now means the default) on the same held-out benchmark rounds (docs/BENCHMARKS.md section 11.22)."""

DEFAULT_GRASP_CHECKSUM: dict[int, str] = {
    4: "7de2557f81bccc3515b389336ea171bae06c3bfbb4afb8014bfb7699f5bda888",
    6: "427cc9384f9b05902936c2667293eeda6921388993cb0859205342627e16e5e1",
}
"""Checksum of the default grasp model's JSON per DoF (:data:`DEFAULT_GRASP_NAME`): class, config (``max_opening``,
``fingertip_offset``, prior box, the occupancy and ratio configs...) and the
weights' sha256, so an edited planning parameter is refused like a changed weight."""

SHIPPED_CHECKSUMS: dict[str, str] = {
    # The first 4-DoF model (``random_urdfs``, the earlier lift test; it was ``grasp4_default``), the 4-DoF default
    # until docs/BENCHMARKS.md 11.22.
    "grasp4_r0": "73c735240984fa98dd51ea4608cf80cd190b59e0ba1ac72d1f86706c9f163142",
    # Issue 13's 4-DoF model on the standard training objects (top-down antipodal proposals, the faithful lift
    # test, ``grasp6_r7``'s encoder) with its optimum calibrator: the 4-DoF default since docs/BENCHMARKS.md 11.22.
    "grasp4_r9": DEFAULT_GRASP_CHECKSUM[4],
    # The first 6-DoF model (``random_urdfs``, the old lift test), the default until issue 13's round 1.
    "grasp6_r0": "d0a10c70d2ff8e94adc55a73f90115ed66f14d17d8f8bf88cca7715fd5412ac1",
    "occupancy_default": DEFAULT_OCCUPANCY_CHECKSUM,
    "three_finger_default": "2555e2d7016ef84a17c7830a77faae29728d24aed0f52cd28d48af010096fc71",
    # The seed's Ch. 8 planner (``bayesgrasp study ch8 --ship``): a TSDF ratio ensemble of 4, with issue 15's
    # isotonic calibrator (``benchmarks/bench_scene6_calibration.py --save-model``; the same weights).
    "scene6_default": "07e55df59024d9331f04fb4da2521b1d775730d3cd0f6d02b33622268e8bc67e",
    # Issue 13's round-1 6-DoF model (standard objects, the faithful lift test, isotonic calibrator):
    # the 6-DoF default until docs/BENCHMARKS.md 11.13, and the proposal of the round-2 data.
    "grasp6_r1": "aed38e37ae93efff3bcf15760ffe0206783b74835159b1a5e9cb509a785fb106",
    "unet_segmenter": "9be6b2ef5b3c372c12400b770b88e97bf4c68019042cb0bed9fddbc564a9e8ea",
    # Issue 13's classifier round (``--formulation classifier``, round-1 + round-2 data) with the approach
    # prior it plans with (``approach_kappa`` 2) and its optimum calibrator: the 6-DoF default of 11.13-11.15.
    "grasp6_r3": "0bc674237c7109799de690907a0eaed4425fd8350a1ec99a0bb13776fdc84902",
    # Issue 13's round 5: the classifier on rounds 1 + 2 + 4 + 5 (5: antipodal proposals on the six clean views),
    # planning with the pessimistic ensemble (``combine="min"``), ``approach_kappa`` 2 and its optimum
    # calibrator (docs/BENCHMARKS.md 11.15): the 6-DoF default of 11.16-11.17, the proposal of round 7's data.
    "grasp6_r5": "90103582e5cffd1e97cf3d3517d08ddc462ae7ce7404691c8fa5db3018ea0d57",
    # Issue 13's round 7: the classifier on round 7's data through the occupancy encoder retrained on the
    # standard training objects, ``combine="min"``, ``approach_kappa`` 2 and its optimum calibrator
    # (docs/BENCHMARKS.md 11.18): the 6-DoF default of 11.18-11.19.
    "grasp6_r7": "b1af20057890cd523589c02707cf5f1919f7f290be9ac7f4e2ee0ae26753df45",
    # ``grasp6_r7`` retrained on the benchmark's labels (round 7 relabelled: a contact on the approach stops it
    # there, ``bayesgrasp relabel``) with its optimum calibrator: the best pile planner, worse on packed scenes,
    # so not the default (docs/BENCHMARKS.md 11.19).
    "grasp6_r7c": "8b79af7471f8c5f87266557b46eb67c6e0f5ef3e3f9fffd31f743622269dfa34",
    # The product of ``grasp6_r7`` and ``grasp6_r7c`` (their ten members, ``combine="mean_log"``) with its own
    # optimum calibrator: the 6-DoF default since docs/BENCHMARKS.md 11.20.
    "grasp6_r7p": DEFAULT_GRASP_CHECKSUM[6],
    # Issue 16's amortised MAP heads (``load_amortised_head(name)``), each refusing any grasp model but its teacher.
    "amortised6_r1": "bf8db3ce236ee60c14f10da08bb64446a6bbdf2831e9082980639e7218c39a38",
    "amortised4_r0": "3c68a197e051f917ba688a38d93862065821ec7dd9eb397d12a4f6dc08ae38cb",
    "amortised6_r3": "7606cc0d51c81c1d0ac1659ff80f9a88a976920d20a24f7fc2bfb14b40c252ba",
    "amortised6_r5": "0f00e0e4c55e67bab9666707c2599b5551b81fd556b4112337ea6a2ee5ed32bd",
    "amortised6_r7": "09b42a2fa72d41c05e774072f82ef15f4a757a3f6f2a82bd35815072c6559043",
    "amortised6_r7c": "caba35d0666d610983894c72b340d5f7c721c02269da7e2a4fba237b0c33549d",
    "amortised6_r7p": "e783a6a972398c430ed0faf6222e31ca443a33d3fdb0cac7f8b631a73f3b04ae",
    "amortised4_r9": "8179b0ebbb446d924a7bd2fad0b7ae526a7f151fa543f6b3f358ba66e2295300",
}
"""Stem name -> pinned ``checksum`` of every checkpoint shipped in :data:`MODELS_DIR`."""


def pinned_checksum(json_path: str | Path) -> str | None:
    """The pinned checksum of ``json_path`` if it is a shipped checkpoint's JSON in :data:`MODELS_DIR`, else None."""
    path = Path(json_path)
    if path.suffix == ".json":
        path = path.with_suffix("")
    try:
        in_models_dir = path.resolve().parent == Path(MODELS_DIR).resolve()
    except OSError:
        return None
    return SHIPPED_CHECKSUMS.get(path.name) if in_models_dir else None


def _instance_of(obj: object, name: str) -> bool:
    """``isinstance(obj, C)`` for the class ``C`` registered as checkpoint class ``name``.

    Looked up in the checkpoint registry rather than imported, so that this
    package imports no other subpackage of bayesgrasp (the registry imports a
    listed class's module when a checkpoint names it).
    """
    from bayesgrasp.models.checkpoint import REGISTRY

    cls = REGISTRY.get(name)
    return cls is not None and isinstance(obj, cls)


def _verify_shipped(stem: Path, weights_sha256: str, checksum: str) -> None:
    """Check ``stem.pt`` against ``weights_sha256`` and ``stem.json`` against ``checksum``.

    Raises:
        CheckpointError: either differs (the message names the file), or the
            JSON's content does not match its own checksum.
    """
    from bayesgrasp.models.checkpoint import CheckpointError, read_metadata

    pt = stem.with_name(stem.name + ".pt")
    digest = hashlib.sha256(pt.read_bytes()).hexdigest()
    if digest != weights_sha256:
        raise CheckpointError(f"{pt} has sha256 {digest}, bayesgrasp pins {weights_sha256} (file corrupted or replaced)")
    meta = read_metadata(stem)  # verifies the JSON's content against its own checksum
    if meta["sha256"] != weights_sha256:
        raise CheckpointError(f"{stem}.json records weights sha256 {meta['sha256']}, bayesgrasp pins {weights_sha256}")
    if meta["checksum"] != checksum:
        raise CheckpointError(f"{stem}.json has checksum {meta['checksum']}, bayesgrasp pins {checksum} "
                              "(its class, config or metadata differ from the shipped file)")


DEFAULT_GRASP_SHA256: dict[int, str] = {
    4: "c769112edf962a7896d9f395452f058528320e90b3affab7dfd37c253dc592ea",
    6: "0cb01c826add8c4ef26532b9038ff9abd8f6b559ceb9e57b8fc58827366a0005",
}
"""sha256 of the default grasp model's ``.pt`` per DoF (``grasp4_r9.pt``, ``grasp6_r7p.pt``) (the trained GraspModel: occupancy
network + ratio ensemble); see ``models/README.md`` for the commands that made them."""


def default_grasp_stem(dof: int) -> Path:
    """Stem of the shipped grasp model of ``dof`` (4 or 6)."""
    if dof not in (4, 6):
        raise ValueError(f"dof must be 4 or 6, got {dof!r}")
    return MODELS_DIR / DEFAULT_GRASP_NAME[dof]


def load_default_grasp_model(dof: int = 4) -> nn.Module:
    """The shipped :class:`~bayesgrasp.planning.posterior.GraspModel` of ``dof``, checksum-verified, eval mode.

    Raises:
        FileNotFoundError: this build ships no model of that DoF.
        bayesgrasp.models.checkpoint.CheckpointError: the weights' sha256 differs
            from :data:`DEFAULT_GRASP_SHA256` or from the JSON's record, or the
            JSON was edited (its checksum differs from
            :data:`DEFAULT_GRASP_CHECKSUM` or from its content, e.g. a changed
            ``max_opening``).
    """
    from bayesgrasp.models.checkpoint import CheckpointError, load

    stem = default_grasp_stem(dof)
    pt = stem.with_name(stem.name + ".pt")
    if not pt.is_file() or dof not in DEFAULT_GRASP_SHA256 or dof not in DEFAULT_GRASP_CHECKSUM:
        raise FileNotFoundError(f"no shipped {dof}-DoF grasp model ({pt})")
    _verify_shipped(stem, DEFAULT_GRASP_SHA256[dof], DEFAULT_GRASP_CHECKSUM[dof])
    model = load(stem)
    if not _instance_of(model, "GraspModel"):
        raise CheckpointError(f"{stem}.json describes {type(model).__name__}, not a GraspModel")
    return model.eval()


def load_grasp_model(dof: int, stem: str | Path | None = None, *, option: str = "--model",
                     dof_option: str | None = None) -> nn.Module:
    """The grasp model of ``dof``: the checkpoint ``stem`` (``STEM.pt`` + ``STEM.json``), or the shipped one.

    Args:
        dof: 4 or 6; the model's DoF must match.
        stem: a checkpoint written by ``bayesgrasp.models.checkpoint.save`` (a trailing
            ``.pt``/``.json`` is accepted), or the name of a grasp checkpoint shipped in
            :data:`MODELS_DIR` (e.g. ``"grasp6_r0"``) when no such path exists; None, or
            ``"grasp{dof}_default"`` when no such path exists, for :func:`load_default_grasp_model`.
        option, dof_option: the command-line flags to name in error messages.

    Raises:
        FileNotFoundError: no such checkpoint, or no shipped model of that DoF.
        TypeError: the checkpoint is not a GraspModel.
        ValueError: the checkpoint's model has another DoF, or it was altered
            (``CheckpointError``: its weights, or its JSON's class or config
            such as ``max_opening``, differ from the checksum it records).
    """
    if dof not in (4, 6):
        raise ValueError(f"dof must be 4 or 6, got {dof!r}")
    if stem is None:
        try:
            return load_default_grasp_model(dof)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{err}; train one or pass {option} STEM (a GraspModel checkpoint)") from None
    from bayesgrasp.models.checkpoint import load

    base = Path(stem)
    if base.suffix in (".pt", ".json"):
        base = base.with_suffix("")
    if len(base.parts) == 1 and base.name == f"grasp{dof}_default" and not base.with_name(base.name + ".json").exists():
        return load_grasp_model(dof, None, option=option, dof_option=dof_option)  # the default by its generic name
    shipped = MODELS_DIR / base.name
    if (len(base.parts) == 1 and base.name in SHIPPED_CHECKSUMS and not base.with_name(base.name + ".json").exists()
            and shipped.with_name(base.name + ".json").is_file()):
        base = shipped  # a shipped checkpoint by name
    missing = [str(base.with_name(base.name + ext)) for ext in (".pt", ".json") if not base.with_name(base.name + ext).is_file()]
    if missing:
        raise FileNotFoundError(f"{option} {stem}: checkpoint file(s) not found: {', '.join(missing)}")
    model = load(base)  # verifies the JSON against its checksum and the weights against its sha256
    if not _instance_of(model, "GraspModel"):
        raise TypeError(f"{option} {stem} holds a {type(model).__name__}, not a GraspModel")
    if int(model.dof) != dof:
        hint = f"; pass {dof_option} {model.dof}" if dof_option else ""
        raise ValueError(f"{option} {stem} is a {model.dof}-DoF grasp model, {dof}-DoF needed{hint}")
    return model.eval()


DEFAULT_THREE_FINGER_STEM: Path = MODELS_DIR / "three_finger_default"
"""Stem of the shipped three-finger planner (the seed's Ch. 7; ``models/README.md`` has the command)."""
DEFAULT_THREE_FINGER_SHA256: str = "71dbc585fca5c7fae37e52f168c835c100cc6a2ba7ca909fe458329d6d17ab32"
"""sha256 of ``three_finger_default.pt``."""
DEFAULT_THREE_FINGER_CHECKSUM: str = SHIPPED_CHECKSUMS["three_finger_default"]
"""Checksum of ``three_finger_default.json``."""


def load_default_three_finger_model() -> nn.Module:
    """The shipped :class:`~bayesgrasp.planning.multifinger.MultiFingerModel`, checksum-verified, eval mode.

    Plan with it through ``bayesgrasp.planning.plan(observation, model, generator=...)``: one depth
    view from its training camera (``model.K``, ``model.T_world_camera``: the benchmark camera at
    80x60, or a multiple of it, from the side view).

    Raises:
        bayesgrasp.models.checkpoint.CheckpointError: the weights or the JSON differ from the pins.
    """
    from bayesgrasp.models.checkpoint import CheckpointError, load

    stem = DEFAULT_THREE_FINGER_STEM
    _verify_shipped(stem, DEFAULT_THREE_FINGER_SHA256, DEFAULT_THREE_FINGER_CHECKSUM)
    model = load(stem)
    if not _instance_of(model, "MultiFingerModel"):
        raise CheckpointError(f"{stem}.json describes {type(model).__name__}, not a MultiFingerModel")
    return model.eval()


DEFAULT_SCENE6_STEM: Path = MODELS_DIR / "scene6_default"
"""Stem of the shipped Ch. 8 planner (scene-conditioned 6-DoF, Panda hand; ``models/README.md`` has the command)."""
DEFAULT_SCENE6_SHA256: str = "32479a0079a06dc92c829c1049bd3ecdad8c2bdaf7c6efcd8f345a049ec43fef"
"""sha256 of ``scene6_default.pt``."""
DEFAULT_SCENE6_CHECKSUM: str = SHIPPED_CHECKSUMS["scene6_default"]
"""Checksum of ``scene6_default.json``."""


def load_default_scene6_model() -> nn.Module:
    """The shipped :class:`~bayesgrasp.planning.scene6.Scene6Model`, checksum-verified, eval mode.

    Plan with it through ``bayesgrasp.planning.plan(observation, model, generator=...)``: depth
    views of one object on the table (fused into the 40^3 TSDF of the 0.3 m workspace; it was
    trained on 4 views of a 90 degree arc, 160x120), grasps for the Panda hand in the world frame.

    Raises:
        bayesgrasp.models.checkpoint.CheckpointError: the weights or the JSON differ from the pins.
    """
    from bayesgrasp.models.checkpoint import CheckpointError, load

    stem = DEFAULT_SCENE6_STEM
    _verify_shipped(stem, DEFAULT_SCENE6_SHA256, DEFAULT_SCENE6_CHECKSUM)
    model = load(stem)
    if not _instance_of(model, "Scene6Model"):
        raise CheckpointError(f"{stem}.json describes {type(model).__name__}, not a Scene6Model")
    return model.eval()


SHIPPED_AMORTISED_HEADS: dict[str, str] = {
    "amortised6_r1": "grasp6_r1",
    "amortised4_r0": "grasp4_r0",
    "amortised6_r3": "grasp6_r3",
    "amortised6_r5": "grasp6_r5",
    "amortised6_r7": "grasp6_r7",
    "amortised6_r7c": "grasp6_r7c",
    "amortised6_r7p": "grasp6_r7p",
    "amortised4_r9": "grasp4_r9",
}
"""Shipped amortised MAP heads (``bayesgrasp.planning.amortised.AmortisedHead``): stem name -> the
shipped grasp model it was distilled from (each head also records that model's fingerprint and
refuses any other model)."""


def load_amortised_head(stem: str | Path) -> nn.Module:
    """An amortised MAP head: the checkpoint ``stem`` (``STEM.pt`` + ``STEM.json``) or a shipped name (eval mode).

    Raises:
        FileNotFoundError: no such checkpoint.
        TypeError: the checkpoint is not an AmortisedHead.
        bayesgrasp.models.checkpoint.CheckpointError: a file differs from its checksum (or, for a
            shipped head, from the pin in :data:`SHIPPED_CHECKSUMS`).
    """
    from bayesgrasp.models.checkpoint import load

    base = Path(stem)
    if base.suffix in (".pt", ".json"):
        base = base.with_suffix("")
    if len(base.parts) == 1 and base.name in SHIPPED_AMORTISED_HEADS and not base.with_name(base.name + ".json").exists():
        base = MODELS_DIR / base.name
    missing = [str(base.with_name(base.name + ext)) for ext in (".pt", ".json") if not base.with_name(base.name + ext).is_file()]
    if missing:
        raise FileNotFoundError(f"amortised head {stem}: checkpoint file(s) not found: {', '.join(missing)}")
    head = load(base)
    if not _instance_of(head, "AmortisedHead"):
        raise TypeError(f"{stem} holds a {type(head).__name__}, not an AmortisedHead")
    return head.eval()


def find_amortised_head(teacher_fingerprint: str) -> Path | None:
    """Stem of the shipped amortised head distilled from the grasp model of this fingerprint, or None.

    ``teacher_fingerprint``: ``bayesgrasp.planning.amortised.model_fingerprint(model)``; compared with
    the fingerprint each shipped head's JSON records (no weights are read).
    """
    from bayesgrasp.models.checkpoint import read_metadata

    for name in SHIPPED_AMORTISED_HEADS:
        stem = MODELS_DIR / name
        if not stem.with_name(name + ".json").is_file():
            continue
        if read_metadata(stem)["config"].get("teacher_fingerprint") == teacher_fingerprint:
            return stem
    return None
