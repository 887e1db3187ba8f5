"""The explicit list of checkpointable classes: what a checkpoint may name.

:data:`CHECKPOINTABLE` maps each registered checkpoint name to the
``"module:qualname"`` of the class that :func:`bayesgrasp.models.checkpoint.load`
rebuilds for it.  It is the allow-list of the checkpoint format: ``load``
imports a module only when it is the module listed here for the class that a
checkpoint names, never a module read from the checkpoint's JSON (whose
``module`` field must agree with this list, or the file is refused before
anything is imported).

The imports are lazy (:func:`import_listed`), so this module imports nothing
from bayesgrasp and no import cycle runs through it.

A new checkpointable class needs both its ``@register_checkpointable(name)``
decorator and a line here (``tests/nre/test_checkpoint.py`` checks that the
two agree).  A class decorated at run time but not listed (a test's or a
user's own class) can be saved and loaded in the process that defined it;
loading never imports it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import MappingProxyType

__all__ = ["CHECKPOINTABLE", "import_listed", "listed_location"]

CHECKPOINTABLE: Mapping[str, str] = MappingProxyType(
    {
        "AmortisedHead": "bayesgrasp.planning.amortised:AmortisedHead",
        "AngleS1": "bayesgrasp.nre.embeddings:AngleS1",
        "BoxScale": "bayesgrasp.nre.embeddings:BoxScale",
        "ConvOccupancyNetwork": "bayesgrasp.perception.occupancy:ConvOccupancyNetwork",
        "GraspModel": "bayesgrasp.planning.posterior:GraspModel",
        "GraspRatioEstimator": "bayesgrasp.nre.grasp_estimators:GraspRatioEstimator",
        "ImageRatio": "bayesgrasp.nre.multifinger:ImageRatio",
        "IdentityEmbedding": "bayesgrasp.nre.embeddings:IdentityEmbedding",
        "MultiFingerModel": "bayesgrasp.planning.multifinger:MultiFingerModel",
        "ProductEmbedding": "bayesgrasp.nre.embeddings:ProductEmbedding",
        "QuaternionToMatrix": "bayesgrasp.nre.embeddings:QuaternionToMatrix",
        "RatioEnsemble": "bayesgrasp.nre.ensembles:RatioEnsemble",
        "RatioEstimator": "bayesgrasp.nre.estimators:RatioEstimator",
        "Scene6Model": "bayesgrasp.planning.scene6:Scene6Model",
        "StateRatio": "bayesgrasp.nre.multifinger:StateRatio",
        "SuccessRatio": "bayesgrasp.nre.multifinger:SuccessRatio",
        "TSDFRatio": "bayesgrasp.nre.scene6:TSDFRatio",
        "UNetSegmenter": "bayesgrasp.perception.unet_segmenter:UNetSegmenter",
    }
)
"""Checkpoint name -> ``"module:qualname"`` of every checkpointable class in bayesgrasp."""


def listed_location(name: str) -> tuple[str, str] | None:
    """``(module, qualname)`` listed for the checkpoint name ``name``, or None if it is not listed."""
    entry = CHECKPOINTABLE.get(name) if isinstance(name, str) else None
    if entry is None:
        return None
    module, _, qualname = entry.partition(":")
    return module, qualname


def import_listed(name: str) -> type:
    """Import the class listed for ``name`` from its listed module (which runs its decorator).

    Raises:
        KeyError: ``name`` is not in :data:`CHECKPOINTABLE` (nothing is imported).
        ImportError: the listed module cannot be imported.
        AttributeError: the listed module has no such class.
    """
    location = listed_location(name)
    if location is None:
        raise KeyError(f"{name!r} is not a listed checkpointable class")
    module_name, qualname = location
    obj: object = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not isinstance(obj, type):
        raise AttributeError(f"{module_name}:{qualname} is not a class")
    return obj
