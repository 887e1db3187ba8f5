"""bayesgrasp.nre: neural ratio estimation.

An estimator maps ``(theta, x)`` to ``log r = log p(theta | x) / p(theta)``
(:mod:`~bayesgrasp.nre.estimators`, with manifold feature maps in
:mod:`~bayesgrasp.nre.embeddings`); a loss module wraps it for training
(:mod:`~bayesgrasp.nre.losses`); :mod:`~bayesgrasp.nre.ensembles` combines
several; :mod:`~bayesgrasp.nre.training` fits them and
:mod:`~bayesgrasp.models.checkpoint` saves and rebuilds them.
"""

from bayesgrasp.models.checkpoint import (
    REGISTRY,
    CheckpointError,
    load,
    register_checkpointable,
    save,
)
from bayesgrasp.nre.embeddings import (
    AngleS1,
    BoxScale,
    IdentityEmbedding,
    ProductEmbedding,
    QuaternionToMatrix,
    r3s1_embedding,
    r3s3_embedding,
)
from bayesgrasp.nre.ensembles import RatioEnsemble, combine_log_ratios
from bayesgrasp.nre.estimators import RatioEstimator
from bayesgrasp.nre.losses import BNRELoss, LabelledNRELoss, NRELoss
from bayesgrasp.nre.training import TrainingHistory, evaluate, fit

__all__ = [
    "REGISTRY",
    "AngleS1",
    "BNRELoss",
    "BoxScale",
    "CheckpointError",
    "IdentityEmbedding",
    "LabelledNRELoss",
    "NRELoss",
    "ProductEmbedding",
    "QuaternionToMatrix",
    "RatioEnsemble",
    "RatioEstimator",
    "TrainingHistory",
    "combine_log_ratios",
    "evaluate",
    "fit",
    "load",
    "r3s1_embedding",
    "r3s3_embedding",
    "register_checkpointable",
    "save",
]
