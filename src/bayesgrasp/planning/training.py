"""Train a :class:`~bayesgrasp.planning.posterior.GraspModel` on datasets of the engine.

Pipeline (the seed's Ch. 9-10, with the proposal correction):

1. :func:`prepare_scenes` reads generated datasets (``bayesgrasp generate``
   with a point-cloud configuration such as ``grasp4_packed``/``grasp6_packed``),
   encodes each scene's observed point cloud P once with the frozen occupancy
   network (feature planes, ``(S, 3, C, R, R)``), converts the grasps to the
   estimator's h (4-DoF angle -> (cos a, sin a)) and computes each row's
   importance log-weight ``log w = log p(h | o = 1, P) - log q(h | obs)``
   to the stated prior (the occupancy grasp prior, normalised per scene
   exactly as :class:`~bayesgrasp.planning.proposals.OccupancyPriorProposal`
   normalises it, so prior-drawn rows of a mixture get ``w <= 1 / w_prior``);
2. :func:`train_grasp_model` fits K :class:`~bayesgrasp.nre.grasp_estimators.GraspRatioEstimator`
   members with an NRE loss, each with its own initial weights and batch
   stream, keeping the best validation state.  A batch is
   ``scenes_per_batch`` scenes, each embedded once for all its rows.  Two
   formulations of the same ratio r(S = 1 | h, obs) = p(h | S = 1, obs) / p(h | obs):

   - ``"positive"`` (default): theta = h; the joint side is successful grasps
     of a scene, the marginal side any grasp of the same scene (equal numbers
     of each, weights ``w`` on both), plain NRE
     (:func:`positive_loss`);
   - ``"labelled"``: theta = [h, S], joint tuples (h_i, S_i, obs) against
     (h_j, S_i, obs) with h_j from the same scene, weights w_i and w_i w_j
     (:class:`~bayesgrasp.nre.losses.LabelledNRELoss`'s rule, :func:`grasp_loss`).

   - ``"classifier"``: theta = h, a success classifier p(S = 1 | h, obs) fitted by binary
     cross-entropy on every row of a scene with **no importance weights**
     (:func:`classifier_loss`): the conditional p(S | h, obs) does not depend on the proposal
     that drew h, so rows from posterior proposals count in full, where the weighted losses
     keep only their effective sample size (a few % of the rows once proposals follow a
     posterior: docs/BENCHMARKS.md 11.11).  The ensemble turns the logits into
     log r = log sigmoid(logit) - log p(S = 1 | obs) (``RatioEnsemble(member_output="logit")``),
     p(S = 1 | obs) the training scenes' weighted rate under the prior; it is trusted where the
     proposals had support (the prior's share of a mixture proposal covers the prior).

   The first two share the optimum for S = 1, but not the statistics: with ~3 %
   successes under the prior, the labelled loss spends 97 % of every batch on
   S = 0 tuples whose joint and negative terms nearly cancel, and their
   gradient noise drowns the signal (docs/BENCHMARKS.md, section 6, compares the
   variants: ``benchmarks/bench_grasp_training.py``).  The labelled form stays for
   its success-probability identity (:mod:`bayesgrasp.planning.posterior`);
   a theta = h model reports p(S = 1 | h, obs) = min(1, r p) with p the
   training scenes' positive rate under the prior.

Why the weighted fit targets the posterior under the stated prior, and what
an unweighted one (``weighting="none"``) gives instead, is derived in
:mod:`bayesgrasp.planning.posterior`.  Rows the simulator marked invalid
(physics blow-ups) are left out; they are rare (docs/BENCHMARKS.md, section 3).
With prior weighting, rows outside the prior's support (w = 0: e.g. a
heuristic grasp whose fingertip centre leaves the box) are dropped too.

Why not :func:`bayesgrasp.nre.training.fit`: it iterates a DataLoader of
(theta, x) rows; here x is a 150k-float feature-plane stack shared by hundreds of
rows, and embedding it once per scene and batch is the whole speed-up.  The
optimiser, clipping and best-state logic follow ``fit``'s conventions.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.proposals import ProposalContext
from bayesgrasp.geometry.rotations import quat_xyzw_multiply
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.grasp_estimators import GraspRatioEstimator, planes_to_tensor
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.planning.posterior import GraspModel
from bayesgrasp.planning.proposals import OccupancyPriorProposal

__all__ = [
    "FORMULATIONS", "GraspTrainingConfig", "SceneTensors", "classifier_loss", "grasp_loss", "positive_loss", "prepare_scenes",
    "train_grasp_model",
]


@dataclass
class SceneTensors:
    """Training rows of many scenes, grouped by scene.

    Attributes:
        seeds: (S,) scene seeds.
        planes: (S, 3, C, R, R) float32 occupancy feature planes of each scene.
        h: (G, D) float32 grasps in the estimator's form (D = 5: x, cos a, sin a; D = 7: x, quat_xyzw).
        success: (G,) float32 labels in {0, 1}.
        log_w: (G,) float64 importance log-weights to the stated prior (0 when unweighted).
        starts: (S + 1,) int64 row offsets: scene s owns rows ``starts[s]:starts[s + 1]``.
        dof: 4 or 6.
        weighting: "prior" or "none".
        sources: dataset folders read.
    """

    seeds: torch.Tensor
    planes: torch.Tensor
    h: torch.Tensor
    success: torch.Tensor
    log_w: torch.Tensor
    starts: torch.Tensor
    dof: int
    weighting: str
    sources: list[str] = field(default_factory=list)

    @property
    def n_scenes(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def n_grasps(self) -> int:
        return int(self.h.shape[0])

    @property
    def positive_rate(self) -> float:
        return float(self.success.mean()) if self.n_grasps else float("nan")

    def weighted_positive_rate(self) -> float:
        """Positive rate the prior would give, estimated by self-normalised importance weights."""
        w = torch.exp(self.log_w - self.log_w.max())
        return float((w * self.success.double()).sum() / w.sum())

    def effective_sample_size(self) -> float:
        """Kish ESS of the importance weights: (sum w)^2 / sum w^2."""
        w = torch.exp(self.log_w - self.log_w.max())
        return float(w.sum() ** 2 / (w * w).sum())

    @property
    def positive_scenes(self) -> torch.Tensor:
        """(S',) indices of the scenes with at least one success."""
        return torch.nonzero(self.pos_starts[1:] > self.pos_starts[:-1]).squeeze(-1)

    @property
    def pos_rows(self) -> torch.Tensor:
        """(P,) row indices of the successes, grouped by scene (see :attr:`pos_starts`)."""
        return torch.nonzero(self.success > 0).squeeze(-1)

    @property
    def pos_starts(self) -> torch.Tensor:
        """(S + 1,) offsets into :attr:`pos_rows` per scene."""
        if getattr(self, "_pos_starts", None) is None:
            cum = torch.zeros(self.n_grasps + 1, dtype=torch.int64)
            cum[1:] = torch.cumsum((self.success > 0).long(), 0)
            self._pos_starts = cum[self.starts]
        return self._pos_starts

    def summary(self) -> dict[str, Any]:
        return {
            "scenes": self.n_scenes, "grasps": self.n_grasps, "positives": int(self.success.sum()),
            "positive_rate": self.positive_rate, "prior_positive_rate": self.weighted_positive_rate(),
            "ess": self.effective_sample_size(), "weighting": self.weighting,
            "seed_range": [int(self.seeds.min()), int(self.seeds.max())] if self.n_scenes else None,
            "sources": list(self.sources),
        }


def _estimator_h(h: torch.Tensor, dof: int) -> torch.Tensor:
    """Dataset h (n, 4) position + angle or (n, 7) -> the estimator's (n, 5) or (n, 7)."""
    if dof == 6:
        q = h[:, 3:7] / h[:, 3:7].norm(dim=-1, keepdim=True)
        return torch.cat([h[:, :3], q], dim=-1)
    a = h[:, 3]
    return torch.cat([h[:, :3], torch.cos(a)[:, None], torch.sin(a)[:, None]], dim=-1)


#: The workspace centre (m) the turns of :func:`prepare_scenes` are about: the centre of the square crop.
_TURN_CENTRE = (0.15, 0.15)


def _turn(points: torch.Tensor, h: torch.Tensor, dof: int, angle: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Points (N, 3) and dataset grasps h (n, 4 | 7) turned by ``angle`` about the vertical through the centre."""
    if angle == 0.0:
        return points, h
    c, s_ = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    centre = torch.tensor([*_TURN_CENTRE, 0.0], dtype=torch.float64)
    pts = (points - centre) @ R.T + centre
    pos = (h[:, :3] - centre) @ R.T + centre
    if dof == 4:  # R = Rz(a) Rx(pi) -> Rz(angle + a) Rx(pi)
        a = torch.remainder(h[:, 3] + angle + math.pi, 2 * math.pi) - math.pi
        return pts, torch.cat([pos, a[:, None]], dim=-1)
    qz = torch.tensor([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], dtype=torch.float64).expand(h.shape[0], 4)
    return pts, torch.cat([pos, quat_xyzw_multiply(qz, h[:, 3:7])], dim=-1)


def prepare_scenes(
    folders: str | Path | Sequence[str | Path],
    occupancy: torch.nn.Module,
    *,
    weighting: str = "prior",
    n_normalizer: int = 32768,
    max_scenes: int | None = None,
    turns: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> SceneTensors:
    """Encode every scene once and collect its labelled grasps.

    ``turns`` > 1 adds copies of every scene turned by multiples of 90 degrees
    about the vertical axis through the workspace centre (turn k of ``turns``
    in {1, 2, 4}: k * 360 / turns degrees): the point cloud and the grasps
    turn together, the labels stay (gravity and the table plane are
    invariant under the turn), the proposal density stays (the turned
    proposal is an isometric copy), and the prior's weight is recomputed on
    the turned cloud.  The crop box is square about that centre, so nothing
    leaves it.  Each copy is a scene of its own (its own planes), under the
    same scene seed.

    Args:
        folders: one or more dataset folders of the same DoF (rounds of SNRE pool here).
        occupancy: the (frozen) occupancy network of the model to train.
        weighting: ``"prior"`` (importance weights to the occupancy grasp prior) or ``"none"``.
        turns: 1 (no augmentation), 2 or 4 turned copies of each scene.
        n_normalizer: Monte Carlo points for each scene's prior normaliser (as the proposal).
        max_scenes: use only the first scenes of each folder (tests, quick runs).
        progress: ``callback(done, total)`` per scene.

    Raises:
        ValueError: mixed DoFs, a dataset without point clouds, or no usable scene.
    """
    if weighting not in ("prior", "none"):
        raise ValueError(f"weighting must be 'prior' or 'none', got {weighting!r}")
    if turns not in (1, 2, 4):
        raise ValueError(f"turns must be 1, 2 or 4 (multiples of 90 degrees keep the square crop), got {turns!r}")
    if isinstance(folders, (str, Path)):
        folders = [folders]
    datasets = [GraspDataset(f) for f in folders]
    if not datasets:
        raise ValueError("folders must name at least one dataset")
    dofs = {d.dof for d in datasets}
    if len(dofs) != 1:
        raise ValueError(f"datasets mix dof {sorted(dofs)}")
    dof = dofs.pop()
    for d in datasets:
        if "points" not in d.observation_keys:
            raise ValueError(f"{d.folder} has no point clouds (generate with a point_cloud configuration)")
    prior_prop = OccupancyPriorProposal(dof, n_normalizer=n_normalizer, network=occupancy)
    dtype = next(occupancy.parameters()).dtype
    jobs = [(d, i) for d in datasets for i in range(len(d) if max_scenes is None else min(max_scenes, len(d)))]
    seeds, planes, hs, ss, lws, counts = [], [], [], [], [], []
    seen: set[int] = set()
    for done, (d, i) in enumerate(jobs):
        idx = d.scene_grasp_indices(i)
        valid = d.grasp_arrays["valid"][idx]
        idx = idx[valid]
        seed = int(d.scene_seeds[i])
        if seed in seen:
            raise ValueError(f"scene seed {seed} appears twice across {[str(x.folder) for x in datasets]}")
        seen.add(seed)
        if len(idx) < 2:
            if progress is not None:
                progress(done + 1, len(jobs))
            continue
        obs = d.observation(i)
        points0 = obs["points"].to(torch.float64)
        h0 = d.h(idx).to(torch.float64)
        for k in range(turns):
            points, h_raw = _turn(points0, h0, dof, 2.0 * math.pi * k / turns)
            with torch.no_grad():
                pl = occupancy.encode(points.to(dtype)[None])
            sel = idx
            if weighting == "prior":
                # The prior reads the points only; the context's normals just have to be unit vectors.
                up = torch.zeros_like(points)
                up[:, 2] = 1.0
                ctx = ProposalContext(points, up, {"points": points.numpy()})
                log_p = prior_prop.log_prob(h_raw, ctx)
                log_w = log_p - torch.from_numpy(d.grasp_arrays["log_q"][idx])
                if bool(torch.isnan(log_w).any() or (log_w == math.inf).any()):
                    raise ValueError(f"scene {seed}: non-finite importance weights (q = 0 where the prior is > 0?)")
                # Rows outside the prior's support (w = 0) carry nothing; drop them.
                keep = torch.isfinite(log_w)
                sel, h_raw, log_w = idx[keep.numpy()], h_raw[keep], log_w[keep]
                if len(sel) < 2:
                    continue
            else:
                log_w = torch.zeros(len(idx), dtype=torch.float64)
            seeds.append(seed)
            planes.append(planes_to_tensor(pl)[0].to(torch.float32))
            hs.append(_estimator_h(h_raw, dof).to(torch.float32))
            ss.append(torch.from_numpy(d.grasp_arrays["label"][sel].astype(np.float32)))
            lws.append(log_w)
            counts.append(len(sel))
        if progress is not None:
            progress(done + 1, len(jobs))
    if not seeds:
        raise ValueError("no scene has two or more valid grasps")
    log_w = torch.cat(lws)
    starts = torch.zeros(len(counts) + 1, dtype=torch.int64)
    starts[1:] = torch.cumsum(torch.tensor(counts), 0)
    return SceneTensors(torch.tensor(seeds, dtype=torch.int64), torch.stack(planes), torch.cat(hs), torch.cat(ss),
                        log_w, starts, dof, weighting, [str(d.folder) for d in datasets])


FORMULATIONS = ("positive", "labelled", "classifier")


@dataclass
class GraspTrainingConfig:
    """Hyper-parameters of :func:`train_grasp_model` (all recorded in the checkpoint's history).

    Attributes:
        n_members: ensemble size (the seed's Ch. 10: 5).
        steps: optimiser steps per member.
        scenes_per_batch, grasps_per_scene: batch = scenes x rows per scene.
        lr, lr_final: Adam learning rate, cosine-annealed to ``lr_final``.
        weight_decay: AdamW decoupled weight decay.
        grad_clip: max gradient norm.
        eval_every: steps between validation losses (the best state is kept).
        val_batches: fixed validation batches per evaluation.
        reduced_dim, hidden, crop_k, box_k: estimator sizes (see GraspRatioEstimator).
        formulation: ``"positive"`` (default: NRE of r(h | obs) = p(h | S = 1, obs) / p(h | obs),
            successful grasps against any grasp of the same scene, theta = h),
            ``"labelled"`` (theta = [h, S], :class:`~bayesgrasp.nre.losses.LabelledNRELoss`) or
            ``"classifier"`` (theta = h, unweighted binary cross-entropy on S; the module docstring).
        seed: member k uses weights seed ``seed + k`` and batch stream ``seed + 1000 (k + 1)``.
    """

    n_members: int = 5
    steps: int = 2000
    scenes_per_batch: int = 16
    grasps_per_scene: int = 32
    lr: float = 2e-3
    lr_final: float = 5e-5
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    eval_every: int = 50
    val_batches: int = 16
    reduced_dim: int = 8
    hidden: tuple[int, ...] = (128, 128)
    crop_k: int = 8
    box_k: tuple[int, int, int] = (2, 4, 4)
    formulation: str = "positive"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_members", "steps", "scenes_per_batch", "grasps_per_scene", "eval_every", "val_batches",
                     "reduced_dim", "crop_k"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.grasps_per_scene < 2:
            raise ValueError("grasps_per_scene must be >= 2 (negatives come from the same scene)")
        for name in ("lr", "lr_final", "grad_clip"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        self.hidden = tuple(int(w) for w in self.hidden)
        self.box_k = tuple(int(k) for k in self.box_k)  # type: ignore[assignment]


def _sample_batch(data: SceneTensors, n: int, m: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene indices (n,) and row indices (n, m), uniform within each scene."""
    s = torch.randint(data.n_scenes, (n,), generator=g)
    lo, count = data.starts[s], data.starts[s + 1] - data.starts[s]
    u = torch.rand(n, m, generator=g, dtype=torch.float64)
    rows = lo[:, None] + (u * count[:, None]).long().clamp(max=(count - 1)[:, None])
    return s, rows


def _sample_positive_batch(data: SceneTensors, n: int, m: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scenes (n,) with a success, m successful rows (n, m) and m rows of any label (n, m) of each."""
    pos_scenes = data.positive_scenes
    s = pos_scenes[torch.randint(len(pos_scenes), (n,), generator=g)]
    lo, count = data.starts[s], data.starts[s + 1] - data.starts[s]
    u = torch.rand(n, m, generator=g, dtype=torch.float64)
    rows = lo[:, None] + (u * count[:, None]).long().clamp(max=(count - 1)[:, None])
    plo, pcount = data.pos_starts[s], data.pos_starts[s + 1] - data.pos_starts[s]
    u = torch.rand(n, m, generator=g, dtype=torch.float64)
    pos = data.pos_rows[plo[:, None] + (u * pcount[:, None]).long().clamp(max=(pcount - 1)[:, None])]
    return s, pos, rows


def positive_loss(estimator: torch.nn.Module, data: SceneTensors, scenes: torch.Tensor, pos: torch.Tensor,
                  rows: torch.Tensor, log_w_shift: float = 0.0) -> torch.Tensor:
    """NRE loss of r(h | obs) = p(h | S = 1, obs) / p(h | obs): successes (joint) vs any grasp (marginal).

    ``scenes`` (n,), successful rows ``pos`` (n, m) and rows of any label
    ``rows`` (n, m) of those scenes.  Both sides are drawn from the proposal;
    the importance weights w = p / q (self-normalised in the batch) turn them
    into p(h | S = 1, obs) and p(h | obs) under the stated prior.  Equal
    numbers of each side per scene make the Bayes-optimal logit log r(h | obs)
    for every scene, however the scenes are drawn.
    """
    h = torch.stack([data.h[pos], data.h[rows]])  # (2, n, m, D)
    x_emb = estimator.embed_x(data.planes[scenes])  # (n, E)
    log_r = estimator.forward_embedded(h, x_emb[:, None, :])  # (2, n, m)
    if data.weighting == "none":
        return F.softplus(-log_r[0]).mean() + F.softplus(log_r[1]).mean()
    w_pos = torch.exp(data.log_w[pos] - log_w_shift).to(log_r.dtype)
    w_any = torch.exp(data.log_w[rows] - log_w_shift).to(log_r.dtype)
    return (w_pos * F.softplus(-log_r[0])).sum() / w_pos.sum() + (w_any * F.softplus(log_r[1])).sum() / w_any.sum()


def grasp_loss(estimator: torch.nn.Module, data: SceneTensors, scenes: torch.Tensor, rows: torch.Tensor,
               log_w_shift: float = 0.0) -> torch.Tensor:
    """Labelled NRE loss of a batch: scenes (n,), rows (n, m) -> scalar.

    Negatives pair row j's h with row j's label and the h of row j + 1 (mod m)
    of the same scene; weights ``w_j`` (joint) and ``w_j w_{j+1}`` (negative).
    """
    h, s = data.h[rows], data.success[rows]  # (n, m, D), (n, m)
    h_neg = torch.roll(h, shifts=-1, dims=1)
    theta = torch.stack([LabelledNRELoss.join(h, s), LabelledNRELoss.join(h_neg, s)])  # (2, n, m, T)
    x_emb = estimator.embed_x(data.planes[scenes])  # (n, E)
    log_r = estimator.forward_embedded(theta, x_emb[:, None, :])  # (2, n, m)
    if data.weighting == "none":
        return F.softplus(-log_r[0]).mean() + F.softplus(log_r[1]).mean()
    w = torch.exp(data.log_w[rows] - log_w_shift).to(log_r.dtype)
    w_neg = w * torch.roll(w, shifts=-1, dims=1)
    return (w * F.softplus(-log_r[0])).sum() / w.sum() + (w_neg * F.softplus(log_r[1])).sum() / w_neg.sum()


def classifier_loss(estimator: torch.nn.Module, data: SceneTensors, scenes: torch.Tensor, rows: torch.Tensor,
                    log_w_shift: float = 0.0) -> torch.Tensor:
    """Binary cross-entropy of the success logit: scenes (n,), rows (n, m) -> scalar, unweighted.

    The estimator's output is the logit of p(S = 1 | h, obs).  Rows are used as drawn: the
    conditional does not depend on the proposal (``log_w_shift`` is unused, for the common signature).
    """
    h, s = data.h[rows], data.success[rows]  # (n, m, D), (n, m)
    x_emb = estimator.embed_x(data.planes[scenes])  # (n, E)
    logit = estimator.forward_embedded(h, x_emb[:, None, :])  # (n, m)
    return F.binary_cross_entropy_with_logits(logit, s.to(logit.dtype))


def _evaluate(est: torch.nn.Module, data: SceneTensors, batches: list[tuple[torch.Tensor, ...]], shift: float,
              loss_fn: Callable[..., torch.Tensor]) -> float:
    est.eval()
    with torch.no_grad():
        vals = [float(loss_fn(est, data, *b, shift)) for b in batches]
    est.train()
    return float(np.mean(vals))


def train_grasp_model(
    train: SceneTensors,
    occupancy: torch.nn.Module,
    config: GraspTrainingConfig | None = None,
    *,
    val: SceneTensors | None = None,
    progress: Callable[[int, int, int, float], None] | None = None,
) -> tuple[GraspModel, dict[str, Any]]:
    """Fit the ensemble; returns the model and a JSON-ready history.

    Args:
        train, val: from :func:`prepare_scenes` (same DoF and weighting; the
            validation scenes must not share seeds with the training scenes).
        occupancy: the network the planes came from (stored in the model).
        config: hyper-parameters.
        progress: ``callback(member, step, steps, loss)`` after every step.
    """
    cfg = config or GraspTrainingConfig()
    if val is not None:
        if val.dof != train.dof or val.weighting != train.weighting:
            raise ValueError("train and val must share dof and weighting")
        overlap = set(train.seeds.tolist()) & set(val.seeds.tolist())
        if overlap:
            raise ValueError(f"validation scenes overlap the training scenes: seeds {sorted(overlap)[:5]}...")
    C, R = int(train.planes.shape[2]), int(train.planes.shape[-1])
    # Weights enter the loss self-normalised per batch; one global shift keeps exp() in range.
    shift = float(train.log_w.max()) if train.weighting == "prior" else 0.0
    val_shift = float(val.log_w.max()) if (val is not None and val.weighting == "prior") else 0.0
    labelled = cfg.formulation == "labelled"
    classifier = cfg.formulation == "classifier"
    sample = _sample_batch if (labelled or classifier) else _sample_positive_batch
    loss_fn = grasp_loss if labelled else (classifier_loss if classifier else positive_loss)
    for name, d in (("train", train), ("val", val)):
        if d is not None and not labelled and len(d.positive_scenes) == 0:
            raise ValueError(f"the {name} scenes hold no successful grasp: nothing to learn r(h | S = 1, obs) from")
    members, history_members = [], []
    t_all = time.process_time()
    for k in range(cfg.n_members):
        est = GraspRatioEstimator(train.dof, feature_dim=C, resolution=R, reduced_dim=cfg.reduced_dim,
                                  hidden=cfg.hidden, crop_k=cfg.crop_k, box_k=cfg.box_k, seed=cfg.seed + k,
                                  labelled=labelled)
        g = torch.Generator().manual_seed(cfg.seed + 1000 * (k + 1))
        gv = torch.Generator().manual_seed(cfg.seed + 1000 * (k + 1) + 1)
        val_batches = [sample(val, cfg.scenes_per_batch, cfg.grasps_per_scene, gv) for _ in range(cfg.val_batches)] \
            if val is not None else []
        opt = torch.optim.AdamW(est.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr_final)
        best_state, best_val, curve = copy.deepcopy(est.state_dict()), math.inf, []
        running, t0 = [], time.process_time()
        skipped = 0
        for step in range(1, cfg.steps + 1):
            loss = loss_fn(est, train, *sample(train, cfg.scenes_per_batch, cfg.grasps_per_scene, g), shift)
            opt.zero_grad(set_to_none=True)
            if not bool(torch.isfinite(loss)):
                skipped += 1  # never step on a non-finite loss (fit's rule)
                sched.step()
                continue
            loss.backward()
            torch.nn.utils.clip_grad_norm_(est.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            running.append(float(loss.detach()))
            if progress is not None:
                progress(k, step, cfg.steps, running[-1])
            if step % cfg.eval_every == 0 or step == cfg.steps:
                tr = float(np.mean(running[-cfg.eval_every:]))
                v = _evaluate(est, val, val_batches, val_shift, loss_fn) if val is not None else tr
                curve.append({"step": step, "train": tr, "val": v if val is not None else None})
                if v < best_val:
                    best_val, best_state = v, copy.deepcopy(est.state_dict())
        est.load_state_dict(best_state)
        est.eval()
        members.append(est)
        history_members.append({"member": k, "best_val": best_val if val is not None else None, "curve": curve,
                                "skipped_steps": skipped, "cpu_s": time.process_time() - t0})
    # theta = h models need p(S = 1 | obs) to report p(S = 1 | h): the training scenes' rate under the prior.
    rate = None if labelled else min(max(train.weighted_positive_rate(), 1e-6), 1.0)
    ensemble = RatioEnsemble(members, "mean_ratio", member_output="logit", log_base_rate=math.log(rate)) if classifier \
        else RatioEnsemble(members, "mean_ratio")
    model = GraspModel(occupancy, ensemble, train.dof, labelled=labelled, success_rate=rate)
    history = {
        "config": asdict(cfg), "train": train.summary(), "val": val.summary() if val is not None else None,
        "members": history_members, "cpu_s": time.process_time() - t_all, "torch_threads": torch.get_num_threads(),
    }
    return model.eval(), history
