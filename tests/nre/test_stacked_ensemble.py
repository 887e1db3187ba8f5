"""The batched ensemble (StackedGraspEstimators) equals the member-by-member one: log r and its gradients."""

from __future__ import annotations

import pytest
import torch

from bayesgrasp.nre.ensembles import COMBINES, RatioEnsemble, combine_log_ratios
from bayesgrasp.nre.grasp_estimators import GraspRatioEstimator, StackedGraspEstimators, grasp_ratio_ensemble
from bayesgrasp.nre.losses import LabelledNRELoss

SMALL = dict(feature_dim=6, resolution=16, reduced_dim=3, hidden=(24, 16))
TOL = dict(rtol=1e-5, atol=1e-5)


def _planes(n_obs: int, seed: int) -> torch.Tensor:
    """Random stacked planes (n_obs, 3, C, R, R), float64."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n_obs, 3, SMALL["feature_dim"], SMALL["resolution"], SMALL["resolution"], generator=g,
                       dtype=torch.float64)


def _grasps(shape: tuple[int, ...], dof: int, seed: int, labelled: bool) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = 0.02 + 0.26 * torch.rand(*shape, 3, generator=g, dtype=torch.float64)
    r = torch.randn(*shape, 2 if dof == 4 else 4, generator=g, dtype=torch.float64)
    h = torch.cat([x, r / r.norm(dim=-1, keepdim=True)], -1)
    if not labelled:
        return h
    s = (torch.rand(*shape, generator=g) < 0.5).to(torch.float64)
    return LabelledNRELoss.join(h, s)


def _ensemble(dof: int, combine: str, labelled: bool) -> RatioEnsemble:
    ens = grasp_ratio_ensemble(dof, 4, seed=3, combine=combine, labelled=labelled, **SMALL).double()
    # Random-init last layers are small: make the members disagree clearly so the combine rules matter.
    with torch.no_grad():
        for k, m in enumerate(ens.members):
            m.mlp[-1].weight.mul_(5.0 + k)
            m.mlp[-1].bias.fill_(0.3 * k - 0.5)
    return ens


def _value_and_grad(fn, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    leaf = theta.clone().requires_grad_(True)
    out = fn(leaf)
    (g,) = torch.autograd.grad(out.sum(), leaf)
    return out.detach(), g


@pytest.mark.parametrize("dof", [4, 6])
@pytest.mark.parametrize("combine", COMBINES)
@pytest.mark.parametrize("labelled", [False, True])
def test_batched_equals_member_by_member(dof: int, combine: str, labelled: bool) -> None:
    ens = _ensemble(dof, combine, labelled)
    assert ens.stacked() is not None
    x = _planes(2, seed=dof)
    with torch.no_grad():
        x_emb = ens.embed_x(x)  # (2, K E)
    # (2, 7, T) grasps against (2, 1, K E): several observations; and (7, T) against one (K E,).
    for theta, emb in ((_grasps((2, 7), dof, 1, labelled), x_emb[:, None, :]),
                       (_grasps((7,), dof, 2, labelled), x_emb[0])):
        by_member, g_member = _value_and_grad(
            lambda t: ens.member_log_r_embedded(t, emb, batched=False), theta)
        batched, g_batched = _value_and_grad(lambda t: ens.member_log_r_embedded(t, emb), theta)
        assert batched.shape == (4, *theta.shape[:-1])
        torch.testing.assert_close(batched, by_member, **TOL)
        torch.testing.assert_close(g_batched, g_member, **TOL)
        combined, g_combined = _value_and_grad(lambda t: ens.forward_embedded(t, emb), theta)
        expected, g_expected = _value_and_grad(
            lambda t: combine_log_ratios(ens.member_log_r_embedded(t, emb, batched=False), combine), theta)
        torch.testing.assert_close(combined, expected, **TOL)
        torch.testing.assert_close(g_combined, g_expected, **TOL)
        assert float(g_expected.abs().max()) > 1e-3  # the gradients compared are not all zero
    # The inference evaluator (planes prepared once) against one observation.
    evaluate = ens.embedded_evaluator(x_emb[1])
    theta = _grasps((3, 5), dof, 4, labelled)
    value, grad = _value_and_grad(evaluate, theta)
    expected, g_expected = _value_and_grad(
        lambda t: combine_log_ratios(ens.member_log_r_embedded(t, x_emb[1], batched=False), combine), theta)
    assert value.shape == (3, 5)
    torch.testing.assert_close(value, expected, **TOL)
    torch.testing.assert_close(grad, g_expected, **TOL)


@pytest.mark.parametrize("dof", [4, 6])
def test_shipped_float32_members_agree_to_round_off(dof: int) -> None:
    from bayesgrasp.models import load_default_grasp_model

    ens = load_default_grasp_model(dof).ratio
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 3, 32, 40, 40, generator=g)
    with torch.no_grad():
        x_emb = ens.embed_x(x)[0]
    theta = _grasps((64,), dof, 5, labelled=False).float()
    by_member, g_member = _value_and_grad(
        lambda t: combine_log_ratios(ens.member_log_r_embedded(t, x_emb, batched=False), ens.combine), theta)
    batched, g_batched = _value_and_grad(ens.embedded_evaluator(x_emb), theta)
    torch.testing.assert_close(batched, by_member, rtol=1e-5, atol=1e-5)
    scale = float(g_member.abs().max())
    assert float((g_batched - g_member).abs().max()) <= 1e-5 * scale


def test_parameter_gradients_flow_through_the_batched_form() -> None:
    ens = _ensemble(6, "mean_ratio", labelled=True)
    x_emb = ens.embed_x(_planes(1, seed=0))[0].detach()
    theta = _grasps((9,), 6, 7, labelled=True)
    grads = []
    for batched in (True, False):
        ens.zero_grad()
        combine_log_ratios(ens.member_log_r_embedded(theta, x_emb, batched=batched), ens.combine).sum().backward()
        grads.append([p.grad.clone() for p in ens.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, **TOL)


def test_batched_form_follows_parameter_changes() -> None:
    ens = _ensemble(4, "mean_log", labelled=False)
    x_emb = ens.embed_x(_planes(1, seed=1))[0].detach()
    theta = _grasps((6,), 4, 8, labelled=False)
    evaluate = ens.embedded_evaluator(x_emb)
    with torch.no_grad():
        before = evaluate(theta)
        first = ens.stacked()
        ens.members[2].mlp[0].weight.add_(0.5)  # an optimiser step: in place
        after = evaluate(theta)
        expected = ens.forward_embedded(theta, x_emb)
        reference = combine_log_ratios(ens.member_log_r_embedded(theta, x_emb, batched=False), "mean_log")
    assert ens.stacked() is not first
    assert float((after - before).abs().max()) > 1e-3
    torch.testing.assert_close(after, reference, **TOL)
    torch.testing.assert_close(expected, reference, **TOL)


def test_members_that_cannot_be_stacked_are_evaluated_one_by_one() -> None:
    members = [GraspRatioEstimator(6, seed=0, **SMALL), GraspRatioEstimator(6, seed=1, **{**SMALL, "hidden": (8,)})]
    ens = RatioEnsemble([m.double() for m in members])
    assert ens.stacked() is None and not StackedGraspEstimators.compatible(list(ens.members))
    x_emb = ens.embed_x(_planes(1, seed=2))[0].detach()
    theta = _grasps((5,), 6, 9, labelled=True)
    expected = combine_log_ratios(torch.stack([m.forward_embedded(theta, e) for m, e in
                                               zip(ens.members, x_emb.split(ens._embed_sizes))]), ens.combine)
    torch.testing.assert_close(ens.forward_embedded(theta, x_emb), expected)
    torch.testing.assert_close(ens.embedded_evaluator(x_emb)(theta), expected)
    with pytest.raises(ValueError, match="one configuration"):
        StackedGraspEstimators(list(ens.members))


@pytest.mark.parametrize("dof", [4, 6])
def test_no_grasps_give_an_empty_result_like_the_member_by_member_path(dof: int) -> None:
    # A mixture proposal may hand a component zero draws; their density is then evaluated on (0, T).
    ens = _ensemble(dof, "mean_ratio", False)
    x_emb = ens.embed_x(_planes(1, seed=0))[0].detach()
    empty = _grasps((0,), dof, 0, False)
    batched = ens.member_log_r_embedded(empty, x_emb)
    assert batched.shape == (4, 0)
    assert ens.member_log_r_embedded(empty, x_emb, batched=False).shape == (4, 0)
    assert ens.forward_embedded(empty, x_emb).shape == (0,)
