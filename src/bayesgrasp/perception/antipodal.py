"""Antipodal grasp poses on a point cloud with normals (no learning), in the spirit of GPD's candidate sampler.

From a point cloud with outward normals:

1. sample contact points ``p``;
2. look for partners ``q`` on the line ``p - t n_p`` (into the object) within
   the gripper opening whose normals point the other way (an antipodal pair);
3. build grasp frames with the closing axis (+y) along the contact pair and the
   approach (+z) as close to straight down as the closing axis allows, tilted
   about the closing axis by a few angles;
4. push the hand as deep as it goes: keep the deepest placement whose fingers
   and palm boxes hold no cloud point, stay above the table, and that has
   points between the fingers;
5. score by antipodality: ``min(cos(angle(u, -n_p)), cos(angle(u, n_q)))``
   for the contact line ``u``, rescaled so the edge of the friction cone is 0
   and a perfect pair 1.

The hand is the Panda's (:class:`HandGeometry`), in the protocol's grasp frame:
origin at the palm centre, +z approach, +y closing, fingertips at z = +0.05.

Two consumers: the benchmark's antipodal planner
(:mod:`bayesgrasp.benchmark.heuristic`, which wraps the poses as grasps) and the
data layer's antipodal proposal (:class:`bayesgrasp.data.proposals.AntipodalProposal`,
kernels around the poses found on the simulator's noise-free cloud). No library
does this search (GPD's C++ sampler is not a Python dependency), hence this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bayesgrasp.geometry.hand import PANDA_FINGER_DEPTH, PANDA_FINGER_HALF_WIDTH, PANDA_MAX_OPENING
from bayesgrasp.geometry.transforms import matrix_to_quat_xyzw_np
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT, as_points, voxel_downsample
from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = ["AntipodalPoses", "HandGeometry", "antipodal_poses"]


@dataclass(frozen=True)
class AntipodalPoses:
    """Grasp poses found by :func:`antipodal_poses`, best first.

    Attributes:
        position: (K, 3) float64 palm centres (grasp-frame origins), world frame, metres.
        quat_xyzw: (K, 4) float64 grasp-frame orientations.
        width: (K,) float64 opening to close from (m).
        score: (K,) float64 antipodality in [0, 1].
    """

    position: np.ndarray
    quat_xyzw: np.ndarray
    width: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @classmethod
    def empty(cls) -> AntipodalPoses:
        """No pose."""
        return cls(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros(0))


@dataclass(frozen=True)
class HandGeometry:
    """Collision boxes of a parallel-jaw hand in its grasp frame (metres).

    Fingers: boxes at ``|y|`` in ``[opening / 2, opening / 2 + finger_thickness]``,
    ``|x| <= finger_half_width``, ``z`` in ``[0, finger_depth]``. Palm (hand body):
    ``|x| <= palm_half_x``, ``|y| <= palm_half_y``, ``z`` in ``[-palm_height, 0]``.
    Defaults approximate the Franka Panda hand (0.08 m opening, 0.05 m fingers):
    opening, finger depth and finger half-width are those of
    :mod:`bayesgrasp.geometry.hand` (the simulated hand's); the finger thickness
    and the palm box are this planner's own collision approximation.
    """

    max_opening: float = PANDA_MAX_OPENING
    finger_depth: float = PANDA_FINGER_DEPTH
    finger_thickness: float = 0.012
    finger_half_width: float = PANDA_FINGER_HALF_WIDTH
    palm_half_x: float = 0.032
    palm_half_y: float = 0.105
    palm_height: float = 0.065

    def __post_init__(self) -> None:
        for name in ("max_opening", "finger_depth", "finger_thickness", "finger_half_width",
                     "palm_half_x", "palm_half_y", "palm_height"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.palm_half_y < self.max_opening / 2 + self.finger_thickness:
            raise ValueError("palm_half_y must cover the open fingers (>= max_opening / 2 + finger_thickness)")

    def corners(self) -> np.ndarray:
        """``(16, 3)`` corners of the finger region and the palm box in the grasp frame."""
        hx, hy = self.palm_half_x, self.palm_half_y
        out = []
        for x in (-hx, hx):
            for y in (-hy, hy):
                for z in (-self.palm_height, 0.0):
                    out.append((x, y, z))
        fy = self.max_opening / 2 + self.finger_thickness
        for x in (-self.finger_half_width, self.finger_half_width):
            for y in (-fy, fy):
                for z in (0.0, self.finger_depth):
                    out.append((x, y, z))
        return np.asarray(out)


def _frames(closing: np.ndarray, tilts: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` rotations with y = ``closing`` and z as close to world -z as possible, tilted about y."""
    y = closing / np.linalg.norm(closing)
    down = np.array([0.0, 0.0, -1.0])
    z0 = down - (down @ y) * y
    if np.linalg.norm(z0) < 1e-6:  # closing axis vertical: any horizontal approach
        z0 = np.array([1.0, 0.0, 0.0]) - y[0] * y
    z0 /= np.linalg.norm(z0)
    x0 = np.cross(y, z0)
    out = []
    for a in tilts:
        # Rotating about y keeps the closing axis; tilt moves the approach towards +-x.
        z = math.cos(a) * z0 + math.sin(a) * x0
        x = np.cross(y, z)
        out.append(np.stack([x, y, z], axis=1))
    return np.asarray(out)


def antipodal_poses(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    rng: NumpySeedLike,
    n_samples: int = 300,
    hand: HandGeometry | None = None,
    friction_angle: float = math.radians(20.0),
    line_radius: float = 0.004,
    min_width: float = 0.005,
    tilts: tuple[float, ...] = (0.0, math.radians(-30.0), math.radians(30.0)),
    depth_step: float = 0.005,
    table_height: float = TABLE_HEIGHT,
    table_margin: float = 0.005,
    collision_margin: float = 0.002,
    min_points_inside: int = 5,
    max_points: int = 12000,
    collision_voxel: float = 0.003,
) -> AntipodalPoses:
    """Collision-free antipodal grasp poses on a point cloud, best first.

    Args:
        points: ``(N, 3)`` world points (table removed).
        normals: ``(N, 3)`` unit normals pointing out of the objects.
        rng: numpy Generator or int seed (contact sampling, cloud subsampling).
        n_samples: contact points sampled.
        hand: gripper boxes (default: Panda).
        friction_angle: half-angle of the friction cone (rad) a pair must fit in.
        line_radius: partners must lie within this of the contact line (m).
        min_width: smallest contact separation (m).
        tilts: approach tilts about the closing axis (rad) tried per pair.
        depth_step: spacing of the tried hand depths (m).
        table_height, table_margin: every hand corner must stay above
            ``table_height + table_margin``.
        collision_margin: cloud points this close to the finger / palm boxes collide (m).
        min_points_inside: points required between the fingers.
        max_points: the cloud is randomly subsampled to this many points.
        collision_voxel: the collision checks use the cloud voxel-downsampled
            to this size (m): far fewer points, a gap of a voxel at most.

    Returns:
        Poses with ``score`` = antipodality in [0, 1], sorted best first (ties:
        the more vertical approach first); at most one per sampled contact.
    """
    hand = HandGeometry() if hand is None else hand
    p_all = as_points(points, allow_empty=True).astype(np.float64)
    n_all = as_points(normals, name="normals", allow_empty=True).astype(np.float64)
    if n_all.shape != p_all.shape:
        raise ValueError(f"normals must match points' shape {p_all.shape}, got {n_all.shape}")
    if not (0 < friction_angle < math.pi / 2):
        raise ValueError(f"friction_angle must be in (0, pi/2), got {friction_angle}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    norms = np.linalg.norm(n_all, axis=1)
    if p_all.shape[0] and np.abs(norms - 1.0).max() > 1e-3:
        raise ValueError("normals must be unit vectors")
    gen = numpy_rng(rng)
    if p_all.shape[0] < 2 * min_points_inside:
        return AntipodalPoses.empty()
    if p_all.shape[0] > max_points:
        keep = gen.choice(p_all.shape[0], size=max_points, replace=False)
        p_all, n_all = p_all[keep], n_all[keep]
    tree = cKDTree(p_all)
    if not (math.isfinite(collision_voxel) and collision_voxel > 0):
        raise ValueError(f"collision_voxel must be finite and > 0, got {collision_voxel}")
    p_col = voxel_downsample(p_all, collision_voxel)
    col_tree = cKDTree(p_col)
    cos_fc = math.cos(friction_angle)
    max_sep = hand.max_opening - 2 * collision_margin
    reach = math.hypot(hand.palm_half_y, hand.palm_height + hand.finger_depth) + hand.palm_half_x
    depths = np.arange(hand.finger_depth - depth_step, 0.0, -depth_step)
    fy_in = hand.max_opening / 2
    corners = hand.corners()
    samples = gen.choice(p_all.shape[0], size=min(n_samples, p_all.shape[0]), replace=False)
    found: list[tuple[float, float, tuple[np.ndarray, np.ndarray, float]]] = []
    for i in samples:
        p, n_p = p_all[i], n_all[i]
        d = -n_p
        nbr = np.asarray(tree.query_ball_point(p, r=max_sep), dtype=np.int64)
        if nbr.size == 0:
            continue
        rel = p_all[nbr] - p
        t = rel @ d
        perp = np.linalg.norm(rel - t[:, None] * d, axis=1)
        ok = (t >= min_width) & (perp <= line_radius)
        if not ok.any():
            continue
        cand = nbr[ok]
        u = p_all[cand] - p
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        c_p = u @ d  # cos(angle between the line and the push at p)
        c_q = np.einsum("ij,ij->i", u, n_all[cand])  # at q the finger pushes along -u, into -n_q
        quality = np.minimum(c_p, c_q)
        j = int(np.argmax(quality))
        if quality[j] < cos_fc:
            continue
        q = p_all[cand[j]]
        score = float(np.clip((quality[j] - cos_fc) / (1.0 - cos_fc), 0.0, 1.0))
        center = 0.5 * (p + q)
        sep = float(np.linalg.norm(q - p))
        local_idx = np.asarray(col_tree.query_ball_point(center, r=reach), dtype=np.int64)
        local = p_col[local_idx] - center
        best: tuple[float, tuple[np.ndarray, np.ndarray, float]] | None = None
        m = collision_margin
        for R in _frames(q - p, np.asarray(tilts)):
            verticality = float(-R[2, 2])
            pl = local @ R  # points in the frame of the contact centre
            x, y = np.abs(pl[:, 0:1]), np.abs(pl[:, 1:2])
            # All hand depths at once: the contact centre sits `depth` in front of the palm, so a
            # point's grasp-frame z is its contact-frame z + depth; (M, D) masks.
            z = pl[:, 2:3] + depths[None, :]
            in_palm = (x <= hand.palm_half_x + m) & (y <= hand.palm_half_y + m) & (
                z >= -hand.palm_height - m) & (z <= m)
            in_fingers = (x <= hand.finger_half_width + m) & (y >= fy_in - m) & (
                y <= fy_in + hand.finger_thickness + m) & (z >= 0) & (z <= hand.finger_depth + m)
            inside = (x <= hand.finger_half_width) & (y < fy_in) & (z > 0) & (z < hand.finger_depth)
            # Lowest hand corner in the world for every depth.
            corner_z = center[2] + (corners[:, :2] @ R[2, :2])[:, None] + (corners[:, 2:3] - depths[None, :]) * R[2, 2]
            ok = (
                ~(in_palm | in_fingers).any(axis=0)
                & (inside.sum(axis=0) >= min_points_inside)
                & (corner_z.min(axis=0) >= table_height + table_margin)
            )
            if not ok.any():
                continue
            depth = float(depths[int(np.argmax(ok))])  # depths run deepest first
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = center - depth * R[:, 2]
            # Executed (and logged) as the rotation of its quaternion, as it always was: the lift
            # test is chaotic in the rotation's last bits (see map_planner._executed_quat_xyzw).
            width = min(hand.max_opening, sep + 2 * collision_margin)
            g = (T[:3, 3].copy(), matrix_to_quat_xyzw_np(R), width)
            if best is None or verticality > best[0]:
                best = (verticality, g)
        if best is not None:
            found.append((score, best[0], best[1]))
    found.sort(key=lambda e: (-e[0], -e[1]))
    if not found:
        return AntipodalPoses.empty()
    return AntipodalPoses(np.stack([g[0] for _, _, g in found]), np.stack([g[1] for _, _, g in found]),
                          np.array([g[2] for _, _, g in found]), np.array([s for s, _, _ in found]))
