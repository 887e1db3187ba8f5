"""Distilling an :class:`~bayesgrasp.planning.amortised.AmortisedHead` from the full MAP planner.

Teacher (:func:`teacher_scene`), per observation: the :class:`~bayesgrasp.planning.posterior.GraspPosterior`
(assembled by :meth:`~bayesgrasp.planning.posterior.GraspPosterior.from_model`, never here),
``n_prior`` prior draws with their log posterior (one gradient-free batch) and the full planner's
MAP plan (:func:`~bayesgrasp.planning.planner.plan_posterior`, its defaults): the k optimised
points and their values.  The pool is the candidates and their log posterior.

Targets (:func:`cell_targets`): per cell of the head's grid, the best candidate whose fingertip
centre c falls in it (its value, c and orientation); cells without a candidate have none.

Loss (:func:`head_loss`), per observation:

- quality: cross-entropy between softmax(logits) over all cells and softmax(t / tau) over the
  cells holding candidates (t their best values, tau = ``temperature``): the head ranks cells as
  the posterior's best grasps do;
- pose, on the cells holding candidates, weighted half uniformly and half by softmax(t / (4 tau)):
  squared offset error in cell units, plus min(|o - o*|^2, |o + o*|^2) for the orientation
  representation o (the grasp turned by pi about its approach axis negates it).

:func:`train_head` fits the head on precomputed planes (the frozen occupancy encoder's) and
targets, Adam, minibatches of observations drawn by a seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bayesgrasp.distributions.occupancy_prior import grasp_point
from bayesgrasp.nre.grasp_estimators import planes_to_tensor
from bayesgrasp.planning.amortised import AmortisedHead, cell_index, orientation_repr
from bayesgrasp.planning.planner import plan_posterior
from bayesgrasp.planning.posterior import GraspPosterior
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["TEACHER_STEPS", "CellTargets", "TeacherScene", "cell_targets", "encode_planes", "head_loss", "stack_targets", "teacher_scene",
           "train_head"]

#: Optimiser steps of the teacher's full MAP plans (the shipped heads were distilled from 25-step plans).
TEACHER_STEPS = 25


@dataclass
class TeacherScene:
    """The teacher's candidates of one observation.

    Attributes:
        h: ``(M, D)`` float64 grasps: ``n_prior`` prior draws, then the MAP plan's k optimised points.
        values: ``(M,)`` their log posterior.
        is_map: ``(M,)`` bool, True for the MAP plan's points.
        plan_time_s: the full planner's wall time on this observation (s).
    """

    h: torch.Tensor
    values: torch.Tensor
    is_map: torch.Tensor
    plan_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"h": self.h, "values": self.values, "is_map": self.is_map, "plan_time_s": self.plan_time_s}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TeacherScene:
        return cls(d["h"], d["values"], d["is_map"], float(d["plan_time_s"]))


def teacher_scene(posterior: GraspPosterior, *, generator: SeedLike, n_prior: int = 2048,
                  plan_options: dict[str, Any] | None = None) -> TeacherScene:
    """Prior draws and the full MAP plan of one observation, with their log posterior (module docstring).

    Args:
        posterior: the observation's grasp posterior.
        generator: the only randomness (prior draws first, then the plan's).
        n_prior: prior draws scored in one batch.
        plan_options: options of :func:`~bayesgrasp.planning.planner.plan_posterior` (default its defaults,
            with :data:`TEACHER_STEPS` optimiser steps).
    """
    g = torch_generator(generator)
    h0 = posterior.posterior.sample_prior(n_prior, generator=g)
    with torch.no_grad():
        v0 = posterior.log_prob(h0)
    # The shipped heads were distilled from 25-step teacher plans for both DoFs (before the 4-DoF planner's
    # default became 15 steps): kept so that their documented commands reproduce them.
    plan = plan_posterior(posterior, generator=g, **{"steps": TEACHER_STEPS, **(plan_options or {})})
    pts = plan.map_result.points.detach().to(h0.dtype)
    vals = plan.map_result.values.detach().to(v0.dtype)
    h = torch.cat([h0, pts])
    values = torch.cat([v0, vals])
    is_map = torch.cat([torch.zeros(n_prior, dtype=torch.bool), torch.ones(pts.shape[0], dtype=torch.bool)])
    finite = torch.isfinite(values)
    return TeacherScene(h[finite], values[finite], is_map[finite], float(plan.timing["total"]))


@dataclass
class CellTargets:
    """Per-cell targets of one observation (or a batch: a leading B axis on every field).

    Attributes:
        has: ``(G,)`` bool, the cell holds a candidate.
        value: ``(G,)`` the best candidate's log posterior (-inf where none).
        c: ``(G, 3)`` its fingertip centre (the cell centre where none).
        orientation: ``(G, O)`` its orientation representation (zeros where none).
    """

    has: torch.Tensor
    value: torch.Tensor
    c: torch.Tensor
    orientation: torch.Tensor


def cell_targets(head: AmortisedHead, scene: TeacherScene) -> CellTargets:
    """The best candidate per cell of ``head``'s grid (module docstring)."""
    h = scene.h.to(torch.float64)
    c = grasp_point(h, head.fingertip_offset)
    cell = cell_index(c, head.prior_low, head.prior_high, head.grid).numpy()
    order = np.argsort(-scene.values.numpy(), kind="stable")
    cells, first = np.unique(cell[order], return_index=True)
    best = torch.from_numpy(order[first])
    cells_t = torch.from_numpy(cells)
    G = head.n_cells
    has = torch.zeros(G, dtype=torch.bool)
    has[cells_t] = True
    value = torch.full((G,), -math.inf, dtype=torch.float64)
    value[cells_t] = scene.values[best].to(torch.float64)
    cc = head.centres.clone()
    cc[cells_t] = c[best]
    o = torch.zeros(G, head.orientation_dim, dtype=torch.float64)
    o[cells_t] = orientation_repr(h[best])
    return CellTargets(has, value, cc, o)


def stack_targets(targets: Sequence[CellTargets]) -> CellTargets:
    """A batch of targets: every field stacked on a new leading axis."""
    return CellTargets(*(torch.stack([getattr(t, f) for t in targets]) for f in ("has", "value", "c", "orientation")))


def head_loss(head: AmortisedHead, planes: torch.Tensor, targets: CellTargets, *,
              temperature: float = 2.0) -> tuple[torch.Tensor, dict[str, float]]:
    """The distillation loss of a batch (module docstring).

    Args:
        planes: ``(B, 3, C, R, R)``.
        targets: batched :class:`CellTargets` (leading B).
        temperature: tau of the quality target, in log-posterior units.

    Returns:
        the scalar loss and its parts (``quality``, ``offset``, ``orientation``).
    """
    logits, c, orient = head(planes)
    has = targets.has
    t = torch.where(has, targets.value, torch.full_like(targets.value, -math.inf))
    t = t - t.amax(dim=1, keepdim=True)
    target_p = torch.softmax(t / temperature, dim=1).to(logits.dtype)
    quality = -(target_p * torch.log_softmax(logits, dim=1)).sum(1).mean()
    w_top = torch.softmax(t / (4.0 * temperature), dim=1)
    w_uni = has.to(torch.float64) / has.sum(1, keepdim=True).clamp_min(1)
    w = (0.5 * w_top + 0.5 * w_uni).to(logits.dtype)
    off = (((c - targets.c) / head.cell_size) ** 2).sum(-1).to(logits.dtype)
    o_t = targets.orientation.to(orient.dtype)
    d_plus = ((orient - o_t) ** 2).sum(-1)
    d_minus = ((orient + o_t) ** 2).sum(-1)
    rot = torch.minimum(d_plus, d_minus)
    offset = (w * off).sum(1).mean()
    orientation = (w * rot).sum(1).mean()
    loss = quality + offset + orientation
    return loss, {"quality": float(quality.detach()), "offset": float(offset.detach()),
                  "orientation": float(orientation.detach())}


def encode_planes(model: Any, points: torch.Tensor) -> torch.Tensor:
    """Stacked feature planes ``(1, 3, C, R, R)`` of one point cloud ``(N, 3)`` by ``model.occupancy`` (no grad)."""
    dtype = next(model.occupancy.parameters()).dtype
    with torch.no_grad():
        return planes_to_tensor(model.occupancy.encode(torch.as_tensor(points, dtype=dtype)[None])).detach()


def train_head(
    head: AmortisedHead,
    planes: torch.Tensor,
    targets: CellTargets,
    *,
    steps: int,
    generator: SeedLike,
    batch_size: int = 16,
    lr: float = 2e-3,
    temperature: float = 2.0,
    progress: Callable[[int, dict[str, float]], None] | None = None,
) -> list[dict[str, float]]:
    """Fit ``head`` in place on ``planes`` ``(N, 3, C, R, R)`` and batched ``targets`` (leading N).

    Adam with a cosine learning-rate decay; each step a minibatch of ``batch_size`` observations
    drawn without replacement by ``generator``. Returns the per-step loss parts (with ``loss``).
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps}, {batch_size}")
    g = torch_generator(generator)
    n = planes.shape[0]
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    history: list[dict[str, float]] = []
    head.train()
    for step in range(steps):
        idx = torch.randperm(n, generator=g)[:min(batch_size, n)]
        batch = CellTargets(targets.has[idx], targets.value[idx], targets.c[idx], targets.orientation[idx])
        loss, parts = head_loss(head, planes[idx], batch, temperature=temperature)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        parts["loss"] = float(loss.detach())
        history.append(parts)
        if progress is not None:
            progress(step + 1, parts)
    head.eval()
    return history
