"""Contracts of the convolutional occupancy network (bayesgrasp.perception.occupancy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.perception import occupancy
from bayesgrasp.perception.feature_planes import TABLE_Z, FeaturePlanes
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork, OccupancyEncoder
from bayesgrasp.perception.occupancy_fit import occupancy_iou, occupancy_loss, train_occupancy
from bayesgrasp.perception.occupancy_synthetic import make_synthetic_occupancy_data

SMALL = dict(feature_dim=8, resolution=16, hidden=16, n_blocks=2, unet_channels=(8, 16), decoder_hidden=16, decoder_blocks=2)


def cluster(n: int, centre_cells: tuple[int, int, int], spread: int, resolution: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    """(1, n, 3) points in cells centre +- spread, each at an in-cell offset in [0.1, 0.9].

    Keeping points off the cell faces makes an integer-cell shift move every
    point to the same offset in the shifted cell, whatever the rounding.
    """
    g = torch.Generator().manual_seed(seed)
    cells = torch.tensor(centre_cells, dtype=dtype) + torch.randint(-spread, spread + 1, (n, 3), generator=g).to(dtype)
    frac = 0.1 + 0.8 * torch.rand(n, 3, generator=g, dtype=dtype)
    return ((cells + frac) * (0.3 / resolution)).unsqueeze(0)


def shift(points: torch.Tensor, cells: tuple[int, int, int], resolution: int) -> torch.Tensor:
    return points + torch.tensor(cells, dtype=points.dtype) * (0.3 / resolution)


def test_occupancy_is_a_probability_and_log_is_stable() -> None:
    net = ConvOccupancyNetwork(**SMALL, init_seed=0)
    data = make_synthetic_occupancy_data(2, rng=0, n_points=128, n_queries=256)
    planes = net.encode(data.points)
    p = net.occupancy(planes, data.queries)
    assert p.shape == (2, 256)
    assert bool(((p >= 0) & (p <= 1)).all())
    torch.testing.assert_close(net.log_occupancy(planes, data.queries), torch.log(p), atol=1e-5, rtol=1e-5)
    # Saturated logits: sigmoid rounds to 0/1, logsigmoid stays finite and exact.
    with torch.no_grad():
        net.decoder.fc_out.weight.mul_(1e6)
        net.decoder.fc_out.bias.fill_(-1e4)
    logits = net.logits(planes, data.queries)
    log_p = net.log_occupancy(planes, data.queries)
    assert bool(torch.isfinite(log_p).all())
    neg = logits < -100
    assert bool(neg.any())
    torch.testing.assert_close(log_p[neg], logits[neg], rtol=1e-6, atol=0)


def test_batched_equals_per_item_and_shared_queries() -> None:
    net = ConvOccupancyNetwork(**SMALL, init_seed=1).double()
    data = make_synthetic_occupancy_data(3, rng=1, n_points=100, n_queries=64, dtype=torch.float64)
    planes = net.encode(data.points)
    batched = net.logits(planes, data.queries)
    for i in range(3):
        single = net.encode(data.points[i : i + 1])
        torch.testing.assert_close(single.xy, planes.xy[i : i + 1])
        torch.testing.assert_close(single.yz, planes.yz[i : i + 1])
        torch.testing.assert_close(net.logits(single, data.queries[i : i + 1]), batched[i : i + 1])
    shared = data.queries[0]
    torch.testing.assert_close(net.logits(planes, shared), net.logits(planes, shared.expand(3, -1, -1)))


def test_construction_is_seeded_and_leaves_global_rng_alone() -> None:
    state = torch.random.get_rng_state()
    a = ConvOccupancyNetwork(**SMALL, init_seed=0)
    b = ConvOccupancyNetwork(**SMALL, init_seed=0)
    c = ConvOccupancyNetwork(**SMALL, init_seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)
    for (_, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters()):
        assert torch.equal(pa, pb)
    assert not torch.equal(a.encoder.pointnet.fc_pos.weight, c.encoder.pointnet.fc_pos.weight)


def test_scatter_planes_shift_exactly_with_the_cloud() -> None:
    r = 16
    enc = OccupancyEncoder(**{k: v for k, v in SMALL.items() if not k.startswith("decoder")}).double()
    points = cluster(200, (6, 7, 5), 2, r, seed=3)
    base = enc.scatter_planes(points)
    moved = enc.scatter_planes(shift(points, (3, 0, 0), r))
    # A shift along x moves xy and xz along their columns and leaves yz unchanged.
    torch.testing.assert_close(moved.xy, torch.roll(base.xy, 3, dims=-1))
    torch.testing.assert_close(moved.xz, torch.roll(base.xz, 3, dims=-1))
    torch.testing.assert_close(moved.yz, base.yz)
    moved = enc.scatter_planes(shift(points, (0, -2, 4), r))
    torch.testing.assert_close(moved.xy, torch.roll(base.xy, -2, dims=-2))
    torch.testing.assert_close(moved.xz, torch.roll(base.xz, 4, dims=-2))
    torch.testing.assert_close(moved.yz, torch.roll(torch.roll(base.yz, 4, dims=-2), -2, dims=-1))
    assert float(base.xy.detach().abs().sum()) > 0


def test_global_point_input_is_not_shift_equivariant() -> None:
    # Negative control: absolute coordinates as PointNet input break the property above.
    r = 16
    enc = OccupancyEncoder(**{k: v for k, v in SMALL.items() if not k.startswith("decoder")}, point_input="global").double()
    points = cluster(200, (6, 7, 5), 2, r, seed=3)
    moved = enc.scatter_planes(shift(points, (3, 0, 0), r))
    assert float((moved.xy - torch.roll(enc.scatter_planes(points).xy, 3, dims=-1)).detach().abs().max()) > 1e-3


def test_feature_planes_and_occupancy_translate_away_from_borders() -> None:
    # Default architecture (U-Net depth 2) at a resolution that leaves an
    # interior untouched by the zero padding: equivariance holds exactly
    # there for shifts by multiples of 2**depth = 4 cells.
    r = 96
    net = ConvOccupancyNetwork(resolution=r, init_seed=2).double()
    depth = net.encoder.unet.depth
    rad = net.encoder.unet.receptive_radius
    t = 2**depth
    points = cluster(300, (44, 46, 45), 4, r, seed=4)
    moved_points = shift(points, (t, t, 0), r)
    base = net.encode(points)
    moved = net.encode(moved_points)
    lo, hi = rad + 1, r - rad - 1 - t  # cells o with o and o + t safe from the padding
    assert hi - lo >= 20
    inner = slice(lo, hi)
    shifted = slice(lo + t, hi + t)
    torch.testing.assert_close(moved.xy[..., shifted, shifted], base.xy[..., inner, inner])
    torch.testing.assert_close(moved.xz[..., :, shifted][..., inner, :], base.xz[..., inner, inner])
    torch.testing.assert_close(moved.yz[..., :, shifted][..., inner, :], base.yz[..., inner, inner])
    # psi and occupancy at translated queries whose bilinear footprint is interior.
    g = torch.Generator().manual_seed(5)
    cell = 0.3 / r
    x = (lo + 1 + (hi - lo - 2) * torch.rand(500, 3, generator=g, dtype=torch.float64)) * cell
    x_moved = x + torch.tensor([t, t, 0], dtype=torch.float64) * cell
    torch.testing.assert_close(moved.sample(x_moved), base.sample(x))
    torch.testing.assert_close(net.logits(moved, x_moved), net.logits(base, x))
    # The property is not vacuous: the features do vary over the interior.
    assert float(base.sample(x).detach().std(dim=1).mean()) > 1e-4


def test_log_occupancy_gradient_matches_finite_differences() -> None:
    net = ConvOccupancyNetwork(**SMALL, init_seed=3).double()
    data = make_synthetic_occupancy_data(1, rng=3, n_points=128, n_queries=8, dtype=torch.float64)
    planes = net.encode(data.points)
    x = data.queries.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(net.log_occupancy(planes, x).sum(), x)
    assert bool(torch.isfinite(grad).all())
    eps = 1e-7
    for axis in range(3):
        step = torch.zeros_like(x)
        step[..., axis] = eps
        with torch.no_grad():
            fd = (net.log_occupancy(planes, x + step) - net.log_occupancy(planes, x - step)) / (2 * eps)
        torch.testing.assert_close(grad[..., axis], fd, atol=1e-5, rtol=1e-4)


def test_encode_once_then_ten_thousand_queries() -> None:
    net = ConvOccupancyNetwork(init_seed=4)
    data = make_synthetic_occupancy_data(1, rng=4, n_points=2048, n_queries=16)
    with torch.no_grad():
        planes = net.encode(data.points)
        x = torch.rand(10_000, 3, generator=torch.Generator().manual_seed(0)) * 0.3
        p = net.occupancy(planes, x)
        chunks = torch.cat([net.occupancy(planes, c) for c in x.split(1000)], dim=1)
    assert p.shape == (1, 10_000)
    assert bool(torch.isfinite(p).all())
    torch.testing.assert_close(p, chunks)


def test_tsdf_input_respects_the_volume_layout() -> None:
    t = 8
    net = ConvOccupancyNetwork(**SMALL, tsdf_resolution=t, init_seed=5).double()
    points = make_synthetic_occupancy_data(1, rng=5, n_points=64, n_queries=4, dtype=torch.float64).points
    axis = torch.linspace(-1, 1, t, dtype=torch.float64)
    zero = net.encoder.scatter_planes(points, torch.zeros(1, 1, t, t, t, dtype=torch.float64))
    # A TSDF that varies along z only, indexed [b, 0, ix, iy, iz]: its column
    # along z is the same over the whole xy plane, so the xy contribution is
    # spatially constant, while the xz and yz ones vary along z (rows).
    tsdf_z = axis.view(1, 1, 1, 1, t).expand(1, 1, t, t, t).contiguous()
    extra = {k: (getattr(net.encoder.scatter_planes(points, tsdf_z), k) - getattr(zero, k)).detach() for k in ("xy", "xz", "yz")}
    xy = extra["xy"]
    torch.testing.assert_close(xy, xy[..., :1, :1].expand_as(xy))
    assert float(extra["xz"].std(dim=-2).mean()) > 1e-3
    assert float(extra["xz"].std(dim=-1).max()) < 1e-12  # constant along x (columns)
    tsdf_x = axis.view(1, 1, t, 1, 1).expand(1, 1, t, t, t).contiguous()
    yz = net.encoder.scatter_planes(points, tsdf_x).yz - zero.yz
    torch.testing.assert_close(yz, yz[..., :1, :1].expand_as(yz))
    with pytest.raises(ValueError, match="tsdf"):
        net.encode(points)
    with pytest.raises(ValueError, match="tsdf"):
        net.encode(points, torch.zeros(1, 1, t + 1, t, t, dtype=torch.float64))
    with pytest.raises(ValueError, match="tsdf"):
        ConvOccupancyNetwork(**SMALL).double().encode(points, tsdf_z)


def test_bad_input_is_refused_with_the_argument_name() -> None:
    net = ConvOccupancyNetwork(**SMALL)
    good = torch.rand(2, 32, 3) * 0.3
    with pytest.raises(ValueError, match="points"):
        net.encode(torch.rand(2, 32, 2))
    with pytest.raises(ValueError, match="points"):
        net.encode(torch.full((1, 4, 3), float("nan")))
    with pytest.raises(TypeError, match="points"):
        net.encode(torch.zeros(1, 4, 3, dtype=torch.long))
    planes = net.encode(good)
    with pytest.raises(ValueError, match="x"):
        net.occupancy(planes, torch.rand(3, 5, 3))
    with pytest.raises(TypeError, match="x"):
        net.occupancy(planes, torch.rand(5, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="resolution"):
        ConvOccupancyNetwork(resolution=30)
    with pytest.raises(ValueError, match="point_input"):
        ConvOccupancyNetwork(point_input="absolute")
    with pytest.raises(ValueError, match="bounds"):
        ConvOccupancyNetwork(low=(0, 0, 0), high=(0.3, 0.0, 0.3))
    with pytest.raises(ValueError, match="labels"):
        occupancy_loss(net, good, good, torch.full((2, 32), 0.5))
    with pytest.raises(ValueError, match="shape"):
        FeaturePlanes(planes.xy, planes.xz[:, :2], planes.yz, planes.low, planes.high)


def test_loss_is_the_binary_cross_entropy() -> None:
    net = ConvOccupancyNetwork(**SMALL).double()
    data = make_synthetic_occupancy_data(2, rng=6, n_points=64, n_queries=32, dtype=torch.float64)
    loss = occupancy_loss(net, data.points, data.queries, data.labels)
    p = net.occupancy(net.encode(data.points), data.queries)
    manual = -(data.labels * torch.log(p) + (1 - data.labels) * torch.log1p(-p)).mean()
    torch.testing.assert_close(loss, manual)


def test_iou_known_answers() -> None:
    prob = torch.tensor([[0.9, 0.9, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1]])
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(occupancy_iou(prob, labels), torch.tensor([1 / 3, 1.0]))


def test_synthetic_scenes_are_consistent() -> None:
    data = make_synthetic_occupancy_data(6, rng=7, n_points=256, n_queries=512, dtype=torch.float64)
    eye = np.array([0.15, -0.37, 0.40])
    for i, objects in enumerate(data.scenes):
        pts = data.points[i].numpy()
        assert (pts[:, 2] > TABLE_Z).all()
        # Every point lies on the surface of one object, on a side facing the eye.
        on_surface = np.zeros(len(pts), dtype=bool)
        for obj in objects:
            d = pts - obj["centre"]
            if obj["kind"] == "sphere":
                dist = np.abs(np.linalg.norm(d, axis=1) - obj["radius"])
                facing = np.einsum("ij,ij->i", d, eye - pts) > 0
            else:
                c, s = np.cos(obj["yaw"]), np.sin(obj["yaw"])
                rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
                local = d @ rot
                gap = np.abs(local) - obj["half_extents"]
                dist = np.abs(gap.max(axis=1))
                face = np.argmax(gap, axis=1)
                normal = np.zeros_like(local)
                normal[np.arange(len(pts)), face] = np.sign(local[np.arange(len(pts)), face])
                facing = np.einsum("ij,ij->i", normal @ rot.T, eye - pts) > 0
            on_surface |= (dist < 1e-9) & facing
        assert on_surface.all()
        lab = data.labels[i].numpy() > 0.5
        assert 0 < lab.mean() < 1
        # Labels are the analytic inside test: points deep below the table are empty.
        assert not lab[data.queries[i, :, 2].numpy() < TABLE_Z - 1e-9].any()
    again = make_synthetic_occupancy_data(6, rng=7, n_points=256, n_queries=512, dtype=torch.float64)
    assert torch.equal(again.points, data.points) and torch.equal(again.labels, data.labels)


def test_checkpoint_round_trip(tmp_path) -> None:
    checkpoint = pytest.importorskip("bayesgrasp.models.checkpoint")
    net = ConvOccupancyNetwork(**SMALL, tsdf_resolution=4, init_seed=8)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.01)
    checkpoint.save(net, tmp_path / "occ")
    loaded = checkpoint.load(tmp_path / "occ")
    assert isinstance(loaded, ConvOccupancyNetwork)
    points = torch.rand(1, 32, 3) * 0.3
    tsdf = torch.rand(1, 1, 4, 4, 4)
    x = torch.rand(1, 16, 3) * 0.3
    torch.testing.assert_close(loaded(points, x, tsdf), net(points, x, tsdf))


def _train_and_score(config: dict, n_train: int, steps: int, batch_size: int, lr: float) -> tuple[float, float, list[float]]:
    net = ConvOccupancyNetwork(**config, init_seed=0)
    train = make_synthetic_occupancy_data(n_train, rng=1, n_points=512, n_queries=1024)
    test = make_synthetic_occupancy_data(16, rng=2, n_points=512, n_queries=2048)
    history = train_occupancy(net, train, steps=steps, generator=0, batch_size=batch_size, lr=lr)
    with torch.no_grad():
        p = net.occupancy(net.encode(test.points), test.queries)
    iou = float(occupancy_iou(p, test.labels).mean())
    trivial = float(occupancy_iou(torch.ones_like(p), test.labels).mean())  # "all occupied"
    return iou, trivial, history


def test_training_raises_held_out_iou_well_above_trivial() -> None:
    config = dict(feature_dim=16, resolution=32, hidden=32, n_blocks=2, unet_channels=(16, 32), decoder_hidden=32, decoder_blocks=2)
    iou, trivial, history = _train_and_score(config, n_train=48, steps=150, batch_size=4, lr=3e-3)
    assert sum(history[-10:]) / 10 < 0.5 * history[0]
    assert iou > 0.6 and iou > 2.5 * trivial, (iou, trivial)


@pytest.mark.slow
def test_training_default_network_reaches_high_iou() -> None:
    iou, trivial, _ = _train_and_score({}, n_train=128, steps=400, batch_size=4, lr=2e-3)
    assert iou > 0.75 and iou > 3 * trivial, (iou, trivial)


def test_train_occupancy_is_reproducible_and_validates() -> None:
    data = make_synthetic_occupancy_data(4, rng=9, n_points=64, n_queries=64)
    runs = []
    for _ in range(2):
        net = ConvOccupancyNetwork(**SMALL, init_seed=0)
        runs.append(train_occupancy(net, data, steps=3, generator=11, batch_size=2))
        assert not net.training
    assert runs[0] == runs[1]
    with pytest.raises(TypeError, match="seed"):
        train_occupancy(ConvOccupancyNetwork(**SMALL), data, steps=1, generator=None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="steps"):
        train_occupancy(ConvOccupancyNetwork(**SMALL), data, steps=0, generator=0)


def test_train_occupancy_accepts_tsdf_items() -> None:
    data = make_synthetic_occupancy_data(3, rng=10, n_points=64, n_queries=64)
    tsdf = torch.rand(3, 1, 4, 4, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    items = [(*data[i], tsdf[i]) for i in range(3)]
    net = ConvOccupancyNetwork(**SMALL, tsdf_resolution=4, init_seed=0)
    before = net.encoder.tsdf_proj["xy"].weight.detach().clone()
    history = train_occupancy(net, items, steps=3, generator=0, batch_size=2)  # type: ignore[arg-type]
    assert len(history) == 3 and all(np.isfinite(history))
    assert not torch.equal(before, net.encoder.tsdf_proj["xy"].weight)  # the TSDF path is trained


def test_moved_names_keep_their_old_import_path():
    """The split kept ``bayesgrasp.perception.occupancy.<name>`` working: the same objects, one definition."""
    assert occupancy.train_occupancy is train_occupancy
    assert occupancy.occupancy_loss is occupancy_loss
    assert occupancy.make_synthetic_occupancy_data is make_synthetic_occupancy_data
    assert occupancy.FeaturePlanes is FeaturePlanes
    with pytest.raises(AttributeError):
        occupancy.no_such_name  # noqa: B018


def test_inference_cell_max_is_bit_identical_to_the_training_scatter() -> None:
    # The encoder's local max-pooling takes a faster kernel without autograd; a maximum has no
    # rounding, so the pooled features must be the very same bits (empty cells stay 0).
    from bayesgrasp.perception.occupancy import _scatter

    g = torch.Generator().manual_seed(5)
    for batch, cells in ((1, 1600), (3, 64)):
        features = torch.randn(batch, 500, 8, generator=g)
        index = torch.randint(0, cells, (batch, 500), generator=g)
        with torch.no_grad():
            fast = _scatter(features, index, cells, "amax")
        slow = _scatter(features.clone().requires_grad_(True), index, cells, "amax")
        assert fast.shape == (batch, 8, cells) and torch.equal(fast, slow.detach())
        hit = torch.zeros(batch, cells, dtype=torch.bool).scatter_(1, index, True)
        assert bool((fast.transpose(1, 2)[~hit] == 0).all())


def test_inference_evaluator_equals_log_occupancy_and_its_autograd_gradient() -> None:
    """Values bit for bit, gradient in x to float64 round-off, and a wrong upstream would show."""
    net = ConvOccupancyNetwork(**SMALL, init_seed=4).double()
    data = make_synthetic_occupancy_data(1, rng=4, n_points=128, n_queries=40, dtype=torch.float64)
    with torch.no_grad():
        planes = net.encode(data.points)
    evaluate = net.log_occupancy_evaluator(planes)
    x = torch.cat([data.queries, data.queries[:, :3] + 0.4], dim=1)  # three outside the bounds: border reads
    ref = net.log_occupancy(planes, x)
    assert torch.equal(evaluate(x), ref)
    a = x.clone().requires_grad_(True)
    weights = torch.linspace(-1.0, 2.0, x.shape[1], dtype=torch.float64)[None]
    (ga,) = torch.autograd.grad((net.log_occupancy(planes, a) * weights).sum(), a)
    b = x.clone().requires_grad_(True)
    out = evaluate(b)
    assert torch.equal(out.detach(), ref)
    (gb,) = torch.autograd.grad((out * weights).sum(), b)
    assert ga.abs().max() > 1e-2
    torch.testing.assert_close(gb, ga, rtol=1e-10, atol=1e-12)
    c = x.clone().requires_grad_(True)
    (gc,) = torch.autograd.grad((evaluate(c) * weights.flip(-1)).sum(), c)
    assert (gc - ga).abs().max() > 1e-3


def test_inference_evaluator_float32_and_fallback_with_position() -> None:
    net = ConvOccupancyNetwork(**SMALL, init_seed=5)
    data = make_synthetic_occupancy_data(1, rng=5, n_points=128, n_queries=16)
    with torch.no_grad():
        planes = net.encode(data.points)
    assert torch.equal(net.log_occupancy_evaluator(planes)(data.queries), net.log_occupancy(planes, data.queries).detach())
    with_pos = ConvOccupancyNetwork(**SMALL, use_position=True, init_seed=5)
    with torch.no_grad():
        planes = with_pos.encode(data.points)
    x = data.queries.clone().requires_grad_(True)
    out = with_pos.log_occupancy_evaluator(planes)(x)
    torch.testing.assert_close(out, with_pos.log_occupancy(planes, data.queries))
    assert torch.autograd.grad(out.sum(), x)[0].abs().max() > 0
    with pytest.raises(TypeError, match="FeaturePlanes"):
        net.log_occupancy_evaluator("planes")
