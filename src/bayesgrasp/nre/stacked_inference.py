"""A stacked 6-DoF grasp ensemble's per-member log r for inference, with a hand-written gradient in theta.

MAP planning calls the ensemble of :class:`~bayesgrasp.nre.grasp_estimators.StackedGraspEstimators`
on ten grasps 26 times per plan and needs d log r / d theta only (weights and the observation's
planes are constants).  Under autograd such a call records ~120 nodes (the rotation, the gripper
box, three plane samples, the feature layout, the K MLPs) and the backward walk costs more than
the arithmetic.  :func:`member_log_r_6dof` runs the batched form's own forward
(``StackedGraspEstimators.features_6dof`` and ``mlp``, with the three plane samples in one
``grid_sample``, bit for bit the same as three) as one autograd node whose backward is written out:

- the K MLPs: transposed batched products and ReLU masks;
- the feature layout: the pose part summed over members, psi and the box cells back into the
  samples' channel layout;
- the planes: one ``grid_sampler_2d_backward``
  (:func:`~bayesgrasp.perception.feature_planes.sample_stacked_backward`);
- the geometry: box points ``x + R(q) o``, the pose feature ``(pos, vec R(q))``,
  ``R(q) = vec(n n^T) A + I`` with ``n = q / |q|``
  (:func:`~bayesgrasp.geometry.rotations.quat_xyzw_to_matrix`), and the grasp point
  ``c(h) = x + d rotate(q, e_z)`` of :func:`~bayesgrasp.distributions.occupancy_prior.grasp_point`
  (the rotation formula ``v + w t + u x t``, ``t = 2 u x v``, differentiated as written, so the
  Euclidean gradient is autograd's off the sphere too).

Tested against autograd in float64 (``tests/nre/test_stacked_inference.py``).
"""

from __future__ import annotations

from typing import Any

import torch

from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix_backward
from bayesgrasp.perception.feature_planes import sample_stacked, sample_stacked_backward

__all__ = ["member_log_r_6dof"]


def _forward(stacked_est: Any, planes_stacked: torch.Tensor, theta: torch.Tensor, keep: bool):
    """Per-member log r (K, B, M) of theta (B, M, T); with ``keep`` also what the backward reads.

    The batched form's own feature and MLP code, with the three plane samples in one call.
    """
    feats, saved = stacked_est.features_6dof(lambda u: sample_stacked(planes_stacked, u), theta)
    acts: list[torch.Tensor] | None = [] if keep else None
    out = stacked_est.mlp(feats, acts)
    if not keep:
        return out, None
    return out, (saved["h"], saved["rot"], saved["u"], acts, saved["n_pose"], saved["cells"])


def _rotate_ez_backward(q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """d/dq of ``(a * rotate(q, e_z)).sum()`` for ``rotate(q, v) = v + w t + u x t``, ``t = 2 u x v``."""
    u, w = q[..., :3], q[..., 3:]
    e_z = torch.zeros_like(u)
    e_z[..., 2] = 1.0
    t = 2.0 * torch.linalg.cross(u, e_z)
    g_w = (a * t).sum(-1, keepdim=True)
    g_t = w * a + torch.linalg.cross(a, u)
    g_u = torch.linalg.cross(t, a) + 2.0 * torch.linalg.cross(e_z, g_t)
    return torch.cat([g_u, g_w], dim=-1)


class _MemberLogR6(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, stacked_est, planes_stacked):  # type: ignore[override]
        out, saved = _forward(stacked_est, planes_stacked, theta, keep=True)
        ctx.stacked_est, ctx.planes_stacked, ctx.extra = stacked_est, planes_stacked, saved
        ctx.theta_dim = theta.shape[-1]
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        se = ctx.stacked_est
        est, k, c = se.first, se.k, se.reduced_dim
        h, rot, u, acts, n_pose, cells = ctx.extra
        lead = h.shape[:-1]
        # The K MLPs, last layer first: d input = d output @ W^T, through the ReLU masks.
        g = grad.reshape(k, -1, 1)
        for i in range(len(se.weights) - 1, -1, -1):
            g = torch.bmm(g, se.weights[i].transpose(1, 2))
            if i > 0:
                g = g * (acts[i - 1] > 0)
        g_feats = g.reshape(k, *lead, -1)  # (K, B, M, F)
        g_pose = g_feats[..., :n_pose].sum(0)  # (B, M, P): shared by the members
        g_psi = g_feats[..., n_pose : n_pose + c].permute(1, 2, 0, 3).reshape(*lead, 1, k * c)
        g_local = g_feats[..., n_pose + c :].reshape(k, *lead, c, cells).permute(1, 2, 4, 0, 3).reshape(*lead, cells, k * c)
        g_sampled = torch.cat([g_psi, g_local], dim=-2)  # (B, M, 1 + cells, K C')
        g_points = sample_stacked_backward(ctx.planes_stacked, u, g_sampled) * (2.0 / (est.high - est.low))
        g_point = g_points[..., 0, :]  # the grasp point c(h)
        g_box = g_points[..., 1:, :]  # (B, M, cells, 3)
        low, high = est.low.to(h.dtype), est.high.to(h.dtype)
        offsets = se.box_offsets.reshape(-1, 3)  # (cells, 3)
        g_x = g_point + g_box.sum(-2) + g_pose[..., :3] * (2.0 / (high - low))
        g_rot = torch.einsum("bmci,cj->bmij", g_box, offsets) + g_pose[..., 3:12].reshape(*lead, 3, 3)
        q = h[..., 3:7]
        g_q = quat_xyzw_to_matrix_backward(q, g_rot) + _rotate_ez_backward(q, est.fingertip_offset * g_point)
        parts = [g_x, g_q]
        if est.labelled:
            parts.append(g_pose[..., 12:])
        elif ctx.theta_dim > est.h_dim:  # columns the members do not read
            parts.append(g_x.new_zeros(*lead, ctx.theta_dim - est.h_dim))
        return torch.cat(parts, dim=-1), None, None


def member_log_r_6dof(stacked_est: Any, planes_stacked: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Per-member log r (K, B, M) of 6-DoF grasps theta (B, M, T), differentiable in theta only.

    Args:
        stacked_est: a 6-DoF :class:`~bayesgrasp.nre.grasp_estimators.StackedGraspEstimators`
            built with ``detach=True``.
        planes_stacked: the observation's reduced member planes stacked for one sample,
            ``stacked_est.stacked_planes(x).stack()`` (3 B, K C', R, R).
        theta: (B, M, T) in the members' dtype, M >= 1 (no checks here).

    Returns:
        Equal bit for bit to ``stacked_est.member_log_r_planes(theta, planes)``.  With autograd on
        and ``theta.requires_grad``, one node with the hand-written backward; otherwise nothing is kept.
    """
    if torch.is_grad_enabled() and theta.requires_grad:
        return _MemberLogR6.apply(theta, stacked_est, planes_stacked)
    return _forward(stacked_est, planes_stacked, theta, keep=False)[0]
