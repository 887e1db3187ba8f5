"""Ch. 8 planning: the box-conditioned prior, the grasp frame, the batched gd MAP / MLE with replans."""

import json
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


# ------------------------------------------------------------------ success probability (issue 15)
def _tiny_scene6_model(base_rates=(0.1, 0.3, 0.6), seed: int = 0):
    from bayesgrasp.nre.scene6 import TSDFRatio, tsdf_ensemble
    from bayesgrasp.planning.scene6 import Scene6Model

    members = [TSDFRatio(channels=(1, 1, 1, 1), embed_dim=3, hidden=(8,), base_rate=b, seed=seed + k)
               for k, b in enumerate(base_rates)]
    return Scene6Model(tsdf_ensemble(members)).eval()


def _tiny_inputs(model, n_obs: int = 2, n_h: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([torch.rand(n_obs, 40 ** 3, generator=g),
                   torch.tensor([[0.15, 0.15, 0.05, 0.3]]).expand(n_obs, 4)], dim=-1)
    h = scene_prior(LOW, HIGH, 8.0).sample((n_h,), generator=g)
    with torch.no_grad():
        emb = model.ensemble.embed_x(x)
    return h, emb


def test_success_probability_is_the_members_mean_of_the_hand_computed_form_and_in_the_unit_interval():
    model = _tiny_scene6_model()
    h, emb = _tiny_inputs(model)
    with torch.no_grad():
        sp = model.success_probability(h[:, None, :], emb)  # (5, 1, 7) x (2, K (E + 4)) -> (5, 2)
        assert sp.raw.shape == sp.calibrated.shape == sp.spread.shape == (5, 2)
        assert sp.members.shape == sp.members_raw.shape == (3, 5, 2)
        parts = emb.split([m.x_embedded_features for m in model.ensemble.members], dim=-1)
        hand = []
        for m, e in zip(model.ensemble.members, parts):
            logit = m.logit_embedded(h[:, None, :], e).double()
            pi = float(m.base_rate)
            hand.append(1.0 / (1.0 + torch.exp(-(logit + math.log(pi / (1.0 - pi))))))
        hand = torch.stack(hand)
    assert torch.allclose(sp.members_raw.double(), hand, atol=1e-6)
    assert torch.allclose(sp.raw.double(), hand.mean(0), atol=1e-6)
    assert torch.allclose(sp.spread.double(), hand.std(0, unbiased=False), atol=1e-6)
    assert bool(((sp.raw >= 0) & (sp.raw <= 1)).all()) and bool(((sp.members >= 0) & (sp.members <= 1)).all())
    # No calibrator: the raw numbers are what is reported.
    assert model.calibrator is None and torch.equal(sp.calibrated, sp.raw) and torch.equal(sp.members, sp.members_raw)


def test_with_one_base_rate_the_probability_is_the_base_rate_times_the_ensembles_ratio():
    model = _tiny_scene6_model(base_rates=(0.2, 0.2))
    h, emb = _tiny_inputs(model, n_obs=1)
    with torch.no_grad():
        p = model.success_probability(h, emb[0]).raw
        r = model.ensemble.embedded_evaluator(emb[0])(h).exp()
    assert torch.allclose(p, 0.2 * r, atol=1e-6)


def test_success_probability_is_increasing_in_each_members_logit():
    model = _tiny_scene6_model()
    h, emb = _tiny_inputs(model, n_obs=1)
    with torch.no_grad():
        before = model.success_probability(h, emb[0])
        for k in range(3):
            last = [m for m in model.ensemble.members[k].head if isinstance(m, torch.nn.Linear)][-1]
            last.bias += 0.5  # every logit of member k up by 0.5
            after = model.success_probability(h, emb[0])
            assert bool((after.members_raw[k] > before.members_raw[k]).all())
            assert bool((after.raw > before.raw).all())
            before = after
    assert bool((model.member_logits(h, emb[0]).shape == torch.Size([3, 5])))


def test_the_calibrator_round_trips_through_a_checkpoint_and_changes_the_checksum(tmp_path):
    from bayesgrasp.inference.calibration import IsotonicCalibrator
    from bayesgrasp.models import checkpoint
    from bayesgrasp.planning.scene6 import Scene6Model

    model = _tiny_scene6_model()
    h, emb = _tiny_inputs(model, n_obs=1, n_h=40)
    _, plain_js = checkpoint.save(model, tmp_path / "plain")
    plain = json.loads(plain_js.read_text())
    # Without a calibrator the config is the one checkpoints had before calibrators existed.
    assert set(plain["config"]) == {"ensemble", "kappa", "grasp_centre_depth", "n_prior", "n_starts", "steps",
                                    "step_sizes", "normalize"}
    with torch.no_grad():
        raw = model.success_probability(h, emb[0]).raw
    y = (torch.arange(40) % 3 == 0).numpy()
    cal = IsotonicCalibrator().fit(raw.double().numpy(), y)
    model.calibrator = cal
    _, js = checkpoint.save(model, tmp_path / "cal")
    meta = json.loads(js.read_text())
    assert meta["config"]["calibrator"] == cal.to_dict() and meta["checksum"] != plain["checksum"]
    assert meta["sha256"] == plain["sha256"]  # the same weights
    loaded = checkpoint.load(tmp_path / "cal").eval()
    assert isinstance(loaded, Scene6Model) and loaded.calibrator.to_dict() == cal.to_dict()
    with torch.no_grad():
        sp = loaded.success_probability(h, emb[0])
    assert torch.allclose(sp.raw, raw, atol=1e-7)
    assert torch.allclose(sp.calibrated.double(), torch.as_tensor(cal(raw.double().numpy())), atol=1e-6)
    assert torch.allclose(sp.members.double(), torch.as_tensor(cal(sp.members_raw.double().numpy())), atol=1e-6)
    assert bool(((sp.calibrated >= 0) & (sp.calibrated <= 1)).all())
    assert checkpoint.load(tmp_path / "plain").calibrator is None
    # An edited calibrator is refused by the checksum.
    meta["config"]["calibrator"]["y"] = [0.5 for _ in meta["config"]["calibrator"]["y"]]
    js.write_text(json.dumps(meta))
    from bayesgrasp.models.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="config.calibrator"):
        checkpoint.load(tmp_path / "cal")
