"""Amortised MAP: the head's contracts, its distillation targets and loss, the teacher check, plan(amortised=)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp import models
from bayesgrasp.distributions.occupancy_prior import grasp_point
from bayesgrasp.models import checkpoint
from bayesgrasp.planning import plan
from bayesgrasp.planning.amortised import (
    AmortisedHead,
    AmortisedModelMismatchError,
    cell_grid,
    cell_index,
    model_fingerprint,
    orientation_repr,
)
from bayesgrasp.planning.amortised_training import (
    TeacherScene,
    cell_targets,
    encode_planes,
    head_loss,
    stack_targets,
    teacher_scene,
    train_head,
)
from bayesgrasp.planning.planner import plan_amortised
from bayesgrasp.planning.posterior import GraspPosterior


def _cloud(seed: int = 0, n: int = 2048) -> np.ndarray:
    """A 4 x 6 x 5 cm box on the table (z = 0.05) as an (n, 3) surface cloud (workspace frame)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.13, 0.12, 0.05]), np.array([0.17, 0.18, 0.10])
    pts = rng.uniform(lo, hi, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    side = rng.integers(0, 2, size=n)
    pts[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    pts[:, 2] = np.maximum(pts[:, 2], 0.0505)
    return pts.astype(np.float32)


@pytest.fixture(scope="module", params=[4, 6])
def model(request):
    return models.load_default_grasp_model(request.param)


@pytest.fixture(scope="module")
def head(model):
    return AmortisedHead(model.dof, prior_low=model.prior_low, prior_high=model.prior_high, grid=(6, 6, 5),
                         fingertip_offset=model.fingertip_offset, hidden=16,
                         teacher_fingerprint=model_fingerprint(model), teacher_name=f"grasp{model.dof}_default").eval()


def test_cell_grid_and_index_agree():
    lo, hi, shape = (0.02, 0.02, 0.055), (0.28, 0.28, 0.30), (13, 13, 10)
    centres, size = cell_grid(lo, hi, shape)
    assert centres.shape == (13 * 13 * 10, 3) and torch.allclose(size * torch.tensor(shape, dtype=torch.float64),
                                                                 torch.tensor(hi, dtype=torch.float64) - torch.tensor(lo, dtype=torch.float64))
    assert torch.equal(cell_index(centres, lo, hi, shape), torch.arange(centres.shape[0]))
    # Outside the box: clamped into the border cells.
    assert int(cell_index(torch.tensor([[-1.0, -1.0, -1.0]], dtype=torch.float64), lo, hi, shape)) == 0


def test_forward_shapes_unit_orientations_and_centres_in_the_box(model, head):
    planes = encode_planes(model, _cloud())
    with torch.no_grad():
        logits, c, o = head(planes)
    G = head.n_cells
    assert logits.shape == (1, G) and c.shape == (1, G, 3) and o.shape == (1, G, head.orientation_dim)
    lo, hi = torch.tensor(model.prior_low, dtype=c.dtype), torch.tensor(model.prior_high, dtype=c.dtype)
    assert bool(((c >= lo - 1e-9) & (c <= hi + 1e-9)).all())
    if model.dof == 4:
        assert torch.allclose(o.norm(dim=-1), torch.ones(1, G), atol=1e-5)
    else:  # two orthonormal columns
        a, b = o[..., :3], o[..., 3:]
        assert torch.allclose(a.norm(dim=-1), torch.ones(1, G), atol=1e-5)
        assert torch.allclose(b.norm(dim=-1), torch.ones(1, G), atol=1e-5)
        assert float((a * b).sum(-1).abs().max()) < 1e-5


def test_proposals_are_valid_grasps_whose_fingertip_centre_is_the_cell_output(model, head):
    planes = encode_planes(model, _cloud())
    n = 7
    h, logits = head.propose(planes, n)
    assert h.shape == (2 * n, 7 if model.dof == 6 else 5) and h.dtype == torch.float64
    assert logits.shape == (2 * n,) and bool((logits[:-2:2] >= logits[2::2]).all())  # best cells first
    rot = h[:, 3:]
    assert torch.allclose(rot.norm(dim=-1), torch.ones(2 * n, dtype=torch.float64), atol=1e-9)  # unit quaternions / S^1
    c = grasp_point(h, model.fingertip_offset)
    lo, hi = torch.tensor(model.prior_low, dtype=c.dtype), torch.tensor(model.prior_high, dtype=c.dtype)
    assert bool(((c >= lo - 1e-9) & (c <= hi + 1e-9)).all())
    # Each cell's grasp and its turn by pi about the approach axis share the fingertip centre.
    assert torch.allclose(c[0::2], c[1::2], atol=1e-9)
    assert torch.allclose(orientation_repr(h[0::2]), -orientation_repr(h[1::2]), atol=1e-6)
    with pytest.raises(ValueError):
        head.propose(planes, 0)


def test_model_check_refuses_another_model(model, head):
    head.check_model(model)
    other = models.load_default_grasp_model(model.dof)
    head.check_model(other)  # the same file again: same fingerprint
    changed = models.load_default_grasp_model(model.dof)
    with torch.no_grad():
        next(changed.ratio.parameters()).add_(1e-3)
    with pytest.raises(AmortisedModelMismatchError, match="distilled from"):
        head.check_model(changed)
    with pytest.raises(AmortisedModelMismatchError, match="distilled from"):
        plan(_cloud(), changed, generator=0, amortised=head)
    with pytest.raises(AmortisedModelMismatchError, match="DoF"):
        head.check_model(models.load_default_grasp_model(10 - model.dof))
    # Changing the checked model in place is noticed (the cached check is keyed on tensor versions).
    head.check_model(other)
    with torch.no_grad():
        next(other.ratio.parameters()).add_(1e-3)
    with pytest.raises(AmortisedModelMismatchError):
        head.check_model(other)


def test_plan_amortised_ranks_scored_proposals_and_refinement_only_improves(model, head):
    cloud = _cloud()
    p0 = plan(cloud, model, generator=3, amortised=head, steps=0, k=6, n_cells=8)
    assert p0.prior_values.shape == (16 + 256,)  # the head's proposals, then the 256 prior draws
    assert p0.best.log_posterior == pytest.approx(float(p0.prior_values.max()), abs=1e-6)
    # Without the prior draws as starts only the head's proposals compete, and they cannot beat
    # the union; the success-rate estimate comes from the same draws either way.
    h0 = plan(cloud, model, generator=3, amortised=head, steps=0, k=6, n_cells=8, prior_starts=False)
    assert h0.prior_values.shape == (16,)
    assert h0.best.log_posterior == pytest.approx(float(h0.prior_values.max()), abs=1e-6)
    assert torch.equal(h0.prior_values, p0.prior_values[:16]) and repr(h0.success_rate) == repr(p0.success_rate)
    assert p0.best.log_posterior >= h0.best.log_posterior - 1e-9
    assert {"posterior", "head", "init", "optimise", "total"} <= set(p0.timing)
    assert [g.score for g in p0.grasps] == sorted((g.score for g in p0.grasps), reverse=True)
    p3 = plan(cloud, model, generator=3, amortised=head, steps=3, k=6, n_cells=8)
    assert p3.best.log_posterior >= p0.best.log_posterior - 1e-6
    for g in p3.grasps:
        assert math.isfinite(g.log_posterior) and 0.0 <= g.success_probability <= 1.0
    with pytest.raises(ValueError, match="k"):
        plan(cloud, model, generator=3, amortised=head, k=17, n_cells=8)


def test_plan_amortised_needs_a_posterior_with_planes(model, head):
    post = GraspPosterior.from_model(model, _cloud(), rng=0)
    post.planes = None
    with pytest.raises(TypeError, match="planes"):
        plan_amortised(post, head, generator=0)


def test_cell_targets_keep_the_best_candidate_of_each_cell(head):
    h = torch.tensor([[0.10, 0.10, 0.20] + ([1.0, 0.0] if head.dof == 4 else [0.0, 0.0, 0.0, 1.0])] * 3,
                     dtype=torch.float64)
    h[1, 0] += 0.001
    h[2, :3] = torch.tensor([0.25, 0.25, 0.25])
    values = torch.tensor([-3.0, -1.0, -2.0], dtype=torch.float64)
    t = cell_targets(head, TeacherScene(h, values, torch.zeros(3, dtype=torch.bool), 0.0))
    c = grasp_point(h, head.fingertip_offset)
    cells = cell_index(c, head.prior_low, head.prior_high, head.grid)
    assert int(cells[0]) == int(cells[1]) != int(cells[2])
    assert int(t.has.sum()) == 2
    assert float(t.value[cells[0]]) == -1.0 and torch.allclose(t.c[cells[0]], c[1])
    assert float(t.value[cells[2]]) == -2.0
    assert math.isinf(float(t.value[~t.has][0]))


def test_training_fits_a_teacher_and_the_checkpoint_round_trips(model, tmp_path):
    cloud = _cloud()
    post = GraspPosterior.from_model(model, cloud, rng=0)
    scene = teacher_scene(post, generator=1, n_prior=256, plan_options={"n_prior": 100, "k": 4, "steps": 3})
    assert scene.h.shape[0] == scene.values.shape[0] == 260 - int((~torch.isfinite(scene.values)).sum())
    assert int(scene.is_map.sum()) == 4
    head = AmortisedHead(model.dof, init_seed=1, prior_low=model.prior_low, prior_high=model.prior_high, grid=(6, 6, 5),
                         fingertip_offset=model.fingertip_offset, hidden=16,
                         teacher_fingerprint=model_fingerprint(model), teacher_name="test")
    planes = encode_planes(model, cloud)
    targets = stack_targets([cell_targets(head, scene)])
    with torch.no_grad():
        before, _ = head_loss(head, planes, targets)
    history = train_head(head, planes, targets, steps=60, generator=0, batch_size=1, lr=5e-3)
    with torch.no_grad():
        after, _ = head_loss(head, planes, targets)
    assert float(after) < 0.7 * float(before), (float(before), float(after))
    assert len(history) == 60 and not head.training
    # The best cell of the trained head is among the teacher's best cells.
    logits, _, _ = head(planes)
    order = torch.argsort(targets.value[0], descending=True)
    assert int(torch.argmax(logits[0])) in order[:5].tolist()
    checkpoint.save(head, tmp_path / "head")
    loaded = models.load_amortised_head(tmp_path / "head")
    assert loaded.get_config() == head.get_config()
    h1, _ = head.propose(planes, 4)
    h2, _ = loaded.propose(planes, 4)
    assert torch.allclose(h1, h2)
    loaded.check_model(model)


def test_loading_refuses_a_missing_or_foreign_checkpoint(tmp_path, model):
    with pytest.raises(FileNotFoundError):
        models.load_amortised_head(tmp_path / "nothing")
    checkpoint.save(model.occupancy, tmp_path / "occ")
    with pytest.raises(TypeError, match="AmortisedHead"):
        models.load_amortised_head(tmp_path / "occ")


@pytest.fixture(scope="module")
def held_out_observation():
    """A benchmark observation of a packed scene of held-out objects (never used to distil a head)."""
    pytest.importorskip("pybullet")
    from bayesgrasp.benchmark.rounds import RoundConfig, observe
    from bayesgrasp.sim import World, generate_scene, get_object_set

    with World() as world:
        generate_scene("packed", 5_200_000, get_object_set("random_urdfs_test"), mode="eval", n_objects=5, world=world)
        return observe(world, RoundConfig(noise="dex"), 0).depth_views_only()


@pytest.mark.parametrize("dof, teacher, name, other", [(6, "grasp6_r7p", "amortised6_r7p", "grasp6_r7"),
                                                       (4, "grasp4_r9", "amortised4_r9", "grasp4_r0")])
def test_shipped_head_matches_its_teacher_on_a_held_out_observation(held_out_observation, dof, teacher, name, other):
    model = models.load_grasp_model(dof, teacher)
    head = models.load_amortised_head(name)
    assert models.SHIPPED_AMORTISED_HEADS[name] == (teacher or f"grasp{dof}_default")
    assert models.find_amortised_head(model_fingerprint(model)) == models.MODELS_DIR / name
    # The default grasp model of the DoF is the head's teacher: plan(..., amortised=) works with it.
    head.check_model(models.load_default_grasp_model(dof))
    full = plan(held_out_observation, model, generator=5)
    # The same generator seed gives the same point cloud, hence the same posterior.
    fast0 = plan(held_out_observation, model, generator=5, amortised=head, steps=0)
    fast = plan(held_out_observation, model, generator=5, amortised=head)
    # Held-out scenes of the distillation (docs/BENCHMARKS.md 12.7): median gap 0.19 nats without
    # refinement, 0.04 with the default 5 steps; every one within 1 nat.
    assert fast0.best.log_posterior >= full.best.log_posterior - 1.5
    assert fast.best.log_posterior >= full.best.log_posterior - 1.0
    assert fast.best.log_posterior >= fast0.best.log_posterior - 1e-6
    # It refuses a model it was not distilled from.
    with pytest.raises(AmortisedModelMismatchError, match=head.teacher_name):
        plan(held_out_observation, models.load_grasp_model(10 - dof), generator=5, amortised=head)
    if other is not None:
        with pytest.raises(AmortisedModelMismatchError, match=head.teacher_name):
            plan(held_out_observation, models.load_grasp_model(dof, other), generator=5, amortised=head)


@pytest.mark.parametrize("teacher, name", [("grasp6_r7c", "amortised6_r7c"), ("grasp6_r7", "amortised6_r7")])
def test_the_head_of_a_named_model_is_found_for_it_and_refuses_the_default(held_out_observation, teacher, name):
    # amortised6_r7c belongs to grasp6_r7c (shipped by name, not the default; docs/BENCHMARKS.md 11.19),
    # amortised6_r7 to grasp6_r7 (the default of 11.18-11.19).
    model = models.load_grasp_model(6, teacher)
    head = models.load_amortised_head(name)
    assert models.SHIPPED_AMORTISED_HEADS[name] == teacher
    assert models.find_amortised_head(model_fingerprint(model)) == models.MODELS_DIR / name
    full = plan(held_out_observation, model, generator=5)
    fast = plan(held_out_observation, model, generator=5, amortised=head)
    # Distillation's held-out scenes: median gap 0.02 nats for the top cell, every plan within 1 nat here.
    assert fast.best.log_posterior >= full.best.log_posterior - 1.0
    with pytest.raises(AmortisedModelMismatchError, match=head.teacher_name):
        plan(held_out_observation, models.load_default_grasp_model(6), generator=5, amortised=head)
