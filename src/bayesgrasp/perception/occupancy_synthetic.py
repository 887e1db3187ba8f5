"""Analytic synthetic occupancy scenes: training data with exact labels, for tests and for
pre-training before simulated data exists.

Random boxes (yawed) and spheres resting on the table of the benchmark workspace
(:mod:`bayesgrasp.perception.feature_planes`), seen from one side view, with analytic inside
tests as labels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bayesgrasp._checks import check_positive
from bayesgrasp.perception.feature_planes import TABLE_Z, WORKSPACE_HIGH, WORKSPACE_LOW
from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = ["SyntheticOccupancyData", "make_synthetic_occupancy_data"]


@dataclass(eq=False)
class SyntheticOccupancyData(torch.utils.data.Dataset):
    """Stacked synthetic scenes; item i is ``(points[i], queries[i], labels[i])``.

    Attributes:
        points: (S, N, 3) visible-surface point clouds.
        queries: (S, M, 3) query points.
        labels: (S, M) analytic occupancy in {0, 1}.
        scenes: per scene, a list of object dicts (``kind`` "box" or
            "sphere", ``centre``, ``half_extents`` / ``radius``, ``yaw``).
    """

    points: torch.Tensor
    queries: torch.Tensor
    labels: torch.Tensor
    scenes: list[list[dict[str, Any]]]

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.points[i], self.queries[i], self.labels[i]


def _random_objects(rng: np.random.Generator, max_objects: int) -> list[dict[str, Any]]:
    objects = []
    for _ in range(int(rng.integers(1, max_objects + 1))):
        xy = rng.uniform(0.08, 0.22, size=2)
        if rng.random() < 0.5:
            half = rng.uniform(0.015, 0.045, size=3)
            centre = np.array([xy[0], xy[1], TABLE_Z + half[2]])
            objects.append({"kind": "box", "centre": centre, "half_extents": half, "yaw": float(rng.uniform(0, 2 * np.pi))})
        else:
            radius = float(rng.uniform(0.02, 0.04))
            centre = np.array([xy[0], xy[1], TABLE_Z + radius])
            objects.append({"kind": "sphere", "centre": centre, "radius": radius, "yaw": 0.0})
    return objects


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _inside(obj: dict[str, Any], p: np.ndarray) -> np.ndarray:
    """Boolean (K,) analytic inside test for points p (K, 3)."""
    d = p - obj["centre"]
    if obj["kind"] == "sphere":
        return np.einsum("ij,ij->i", d, d) <= obj["radius"] ** 2
    local = d @ _yaw_matrix(obj["yaw"])  # world -> object frame (R^T d)
    return np.all(np.abs(local) <= obj["half_extents"], axis=1)


def _surface_samples(obj: dict[str, Any], k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k area-uniform surface points (k, 3) and outward normals (k, 3)."""
    if obj["kind"] == "sphere":
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return obj["centre"] + obj["radius"] * n, n
    h = obj["half_extents"]
    # Face pairs normal to axis a have area 4 h_b h_c each.
    areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    axis = rng.choice(3, size=k, p=areas / areas.sum())
    sign = rng.choice([-1.0, 1.0], size=k)
    local = rng.uniform(-1.0, 1.0, size=(k, 3)) * h
    local[np.arange(k), axis] = sign * h[axis]
    normal = np.zeros((k, 3))
    normal[np.arange(k), axis] = sign
    rot = _yaw_matrix(obj["yaw"])
    return obj["centre"] + local @ rot.T, normal @ rot.T


def make_synthetic_occupancy_data(
    n_scenes: int,
    *,
    rng: NumpySeedLike,
    n_points: int = 512,
    n_queries: int = 1024,
    max_objects: int = 3,
    near_surface_fraction: float = 0.5,
    near_surface_sigma: float = 0.01,
    eye: Sequence[float] = (0.15, -0.37, 0.40),
    dtype: torch.dtype = torch.float32,
) -> SyntheticOccupancyData:
    """Random boxes (yawed) and spheres resting on the table, with exact occupancy.

    Point clouds hold ``n_points`` points drawn (with replacement) from the
    object surfaces that face the camera at ``eye`` (default: the benchmark's
    single side view), above the table and outside every other object.
    Occlusion of one object by another is ignored.  Queries are uniform in
    the workspace (a fraction 1 - ``near_surface_fraction``) or surface
    points (any side) plus N(0, ``near_surface_sigma``^2) noise; labels come
    from the analytic inside tests.

    Args:
        n_scenes: S.
        rng: numpy Generator or int seed.

    Returns:
        SyntheticOccupancyData with points (S, n_points, 3), queries
        (S, n_queries, 3), labels (S, n_queries).
    """
    for name, value in (("n_scenes", n_scenes), ("n_points", n_points), ("n_queries", n_queries), ("max_objects", max_objects)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if not 0.0 <= near_surface_fraction <= 1.0:
        raise ValueError(f"near_surface_fraction must be in [0, 1], got {near_surface_fraction!r}")
    check_positive(near_surface_sigma, "near_surface_sigma")
    gen = numpy_rng(rng)
    eye_np = np.asarray(eye, dtype=float)
    low = np.asarray(WORKSPACE_LOW)
    high = np.asarray(WORKSPACE_HIGH)
    all_points, all_queries, all_labels, scenes = [], [], [], []
    for _ in range(n_scenes):
        objects = _random_objects(gen, max_objects)
        cloud = []
        for i, obj in enumerate(objects):
            p, nrm = _surface_samples(obj, 8 * n_points, gen)
            keep = (np.einsum("ij,ij->i", nrm, eye_np - p) > 0) & (p[:, 2] > TABLE_Z + 1e-4)
            for j, other in enumerate(objects):
                if j != i:
                    keep &= ~_inside(other, p)
            cloud.append(p[keep])
        cloud_np = np.concatenate(cloud)
        if len(cloud_np) == 0:  # cannot happen for objects above the table; guard anyway
            raise RuntimeError("a synthetic scene produced no visible surface point")
        cloud_np = cloud_np[gen.integers(0, len(cloud_np), size=n_points)]

        n_near = int(round(near_surface_fraction * n_queries))
        surface = np.concatenate([_surface_samples(o, n_near, gen)[0] for o in objects]) if n_near else np.zeros((0, 3))
        near = surface[gen.integers(0, len(surface), size=n_near)] + gen.normal(0, near_surface_sigma, size=(n_near, 3)) if n_near else surface
        uniform = gen.uniform(low, high, size=(n_queries - n_near, 3))
        queries = np.clip(np.concatenate([near, uniform]), low, high)
        labels = np.zeros(n_queries, dtype=bool)
        for obj in objects:
            labels |= _inside(obj, queries)
        all_points.append(cloud_np)
        all_queries.append(queries)
        all_labels.append(labels)
        scenes.append(objects)
    return SyntheticOccupancyData(
        torch.as_tensor(np.stack(all_points), dtype=dtype),
        torch.as_tensor(np.stack(all_queries), dtype=dtype),
        torch.as_tensor(np.stack(all_labels), dtype=dtype),
        scenes,
    )
