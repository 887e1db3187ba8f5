"""Ch. 8 planning: the box-conditioned prior, the grasp frame, the batched gd MAP / MLE with replans."""

import math

import numpy as np
import pytest
import torch

from bayesgrasp.distributions import seed_ch8_orientation_modes
from bayesgrasp.geometry.rotations import quat_xyzw_rotate
from bayesgrasp.perception.pointcloud import ObjectBox
from bayesgrasp.planning.scene6 import (GRASP_CENTRE_DEPTH, MIN_BOX_EXTENT, grasp_frame, optimise_scene6, prior_box,
                                        scene_prior)

LOW, HIGH = (0.10, 0.12, 0.05), (0.16, 0.15, 0.13)


def test_prior_support_density_and_modes():
    prior = scene_prior(LOW, HIGH, 8.0)
    mix = prior.parts[1]
    assert mix.locs.shape == (20, 4) and torch.allclose(mix.scale, torch.tensor(8.0))
    # 5 approach directions (down and the four horizontal ones), each in 4 modes.
    approach = quat_xyzw_rotate(seed_ch8_orientation_modes(), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(20, 3))
    dirs = {tuple(np.round(a, 6) + 0.0) for a in approach.numpy()}
    assert dirs == {(0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)}
    h = prior.sample((500,), generator=torch.Generator().manual_seed(0))
    assert bool(((h[:, :3] >= torch.tensor(LOW)) & (h[:, :3] <= torch.tensor(HIGH))).all())
    # Density: uniform in x (1 / volume) times the orientation mixture; -inf outside the box.
    vol = float(np.prod(np.subtract(HIGH, LOW)))
    assert torch.allclose(prior.log_prob(h), -math.log(vol) + mix.log_prob(h[:, 3:]), atol=1e-4)
    out = h[:1].clone()
    out[0, 2] = 0.2
    assert prior.log_prob(out).item() == -math.inf


def test_prior_box_is_the_aabb_widened_to_a_minimum_side():
    box = ObjectBox(np.array([0.1, 0.1, 0.05]), np.array([0.2, 0.1, 0.1]), np.zeros(3), np.ones(3), 0.0)
    lo, hi = prior_box(box)
    assert np.allclose(lo, [0.1, 0.1 - MIN_BOX_EXTENT / 2, 0.05]) and np.allclose(hi, [0.2, 0.1 + MIN_BOX_EXTENT / 2, 0.1])


def test_grasp_frame_puts_the_grasp_centre_ahead_of_the_palm():
    q = np.array([1.0, 0.0, 0.0, 0.0])  # R_x(pi): approach down
    T = grasp_frame(np.array([0.15, 0.15, 0.1, *q]))
    assert np.allclose(T[:3, 2], [0, 0, -1]) and np.allclose(T[:3, 3], [0.15, 0.15, 0.1 + GRASP_CENTRE_DEPTH])
    with pytest.raises(ValueError):
        grasp_frame(np.zeros(6))


def _toy_log_ratio(h: torch.Tensor) -> torch.Tensor:
    """A smooth ratio peaked at x = (0.12, 0.13, 0.09) and a top-down approach."""
    target = torch.tensor([0.12, 0.13, 0.09])
    down = quat_xyzw_rotate(h[..., 3:7] / h[..., 3:7].norm(dim=-1, keepdim=True),
                            torch.tensor([0.0, 0.0, 1.0]).expand(*h.shape[:-1], 3))[..., 2]
    return -200.0 * ((h[..., :3] - target) ** 2).sum(-1) - 2.0 * down


def test_map_and_mle_improve_on_their_starts_stay_in_the_box_and_batching_changes_nothing():
    prior = scene_prior(LOW, HIGH, 8.0)
    both = optimise_scene6(_toy_log_ratio, prior, [True, False], n_prior=300, n_starts=4, steps=60, generators=[5, 6])
    for o, use_prior in zip(both, (True, False)):
        assert o.h.shape == (4, 7) and bool((o.values[:-1] >= o.values[1:]).all())  # ranked: the replans follow
        assert bool((o.values >= o.init_values.max() - 1e-6).any())
        assert bool(((o.h[:, :3] >= torch.tensor(LOW) - 1e-6) & (o.h[:, :3] <= torch.tensor(HIGH) + 1e-6)).all())
        with torch.no_grad():
            f = _toy_log_ratio(o.h) + (prior.log_prob(o.h) if use_prior else 0.0)
        assert torch.allclose(f, o.values, atol=1e-4)
        # The best prior sample of its own objective is never better than the result.
        xq = prior.sample((300,), generator=torch.Generator().manual_seed(5 if use_prior else 6))
        with torch.no_grad():
            best = (_toy_log_ratio(xq) + (prior.log_prob(xq) if use_prior else 0.0)).max()
        assert float(o.values[0]) >= float(best) - 1e-5
    alone = optimise_scene6(_toy_log_ratio, prior, [False], n_prior=300, n_starts=4, steps=60, generators=[6])[0]
    assert torch.allclose(alone.h, both[1].h, atol=1e-6) and torch.allclose(alone.values, both[1].values, atol=1e-6)
    with pytest.raises(ValueError, match="generator"):
        optimise_scene6(_toy_log_ratio, prior, [True, False], generators=[1])
    with pytest.raises(ValueError, match="n_starts"):
        optimise_scene6(_toy_log_ratio, prior, [True], n_prior=3, n_starts=4, generators=[1])
