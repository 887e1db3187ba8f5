"""The 6-DoF ensemble's inference path (hand-written gradient) against autograd on the batched form."""

from __future__ import annotations

import pytest
import torch

from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.nre.stacked_inference import member_log_r_6dof

SMALL = dict(feature_dim=6, resolution=16, reduced_dim=3, hidden=(24, 16))


def _setup(labelled: bool, dtype: torch.dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ens = grasp_ratio_ensemble(6, 3, seed=5, labelled=labelled, **SMALL).to(dtype)
    with torch.no_grad():  # make the last layers large enough that every path matters
        for k, m in enumerate(ens.members):
            m.mlp[-1].weight.mul_(4.0 + k)
    x = torch.randn(1, 3, SMALL["feature_dim"], 16, 16, generator=g, dtype=dtype)
    with torch.no_grad():
        emb = ens.embed_x(x)
    stacked = ens.stacked(detach=True)
    planes = stacked.stacked_planes(emb).map(lambda p: p.contiguous())
    pos = torch.rand(1, 12, 3, generator=g, dtype=dtype) * 0.34 - 0.02  # some outside the planes: border reads
    q = torch.randn(1, 12, 4, generator=g, dtype=dtype)
    h = torch.cat([pos, q / q.norm(dim=-1, keepdim=True)], dim=-1)
    theta = LabelledNRELoss.join(h, 1.0) if labelled else h
    return stacked, planes, theta, g


@pytest.mark.parametrize("labelled", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_are_those_of_the_batched_form_bit_for_bit(labelled: bool, dtype: torch.dtype) -> None:
    stacked, planes, theta, _ = _setup(labelled, dtype)
    ref = stacked.member_log_r_planes(theta, planes)
    got = member_log_r_6dof(stacked, planes.stack(), theta)
    assert got.shape == ref.shape == (3, 1, 12)
    assert torch.equal(got, ref.detach())
    leaf = theta.clone().requires_grad_(True)
    assert torch.equal(member_log_r_6dof(stacked, planes.stack(), leaf).detach(), ref.detach())


@pytest.mark.parametrize("labelled", [True, False])
def test_gradient_equals_autograd_in_float64(labelled: bool) -> None:
    stacked, planes, theta, g = _setup(labelled, torch.float64, seed=1)
    theta = theta.clone()
    theta[..., 3:7] *= 1.0 + 0.5 * torch.rand(1, 12, 1, generator=g, dtype=torch.float64)  # off the sphere too
    weights = torch.randn(3, 1, 12, generator=g, dtype=torch.float64)
    a = theta.clone().requires_grad_(True)
    (ga,) = torch.autograd.grad((stacked.member_log_r_planes(a, planes) * weights).sum(), a)
    b = theta.clone().requires_grad_(True)
    (gb,) = torch.autograd.grad((member_log_r_6dof(stacked, planes.stack(), b) * weights).sum(), b)
    assert ga.abs().max() > 1.0  # a gradient that is not trivially zero
    torch.testing.assert_close(gb, ga, rtol=1e-10, atol=1e-10)


def test_a_wrong_backward_would_be_caught() -> None:
    """The comparison above can fail: the gradient of another weighting differs by far more than its tolerance."""
    stacked, planes, theta, g = _setup(True, torch.float64, seed=2)
    w1 = torch.randn(3, 1, 12, generator=g, dtype=torch.float64)
    a = theta.clone().requires_grad_(True)
    (ga,) = torch.autograd.grad((stacked.member_log_r_planes(a, planes) * w1).sum(), a)
    b = theta.clone().requires_grad_(True)
    (gb,) = torch.autograd.grad((member_log_r_6dof(stacked, planes.stack(), b) * w1.flip(0)).sum(), b)
    assert (ga - gb).abs().max() > 1e-3


def test_the_ensemble_evaluator_uses_it_and_keeps_its_values() -> None:
    theta = _setup(True, torch.float64, seed=3)[2]
    ens = grasp_ratio_ensemble(6, 3, seed=5, labelled=True, **SMALL).double()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 3, SMALL["feature_dim"], 16, 16, generator=g, dtype=torch.float64)
    with torch.no_grad():
        emb = ens.embed_x(x)
    evaluate = ens.embedded_evaluator(emb)
    leaf = theta[0].clone().requires_grad_(True)
    val = evaluate(leaf)
    assert any("MemberLogR6" in type(fn).__name__ for fn in _walk(val.grad_fn))  # the hand-written node
    ref = ens.forward_embedded(theta[0], emb[0])
    torch.testing.assert_close(val.detach(), ref.detach(), rtol=1e-12, atol=1e-12)
    (g1,) = torch.autograd.grad(val.sum(), leaf)
    leaf2 = theta[0].clone().requires_grad_(True)
    (g2,) = torch.autograd.grad(ens.forward_embedded(leaf2, emb[0].detach()).sum(), leaf2)
    torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-9)


def _walk(fn) -> list:
    """Every node of an autograd graph from ``fn``."""
    seen, out, stack = set(), [], [fn]
    while stack:
        f = stack.pop()
        if f is None or id(f) in seen:
            continue
        seen.add(id(f))
        out.append(f)
        stack += [n for n, _ in f.next_functions]
    return out
