"""Segmentation: body-id masks and plane fit + Euclidean clustering on exact scenes."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.perception.depth import Box, Plane, depth_to_points, look_at, raycast_depth
from bayesgrasp.perception.pointcloud import object_box
from bayesgrasp.perception.segmentation import euclidean_clusters, points_by_body, segment_objects

K = np.array([[270.0, 0.0, 159.5], [0.0, 270.0, 119.5], [0.0, 0.0, 1.0]])
BOX_A = Box(center=(0.10, 0.12, 0.08), extent=(0.05, 0.04, 0.06), yaw=0.2)
BOX_B = Box(center=(0.20, 0.17, 0.07), extent=(0.06, 0.03, 0.04), yaw=1.0)  # 4 cm gap to A
SHAPES = [Plane((0, 0, 1), 0.05), BOX_A, BOX_B]
T_TOP = look_at((0.15, 0.02, 0.60), (0.15, 0.15, 0.05))
T_SIDE = look_at((0.45, 0.30, 0.45), (0.15, 0.15, 0.05))


@pytest.fixture(scope="module")
def view() -> tuple[np.ndarray, np.ndarray]:
    return raycast_depth(SHAPES, K, T_TOP, 320, 240)


def test_points_by_body_splits_the_mask(view: tuple[np.ndarray, np.ndarray]) -> None:
    depth, ids = view
    per_body = points_by_body(depth, ids, K, T_TOP, exclude=(0,))
    assert sorted(per_body) == [1, 2]
    for body, box in ((1, BOX_A), (2, BOX_B)):
        pts = per_body[body]
        assert pts.shape[0] == int((ids == body).sum())
        assert box.surface_distance(pts).max() < 1e-3
    with_table = points_by_body(depth, ids, K, T_TOP)
    assert np.abs(with_table[0][:, 2] - 0.05).max() < 1e-3
    assert points_by_body(depth, ids, K, T_TOP, min_points=10**6) == {}


def test_points_by_body_checks_its_inputs(view: tuple[np.ndarray, np.ndarray]) -> None:
    depth, ids = view
    with pytest.raises(TypeError, match="body_ids"):
        points_by_body(depth, ids.astype(np.float32), K, T_TOP)
    with pytest.raises(ValueError, match="body_ids"):
        points_by_body(depth, ids[:10], K, T_TOP)
    with pytest.raises(ValueError, match="millimetres"):
        points_by_body(depth * 1000, ids, K, T_TOP)


def test_euclidean_clusters_labels_by_size_and_drops_noise() -> None:
    rng = np.random.default_rng(0)
    big = rng.normal(0, 0.005, size=(300, 3)) + [0.1, 0.1, 0.1]
    small = rng.normal(0, 0.005, size=(120, 3)) + [0.2, 0.1, 0.1]
    lonely = np.array([[0.15, 0.25, 0.2], [0.02, 0.25, 0.2]])
    pts = np.vstack([small, lonely, big])
    labels = euclidean_clusters(pts, 0.01, min_size=5)
    assert np.all(labels[:120] == 1) and np.all(labels[122:] == 0)
    assert np.all(labels[120:122] == -1)
    assert np.all(euclidean_clusters(pts, 0.01, min_size=5, max_size=200)[122:] == -1)
    # A radius spanning the gap merges the two blobs.
    assert np.all(euclidean_clusters(pts, 0.2, min_size=5)[np.r_[0:120, 122:422]] == 0)
    assert euclidean_clusters(np.zeros((0, 3)), 0.01).shape == (0,)
    with pytest.raises(ValueError, match="radius"):
        euclidean_clusters(pts, -1.0)


@pytest.mark.parametrize("route", ["known_table", "ransac"])
def test_segmentation_separates_two_boxes(route: str) -> None:
    clouds = []
    for T in (T_TOP, T_SIDE):
        depth, _ = raycast_depth(SHAPES, K, T, 320, 240)
        clouds.append(depth_to_points(depth, K, T))
    pts = np.concatenate(clouds)
    if route == "known_table":
        seg = segment_objects(pts, table_height=0.05)
    else:
        # The default crop starts above the table: RANSAC must still find the table, not a top face.
        seg = segment_objects(pts, rng=0)
        assert seg.plane is not None and seg.plane.offset == pytest.approx(-0.05, abs=1e-3)
    assert len(seg.objects) == 2
    assert seg.labels.shape == (seg.points.shape[0],)
    by_box = {}
    for obj in seg.objects:
        d_a, d_b = BOX_A.surface_distance(obj), BOX_B.surface_distance(obj)
        which = "A" if np.median(d_a) < np.median(d_b) else "B"
        assert (d_a if which == "A" else d_b).max() < 1e-3  # no point of the other box or the table
        by_box[which] = obj
    assert sorted(by_box) == ["A", "B"]
    for name, box in (("A", BOX_A), ("B", BOX_B)):
        ob = object_box(by_box[name])
        assert np.linalg.norm(ob.center - np.array(box.center)) < 5e-3


def test_segmentation_without_rng_or_table_is_refused() -> None:
    with pytest.raises(TypeError, match="rng"):
        segment_objects(np.random.default_rng(0).uniform(0.05, 0.25, size=(100, 3)))
