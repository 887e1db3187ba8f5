"""Issue 16's faster table pipeline gives bit for bit the old results (``_table_reference.py``).

Every :class:`TableEstimate` field and every returned array (values with ``np.array_equal``, and
dtype) of ``estimate_table``, ``table_points``, ``remove_table_plane``, ``crop_box``,
``fit_plane_ransac``, ``depth_to_point_map`` / ``validate_depth``, ``voxel_downsample``,
``detect_in_views`` and ``Observation.table_views`` / ``point_cloud``, on analytic 640 x 480
benchmark-camera views: packed boxes and spheres, with and without dex noise, empty tables, lone low
and flat objects, fallbacks (scale out of bounds, no table in view, all-missing), a tilted table
normal (the general candidate path), the fast fit (stride 2), a crop box given as a Python tuple and
VGN's circle of views. (``benchmarks/bench_table_speed.py`` runs the same comparison,
and ``plan()``'s, on the benchmark's pickled observations.)
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch

from bayesgrasp.perception import depth as depth_mod
from bayesgrasp.perception import pointcloud as pc
from bayesgrasp.perception import table as tbl
from bayesgrasp.perception.depth import Box, Plane, Sphere, look_at, raycast_depth
from bayesgrasp.planning import observation as obs_mod
from bayesgrasp.planning.observation import Observation
from bayesgrasp.sim.camera import CameraIntrinsics, side_view
from bayesgrasp.sim.noise import dex

def _load_reference():
    """``_table_reference.py`` beside this file (the tests run with ``--import-mode=importlib``)."""
    spec = importlib.util.spec_from_file_location("_table_reference", Path(__file__).with_name("_table_reference.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


old = _load_reference()
CAM = CameraIntrinsics.benchmark()
K = CAM.K
T_SIDE = side_view()
W, H = CAM.width, CAM.height


def _render(shapes: list, T: np.ndarray = T_SIDE) -> np.ndarray:
    return raycast_depth(shapes, K, T, W, H)[0].astype(np.float32)


def _packed(seed: int) -> list:
    rng = np.random.default_rng(seed)
    shapes: list = [Plane()]
    for _ in range(5):
        xy = rng.uniform(0.07, 0.23, 2)
        if rng.random() < 0.7:
            ext = rng.uniform(0.02, 0.08, 3)
            shapes.append(Box((xy[0], xy[1], 0.05 + ext[2] / 2), tuple(ext), float(rng.uniform(0, np.pi))))
        else:
            r = float(rng.uniform(0.015, 0.04))
            shapes.append(Sphere((xy[0], xy[1], 0.05 + r), r))
    return shapes


def _views() -> dict[str, np.ndarray]:
    """Depth images (640 x 480, side view) of the cases named."""
    empty = _render([Plane()])
    low = _render([Plane(), Box((0.15, 0.15, 0.06), (0.04, 0.04, 0.02), 0.3)])
    flat = _render([Plane(), Box((0.12, 0.17, 0.054), (0.06, 0.03, 0.008), 1.1)])
    out = {"empty": empty, "empty_dex": dex(empty, 7), "low": low, "low_dex": dex(low, 8),
           "flat_dex": dex(flat, 9), "scale_out_of_bounds": empty * np.float32(1.2)}
    for i in range(3):
        packed = _render(_packed(i))
        out[f"packed{i}"] = packed
        out[f"packed{i}_dex"] = dex(packed, 100 + i)
    holes = dex(_render(_packed(5)), 3)
    holes[np.random.default_rng(0).random(holes.shape) < 0.1] = 0.0  # 10 % missing pixels
    out["holes_dex"] = holes
    return out


VIEWS = _views()


def assert_same_estimate(a: tbl.TableEstimate, b: tbl.TableEstimate) -> None:
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert type(x) is type(y) and x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert type(x) is type(y), (f.name, x, y)
            assert x == y or (x != x and y != y), (f.name, x, y)  # nan == nan here


def assert_same_array(a: np.ndarray, b: np.ndarray) -> None:
    assert type(a) is type(b) and a.dtype == b.dtype and a.shape == b.shape
    assert np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("name", sorted(VIEWS))
def test_table_points_and_estimate_are_unchanged(name):
    d = VIEWS[name]
    for rng in (None, 3):
        p_old, t_old = old.table_points(d, K, T_SIDE, rng=rng)
        p_new, t_new = tbl.table_points(d, K, T_SIDE, rng=rng)
        assert_same_estimate(t_old, t_new)
        assert_same_array(p_old, p_new)
    for options in ({"fit_stride": 2, "max_fit_points": 5_000}, {"table_normal": (0.02, -0.01, 1.0)},
                    {"table_normal": (0.0, 0.0, 2.0)}, {"max_fit_points": 200_000}, {"min_inliers": 10**6}):
        assert_same_estimate(old.estimate_table(d, K, T_SIDE, **options), tbl.estimate_table(d, K, T_SIDE, **options))
    p_old, t_old = old.table_points(d, K, T_SIDE, low=(0.05, 0.0, 0.06), high=[0.25, 0.3, 0.2], eps=0.0)
    p_new, t_new = tbl.table_points(d, K, T_SIDE, low=(0.05, 0.0, 0.06), high=[0.25, 0.3, 0.2], eps=0.0)
    assert_same_array(p_old, p_new)
    p_old, _ = old.table_points(d, K, T_SIDE, estimate=False)
    p_new, _ = tbl.table_points(d, K, T_SIDE, estimate=False)
    assert_same_array(p_old, p_new)


def test_point_map_and_the_point_functions_are_unchanged():
    d = VIEWS["holes_dex"]
    for depth in (d, torch.from_numpy(d), np.where(d > 0, d * 1000, 0).astype(np.uint16)):
        units = "mm" if isinstance(depth, np.ndarray) and depth.dtype == np.uint16 else "m"
        a = old.depth_to_point_map(depth, K, T_SIDE, units=units)
        b = depth_mod.depth_to_point_map(depth, K, T_SIDE, units=units)
        if isinstance(a, torch.Tensor):
            assert isinstance(b, torch.Tensor) and a.dtype == b.dtype
            a, b = a.numpy(), b.numpy()
        assert_same_array(a, b)
        assert_same_array(np.asarray(old.validate_depth(depth, units=units)),
                          np.asarray(depth_mod.validate_depth(depth, units=units)))
    p = depth_mod.depth_to_points(d, K, T_SIDE)
    for low, high in ((pc.CROP_LOW, pc.CROP_HIGH), ((-np.inf, 0.1, 0.0), (0.2, np.inf, 0.1))):
        for q in (p, p.astype(np.float64)):
            a, ma = old.crop_box(q, low, high)
            b, mb = pc.crop_box(q, low, high)
            assert_same_array(a, b)
            assert_same_array(ma, mb)
    table = tbl.estimate_table(d, K, T_SIDE)
    for q in (p, torch.from_numpy(p)):
        a, ma = old.remove_table_plane(q, table)
        b, mb = tbl.remove_table_plane(q, table)
        assert_same_array(a, b)
        assert_same_array(ma, mb)
    q = pc.crop_box(p)[0]
    for n_it, seed in ((200, 0), (7, 1), (33, 2)):
        a = old.fit_plane_ransac(q, rng=seed, n_iterations=n_it)
        b = pc.fit_plane_ransac(q, rng=seed, n_iterations=n_it)
        assert_same_array(a.normal, b.normal)
        assert type(a.offset) is type(b.offset) and a.offset == b.offset
        assert_same_array(a.inliers, b.inliers)


def test_voxel_downsample_is_unchanged():
    rng = np.random.default_rng(5)
    for trial in range(40):
        n = int(rng.integers(1, 30_000))
        p = rng.random((n, 3)) * rng.choice([0.01, 0.3, 2.0]) - rng.random() * 0.5
        p = p.astype(np.float32 if trial % 2 else np.float64)
        size, origin = float(rng.choice([0.003, 0.01, 0.0005])), tuple(rng.normal(size=3) * 0.1)
        assert_same_array(old.voxel_downsample(p, size, origin=origin), pc.voxel_downsample(p, size, origin=origin))
    far = np.array([[0.0, 0.0, 0.0], [1e15, -1e15, 1e15], [0.0, 0.0, 0.0]])  # too many voxels for one int64 index
    assert_same_array(old.voxel_downsample(far, 1e-3), pc.voxel_downsample(far, 1e-3))
    empty = np.zeros((0, 3), np.float32)
    assert_same_array(old.voxel_downsample(empty, 0.003), pc.voxel_downsample(empty, 0.003))


def test_validation_errors_are_unchanged():
    with pytest.raises(ValueError, match="millimetres"):
        depth_mod.validate_depth(VIEWS["empty"] * 1000)
    with pytest.raises(ValueError, match="negative"):
        depth_mod.validate_depth(np.full((4, 4), -np.inf, np.float32))
    # Exactly half of the valid values above 20 m: the median decides (21 > 20: millimetres).
    with pytest.raises(ValueError, match="millimetres"):
        depth_mod.validate_depth(np.array([[1.0, 41.0]], np.float32))
    depth_mod.validate_depth(np.array([[1.0, 39.0]], np.float32))  # median 20.0: accepted
    with pytest.raises(ValueError, match="crop box"):
        tbl.table_points(VIEWS["empty"], K, T_SIDE, low=(0.3, 0, 0), high=(0.2, 1, 1))
    with pytest.raises(ValueError, match="eps"):
        tbl.table_points(VIEWS["empty"], K, T_SIDE, eps=-1.0)


def _same_observation_outputs(depths: np.ndarray, Ks: np.ndarray, Ts: np.ndarray,
                              monkeypatch: pytest.MonkeyPatch) -> None:
    for options in ({}, {"voxel_size": 0.005}, {"voxel_size": None, "require_object": False}, {"n_points": 100}):
        outputs = []
        for impl, cloud_of in ((old.table_points, old.point_cloud), (tbl.table_points, Observation.point_cloud)):
            monkeypatch.setattr(obs_mod, "table_points", impl)
            o = Observation(depths, Ks, Ts)
            parts, tables = o.table_views()
            try:
                cloud = cloud_of(o, **{"n_points": 2048, **options}, rng=1)
            except obs_mod.EmptyObservationError as e:
                cloud = e.reason
            outputs.append((parts, tables, cloud, o.metadata["table"]))
        (pa, ta, ca, ma), (pb, tb, cb, mb) = outputs
        assert len(pa) == len(pb) and ma == mb
        for a, b in zip(pa, pb):
            assert_same_array(a, b)
        for a, b in zip(ta, tb):
            assert_same_estimate(a, b)
        if isinstance(ca, str):
            assert ca == cb
        else:
            assert_same_array(ca, cb)
        assert old.detect_in_views(pa, ta) == tbl.detect_in_views(pb, tb)


@pytest.mark.parametrize("name", ["packed0_dex", "low_dex", "empty_dex", "flat_dex"])
def test_observation_table_views_and_point_cloud_are_unchanged(name, monkeypatch):
    _same_observation_outputs(VIEWS[name][None], K, T_SIDE, monkeypatch)


def test_vgn_circle_of_views_is_unchanged(vgn_views, monkeypatch):
    Ts = vgn_views(3)
    shapes = _packed(11)
    depths = np.stack([dex(raycast_depth(shapes, K, T, W, H)[0].astype(np.float32), 20 + i) for i, T in enumerate(Ts)])
    depths[1] = np.nan  # an all-missing view is skipped
    _same_observation_outputs(depths, K, Ts, monkeypatch)
    # A camera that sees only the top of a big box (no table): the fallback.
    T_down = look_at((0.15, 0.15, 0.5), (0.15, 0.15, 0.0), up=(0.0, 1.0, 0.0))
    big = _render([Plane(), Box((0.15, 0.15, 0.15), (0.6, 0.6, 0.2))], T_down)
    assert_same_estimate(old.estimate_table(big, K, T_down), tbl.estimate_table(big, K, T_down))
    below = look_at((0.15, -0.3, 0.02), (0.15, 0.15, 0.02), up=(0.0, 0.0, 1.0))
    d = _render([Plane(), Box((0.15, 0.15, 0.06), (0.04, 0.04, 0.02))], below)
    assert_same_estimate(old.estimate_table(d, K, below), tbl.estimate_table(d, K, below))
    assert math.isfinite(tbl.estimate_table(VIEWS["empty"], K, T_SIDE).residual)
