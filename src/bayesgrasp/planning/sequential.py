"""Sequential rounds (the seed's SNRE, Ch. 10): simulate where the posterior is, retrain, repeat.

Round 0 is the data of the base proposal (a mixture of the occupancy prior
p_0 and a surface heuristic, ``grasp{4,6}_packed``) and the model trained on
it.  Round t >= 1:

1. generate new scenes whose grasps come from the mixture
   ``0.5 p_0(h | o, P) + 0.5 p_{t-1}(h | S = 1, o, P)`` (:func:`round_config`:
   the posterior of round t-1's model, :class:`~bayesgrasp.planning.proposals.RatioPosteriorProposal`,
   referenced by checkpoint path and sha256 so the dataset's manifest pins it; the spec's
   proposal is built by :func:`~bayesgrasp.planning.proposals.build_proposal` and injected into
   :func:`~bayesgrasp.data.parallel.run_generation`);
2. retrain on the pooled data of rounds 0..t.  Every row carries its
   proposal density, so the importance weights to the stated prior make the
   pool one dataset (the seed instead trains each round on its own round's
   data); the prior component bounds the weights by 2.

Each row also records which component drew it, so the positive rate of
sampling from p_0 and from p_t (the seed's Table II: uniform 0.05 %, p_0
0.96 %, p_1 14 %, p_2 19.62 %) falls out of the data itself
(:func:`component_rates`).
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bayesgrasp.data.dataset import GraspDataset

__all__ = ["component_rates", "round_config"]


def round_config(base: Mapping[str, Any], model_stem: str | Path, dof: int, *, prior_weight: float = 0.5,
                 n_candidates: int = 8192, n_normalizer: int | None = None,
                 name: str | None = None) -> dict[str, Any]:
    """``base`` with its proposal replaced by ``prior_weight p_0 + (1 - prior_weight) posterior(model)``.

    Args:
        base: a generation configuration (its scenes, cameras, noise are kept).
        model_stem: checkpoint stem of the previous round's GraspModel.
        dof: the model's DoF.
        prior_weight: weight of the occupancy prior component, in (0, 1).
        n_candidates: SIR pool of the posterior component.
        n_normalizer: prior draws estimating its normaliser (None: the proposal's default).
    """
    if not 0.0 < prior_weight < 1.0:
        raise ValueError(f"prior_weight must be in (0, 1), got {prior_weight!r}")
    pt = Path(str(model_stem) + ".pt")
    if not pt.is_file():
        raise FileNotFoundError(f"no checkpoint {pt}")
    cfg = copy.deepcopy(dict(base))
    if cfg.get("dof") != dof:
        raise ValueError(f"config dof {cfg.get('dof')} differs from the model's {dof}")
    cfg["name"] = name or f"{cfg['name']}_posterior"
    cfg["proposal"] = {
        "type": "mixture", "weights": [prior_weight, 1.0 - prior_weight],
        "components": [
            {"type": "occupancy_prior", "dof": dof},
            {"type": "posterior", "model": str(Path(model_stem).resolve()), "dof": dof,
             "sha256": hashlib.sha256(pt.read_bytes()).hexdigest(), "n_candidates": n_candidates,
             **({} if n_normalizer is None else {"n_normalizer": int(n_normalizer)})},
        ],
    }
    return cfg


def component_rates(folder: str | Path) -> dict[str, dict[str, float]]:
    """Positive rate of each proposal component recorded in a dataset: name -> {grasps, positives, rate}."""
    ds = GraspDataset(folder)
    names = np.asarray(ds.grasp_arrays["proposal"]).astype(str)
    labels = ds.grasp_arrays["label"]
    valid = ds.grasp_arrays["valid"]
    out: dict[str, dict[str, float]] = {}
    for nm in sorted(set(names.tolist())):
        sel = (names == nm) & valid
        n, k = int(sel.sum()), int(labels[sel].sum())
        out[nm] = {"grasps": n, "positives": k, "rate": k / n if n else float("nan")}
    return out
