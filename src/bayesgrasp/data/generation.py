"""Scene -> observation -> labelled grasps, one shard (a seed range) at a time.

A shard is a pure function of ``(config, seeds, grasps_per_scene)``: every
random draw of scene ``s`` comes from generators derived from ``s`` alone
(:func:`derive_seed`), each scene is simulated in a fresh PyBullet world, and
nothing depends on the worker, the process or the order shards run in.  So
a resumed or parallel run writes the same bytes as a serial one.

Per scene (``seed``):

1. ``generate_scene(kind, seed, objects, mode=..., n_objects=...)`` builds the
   scene into a fresh :class:`~bayesgrasp.sim.world.World`;
2. render every configured view (depth, ``T_world_camera``, ``K``), add
   depth noise (stream 1), and derive what the configuration asks for: a
   point cloud with outward normals (per view: crop, drop the table, voxel
   thin, PCA normals facing that camera; then resampled to ``n_points``,
   stream 2), a fused TSDF, or ground-truth occupancy samples (stream 3;
   ``near_fraction`` of the queries at noise-free observed surface points plus
   N(0, ``pad``^2) noise (or in a random object's AABB grown by ``pad``
   without a point cloud), the rest uniform in the workspace; labels from
   PyBullet's collision geometry (convex parts with their collision margin): a
   query point is inside when a 0.1 mm probe sphere penetrates a placed body
   deeper than its radius);
3. draw ``grasps_per_scene`` grasps from the proposal (stream 4; surface
   proposals draw from the cloud of the noise-free render, stored as
   ``proposal_points``/``proposal_normals``; ``point_cloud.proposal_views``
   ``"benchmark"`` renders that cloud from the six benchmark views instead,
   ``proposal_n_points`` points, while the observation keeps the configured
   views), and label
   each with :func:`~bayesgrasp.sim.lift.lift_test` (which restores the world
   after every trial), recording position, quat_xyzw (+ angle for 4-DoF),
   label, width, reason code, ``log_q`` and the name of the proposal (of the
   mixture component that drew it, for mixtures).

Shard arrays (S scenes, G grasps, V views; see :func:`generate_shard`):
``scene_seed (S,) int64``, ``scene_json (S,) str``, ``n_objects (S,)``,
``depth (S, V, H, W) float32``, ``T_world_camera (S, V, 4, 4) float64``,
``K (S, 3, 3) float64``, ``finger_force (S,) float64`` (the closing force the
lift tests used, N), optional ``points``/``normals (S, P, 3) float32``
(from the noisy depth: the observation), ``proposal_points``/``proposal_normals
(S, P, 3) float32`` (from the noise-free render: what the proposal drew from;
:func:`context_from_arrays` rebuilds its context),
``tsdf``/``tsdf_weight (S, R, R, R) float32`` (TSDFVolume's ``tsdf`` and
``weight``), ``occ_points (S, Q, 3) float32`` and
``occ_labels (S, Q) bool``; per grasp ``grasp_scene (G,) int64`` (row of the
scene in the shard), ``grasp_seed (G,)``, ``position (G, 3) float64``,
``quat_xyzw (G, 4) float64``, ``angle (G,)`` (4-DoF only), ``label (G,) bool``,
``width (G,) float32``, ``reason (G,) int8`` (index into
:data:`~bayesgrasp.sim.lift.REASONS`), ``valid (G,) bool``, ``n_steps (G,) int32``,
``log_q (G,) float64``, ``proposal (G,) str``.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bayesgrasp.data.proposals import GraspBatch, Proposal, ProposalBuilder, ProposalContext, build_proposal
from bayesgrasp.data.storage import write_shard
from bayesgrasp.rng import torch_generator

__all__ = [
    "SHIPPED_CONFIGS",
    "reason_names",
    "positive_rate",
    "ShardResult",
    "load_config",
    "validate_config",
    "check_proposal",
    "derive_seed",
    "generate_scene_data",
    "generate_shard",
    "write_generated_shard",
    "occupancy_labels",
    "context_from_arrays",
    "shard_name",
]

#: Names of the configurations shipped in ``bayesgrasp/configs``.
SHIPPED_CONFIGS = ("single_depth", "single_tsdf", "packed_depth", "occupancy", "grasp4_packed", "grasp6_packed",
                   "grasp4_vgn_packed", "grasp6_vgn_packed", "grasp4_vgn_pile", "grasp6_vgn_pile")

# Streams of derive_seed: fixed forever, or old datasets stop being reproducible.
_STREAM_NOISE, _STREAM_CLOUD, _STREAM_OCC, _STREAM_GRASPS, _STREAM_VIEWS, _STREAM_FORCE = 1, 2, 3, 4, 5, 6

_DEFAULTS: dict[str, Any] = {
    "name": "custom",
    "scene": {"kind": "packed", "mode": "train", "objects": "random_urdfs_train", "n_objects": None},
    "gripper": "panda",
    "dof": 6,
    "camera": {"preset": "benchmark", "scale": 1.0},
    "views": "side",
    "renderer": "tiny",
    "depth_noise": None,
    "point_cloud": {"n_points": 2048, "voxel_size": 0.003, "normals_k": 16, "table": "estimate"},
    "tsdf": None,
    "occupancy": None,
    "proposal": {"type": "uniform"},
    "lift": {"early_exit": True, "abort_on_contact": True, "closing": "position", "finger_force": "scene"},
}


#: Entries replaced whole by an override, never merged (a proposal spec or an
#: explicit camera is one unit; merging two would build a third nobody wrote).
_ATOMIC = ("proposal", "views")


def _merge(base: dict[str, Any], over: Mapping[str, Any], top: bool = True) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        atomic = top and (k in _ATOMIC or (k == "camera" and isinstance(v, Mapping) and "preset" not in v
                                           and "scale" not in v))
        if not atomic and isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, top=False)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(config: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None, *,
                builders: Mapping[str, ProposalBuilder] | None = None) -> dict[str, Any]:
    """A complete, validated generation configuration.

    Args:
        config: a shipped name (:data:`SHIPPED_CONFIGS`), a JSON file path, or a mapping.
        overrides: nested values merged on top (e.g. ``{"camera": {"scale": 0.1}}``).
        builders: builders of the proposal types above the data layer, to validate a
            proposal spec that holds them (:func:`validate_config`); the shipped
            ``grasp*`` configs mix in ``occupancy_prior``
            (``bayesgrasp.planning.proposals.PROPOSAL_BUILDERS`` builds it).

    Raises:
        ValueError: an unknown name, or a bad configuration; for a file the
            message starts with the file's path and gives the line and column of
            a JSON syntax error, or the entry that is wrong.
    """
    source = None  # the file, for messages
    if isinstance(config, Mapping):
        raw = dict(config)
    elif isinstance(config, (str, Path)) and str(config) in SHIPPED_CONFIGS:
        raw = json.loads(resources.files("bayesgrasp").joinpath("configs", f"{config}.json").read_text())
    elif isinstance(config, (str, Path)) and Path(config).is_file():
        source = Path(config)
        try:
            raw = json.loads(source.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"config file {source}: invalid JSON at line {err.lineno}, column {err.colno}: "
                             f"{err.msg}") from err
        except UnicodeDecodeError as err:
            raise ValueError(f"config file {source}: not UTF-8 text ({err})") from err
    else:
        raise ValueError(f"config must be one of {SHIPPED_CONFIGS} or a JSON file, got {str(config)!r}")
    where = f"config file {source}: " if source is not None else ""
    if not isinstance(raw, Mapping):
        raise ValueError(f"{where}config must be a JSON object, got {type(raw).__name__}")
    for key, value in raw.items():
        # Sections are objects (null switches the optional ones off); validate_config reads inside them.
        if key in ("scene", "camera", "proposal", "lift") and not isinstance(value, Mapping):
            raise ValueError(f"{where}config {key} must be a JSON object, got {value!r}")
        if key in ("point_cloud", "tsdf", "occupancy") and not (value is None or isinstance(value, Mapping)):
            raise ValueError(f"{where}config {key} must be a JSON object or null, got {value!r}")
    try:
        cfg = _merge(_DEFAULTS, raw)
        if overrides:
            cfg = _merge(cfg, overrides)
        validate_config(cfg, builders=builders)
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        if source is None:
            raise
        raise ValueError(f"{where}{err}") from err
    return cfg


def validate_config(cfg: Mapping[str, Any], *, builders: Mapping[str, ProposalBuilder] | None = None) -> None:
    """Raise ValueError naming the first bad entry of a generation configuration.

    The proposal spec is built (cheaply: networks load on first use) by
    :func:`~bayesgrasp.data.proposals.build_proposal` with ``builders`` for the
    types above the data layer, and checked against the configuration.
    """
    unknown = sorted(set(cfg) - set(_DEFAULTS))
    if unknown:
        raise ValueError(f"config has unknown keys {unknown}; known: {sorted(_DEFAULTS)}")
    from bayesgrasp.sim.scenes import MODES, SCENE_KINDS

    sc = cfg["scene"]
    if sc.get("kind") not in SCENE_KINDS:
        raise ValueError(f"config scene.kind must be one of {SCENE_KINDS}, got {sc.get('kind')!r}")
    if sc.get("mode") not in MODES:
        raise ValueError(f"config scene.mode must be one of {MODES}, got {sc.get('mode')!r}")
    if cfg["gripper"] not in ("panda", "three_finger"):
        raise ValueError(f"config gripper must be 'panda' or 'three_finger', got {cfg['gripper']!r}")
    if cfg["dof"] not in (4, 6):
        raise ValueError(f"config dof must be 4 or 6, got {cfg['dof']!r}")
    from bayesgrasp.sim.gripper import CLOSINGS

    if cfg["lift"].get("closing", "position") not in CLOSINGS:
        raise ValueError(f"config lift.closing must be one of {CLOSINGS}, got {cfg['lift'].get('closing')!r}")
    unknown_lift = sorted(set(cfg["lift"]) - {"early_exit", "abort_on_contact", "closing", "finger_force", "fast"})
    if unknown_lift:
        raise ValueError(f"config lift has unknown keys {unknown_lift}; known: abort_on_contact, closing, "
                         f"early_exit, fast, finger_force")
    if not isinstance(cfg["lift"].get("fast", False), bool):
        raise ValueError(f"config lift.fast must be true or false, got {cfg['lift'].get('fast')!r}")
    _finger_force_spec(cfg["lift"].get("finger_force", "scene"))
    if cfg["renderer"] not in ("tiny", "egl", "auto"):
        raise ValueError(f"config renderer must be tiny, egl or auto, got {cfg['renderer']!r}")
    if cfg["depth_noise"] not in (None, "dex"):
        raise ValueError(f"config depth_noise must be null or 'dex', got {cfg['depth_noise']!r}")
    views = cfg["views"]
    if not (views in ("side", "benchmark") or (isinstance(views, Mapping) and set(views) == {"random"}
                                               and int(views.get("random", 0)) >= 1)):
        raise ValueError(f"config views must be 'side', 'benchmark' or {{'random': n}}, got {views!r}")
    _intrinsics(cfg["camera"])
    check_proposal(cfg, build_proposal(cfg["proposal"], builders))
    occ = cfg["occupancy"]
    if occ is not None:
        if int(occ.get("n_points", 0)) < 1:
            raise ValueError(f"config occupancy.n_points must be >= 1, got {occ.get('n_points')!r}")
        if not 0.0 <= float(occ.get("near_fraction", 0.5)) <= 1.0:
            raise ValueError(f"config occupancy.near_fraction must be in [0, 1], got {occ.get('near_fraction')!r}")
        if not float(occ.get("pad", 0.01)) >= 0.0:
            raise ValueError(f"config occupancy.pad must be >= 0, got {occ.get('pad')!r}")
    pc = cfg["point_cloud"]
    if pc is not None and int(pc.get("n_points", 0)) < 1:
        raise ValueError(f"config point_cloud.n_points must be >= 1, got {pc.get('n_points')!r}")
    if pc is not None and pc.get("proposal_views") not in (None, "side", "benchmark"):
        raise ValueError(f"config point_cloud.proposal_views must be null (the proposal sees the configured "
                         f"views, noise-free), 'side' or 'benchmark' (the six views), got {pc.get('proposal_views')!r}")
    if pc is not None and int(pc.get("proposal_n_points", 1)) < 1:
        raise ValueError(f"config point_cloud.proposal_n_points must be >= 1, got {pc.get('proposal_n_points')!r}")
    if pc is not None and pc.get("table", "estimate") not in ("estimate", "known"):
        raise ValueError(f"config point_cloud.table must be 'estimate' (fit each view's table and correct its "
                         f"depth scale, as the planner does) or 'known', got {pc.get('table')!r}")


def check_proposal(cfg: Mapping[str, Any], proposal: Proposal) -> Proposal:
    """Raise unless ``proposal`` is a :class:`Proposal` that fits ``cfg`` (its dof; a point cloud
    configured when it needs surface points); returns it."""
    if not isinstance(proposal, Proposal):
        raise TypeError(f"proposal must be a bayesgrasp.data.proposals.Proposal, got {type(proposal).__name__}")
    if proposal.dof != cfg["dof"]:
        raise ValueError(f"config proposal has dof {proposal.dof} but config dof is {cfg['dof']}")
    if proposal.needs_context and not cfg["point_cloud"]:
        raise ValueError("config proposal needs surface points: set point_cloud")
    return proposal


def _intrinsics(cam: Mapping[str, Any]):
    from bayesgrasp.sim.camera import CameraIntrinsics

    if "preset" in cam:
        presets = {"benchmark": CameraIntrinsics.benchmark, "kinect": CameraIntrinsics.kinect,
                   "realsense_d435": CameraIntrinsics.realsense_d435}
        if cam["preset"] not in presets:
            raise ValueError(f"config camera.preset must be one of {sorted(presets)}, got {cam['preset']!r}")
        K = presets[cam["preset"]]()
        scale = float(cam.get("scale", 1.0))
        return K if scale == 1.0 else K.scaled(scale)
    try:
        return CameraIntrinsics(**cam)
    except TypeError as err:
        raise ValueError(f"config camera: {err}") from err


def derive_seed(seed: int, stream: int) -> int:
    """An int seed for random ``stream`` of scene ``seed`` (independent streams; 63 bits)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    state = np.random.SeedSequence([int(seed), int(stream)]).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def _views(cfg: Mapping[str, Any], seed: int) -> list[np.ndarray]:
    from bayesgrasp.sim.camera import benchmark_views, random_views, side_view

    views = cfg["views"]
    if views == "side":
        return [side_view()]
    if views == "benchmark":
        return list(benchmark_views())
    return list(random_views(derive_seed(seed, _STREAM_VIEWS), int(views["random"])))


def _is_force(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _finger_force_spec(force: Any) -> None:
    if force == "scene" or _is_force(force):
        return
    if (isinstance(force, Sequence) and not isinstance(force, str) and len(force) == 2
            and all(_is_force(v) for v in force) and force[0] <= force[1]):
        return
    raise ValueError(f"config lift.finger_force must be 'scene' (the scene's latent), a force > 0 (N) or "
                     f"[low, high] (N, drawn uniformly per scene), got {force!r}")


def _finger_force(force_cfg: Any, record: Any, seed: int) -> float:
    """The closing force of scene ``seed``: its latent, a fixed force, or U(low, high) (stream 6)."""
    if force_cfg == "scene":
        return float(record.finger_torque)
    if _is_force(force_cfg):
        return float(force_cfg)
    lo, hi = (float(v) for v in force_cfg)
    return float(np.random.default_rng(derive_seed(seed, _STREAM_FORCE)).uniform(lo, hi))


def _gripper_spec(name: str, closing: str = "position"):
    from bayesgrasp.sim.gripper import PandaHand, ThreeFingerHand

    return PandaHand(closing=closing) if name == "panda" else ThreeFingerHand()


def reason_names() -> tuple[str, ...]:
    """The reason strings indexed by the ``reason`` column (:data:`bayesgrasp.sim.lift.REASONS`)."""
    from bayesgrasp.sim.lift import REASONS

    return tuple(REASONS)


_PROBE_RADIUS = 1e-4


def occupancy_labels(world: Any, bodies: Sequence[int], points: np.ndarray) -> np.ndarray:
    """Ground-truth occupancy: which of ``points`` (Q, 3) lie inside any of ``bodies``.

    A probe sphere of radius 0.1 mm is queried against each body whose AABB
    holds the point; the point is inside when the signed distance is below
    minus the radius (penetration deeper than the probe itself).

    Returns:
        (Q,) bool.
    """
    import pybullet

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (Q, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points holds non-finite values")
    c = world.client
    probe = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=_PROBE_RADIUS, physicsClientId=c)
    inside = np.zeros(len(pts), dtype=bool)
    for b in bodies:
        lo, hi = world.get_aabb(b)
        cand = np.nonzero(np.all((pts >= lo) & (pts <= hi), axis=1) & ~inside)[0]
        for j in cand:
            found = pybullet.getClosestPoints(bodyA=-1, bodyB=int(b), distance=0.0, collisionShapeA=probe,
                                              collisionShapePositionA=pts[j].tolist(), physicsClientId=c)
            if found and min(p[8] for p in found) < -_PROBE_RADIUS:
                inside[j] = True
    return inside


def context_from_arrays(points: np.ndarray, normals: np.ndarray) -> ProposalContext:
    """The :class:`ProposalContext` of stored ``proposal_points``/``proposal_normals`` (P, 3)
    (rows with zero normals, from an empty view, are dropped) -- what ``log_q`` was computed with."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    valid = np.linalg.norm(N, axis=1) > 0.5
    return ProposalContext(P[valid], N[valid] / np.linalg.norm(N[valid], axis=1, keepdims=True))


def _surface_points(depths: np.ndarray, K: np.ndarray, Ts: np.ndarray) -> np.ndarray:
    """(P, 3) observed object surface points of all views (cropped, table removed)."""
    from bayesgrasp.perception import crop_box, depth_to_points, remove_table

    out = [remove_table(crop_box(depth_to_points(d, K, T))[0])[0] for d, T in zip(depths, Ts)]
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def _occupancy_queries(world: Any, rng: np.random.Generator, n: int, near_fraction: float, pad: float,
                       surface: np.ndarray | None) -> np.ndarray:
    """(n, 3) query points: a ``near_fraction`` share near surfaces, the rest uniform in the
    workspace cube (which alone is ~99.8 % free space in packed scenes).

    Near points are observed surface points (``surface`` (P, 3), when a point cloud is
    configured) plus N(0, ``pad``^2) noise, so they straddle the surfaces; without a cloud,
    uniform in a random object's AABB grown by ``pad``.
    """
    n_near = int(round(n * near_fraction)) if world.bodies else 0
    out = [rng.uniform(0.0, 0.30, size=(n - n_near, 3))]
    if n_near and surface is not None and len(surface):
        pick = rng.integers(len(surface), size=n_near)
        out.append(surface[pick].astype(np.float64) + rng.normal(0.0, pad, size=(n_near, 3)))
    elif n_near:
        boxes = [world.get_aabb(b) for b in world.bodies]
        which = rng.integers(len(boxes), size=n_near)
        lo = np.array([boxes[k][0] for k in which]) - pad
        hi = np.array([boxes[k][1] for k in which]) + pad
        out.append(lo + (hi - lo) * rng.uniform(size=(n_near, 3)))
    return np.concatenate(out)


@dataclass
class SceneData:
    """Everything generated for one scene (numpy arrays; shapes as in the module docstring)."""

    seed: int
    scene_json: str
    n_objects: int
    arrays: dict[str, np.ndarray]
    grasps: dict[str, np.ndarray]
    timings: dict[str, float]
    n_steps: int


def _point_cloud(cfg: Mapping[str, Any], depths: np.ndarray, K: np.ndarray, Ts: np.ndarray,
                 seed: int, n_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(n_points, 3) points and normals of the views (``n_points`` None: ``point_cloud.n_points``)."""
    from bayesgrasp.perception import estimate_normals, voxel_downsample
    from bayesgrasp.perception.pointcloud import resample_points
    from bayesgrasp.perception.table import table_points

    pc = cfg["point_cloud"]
    # The planner's pipeline (planning.Observation.point_cloud): each view's table fitted and its
    # depth scale corrected ("estimate"), or the known table height trusted ("known", the earlier data).
    estimate = pc.get("table", "estimate") == "estimate"
    pts_all, nrm_all = [], []
    for d, T in zip(depths, Ts):
        p, _ = table_points(d, K, T, estimate=estimate)
        if p.shape[0] == 0:
            continue
        p = voxel_downsample(p, float(pc.get("voxel_size", 0.003)))
        if p.shape[0] < 3:
            continue
        n = estimate_normals(p, camera_position=T[:3, 3], k=int(pc.get("normals_k", 16)))
        pts_all.append(p.astype(np.float64))
        nrm_all.append(n)
    n_points = int(pc["n_points"] if n_points is None else n_points)
    if not pts_all:
        return np.zeros((n_points, 3), np.float32), np.zeros((n_points, 3), np.float32)
    P, N = np.concatenate(pts_all), np.concatenate(nrm_all)
    _, idx = resample_points(P, n_points, rng=derive_seed(seed, _STREAM_CLOUD), return_indices=True)
    return P[idx].astype(np.float32), N[idx].astype(np.float32)


def generate_scene_data(cfg: Mapping[str, Any], seed: int, grasps_per_scene: int,
                        proposal: Proposal | None = None, objects: Any | None = None) -> SceneData:
    """Generate scene ``seed``: its record, observation(s) and labelled grasps.

    Args:
        cfg: a configuration from :func:`load_config`.
        seed: scene seed (int >= 0).
        grasps_per_scene: grasps to propose and label (>= 0).
        proposal: the proposal ``cfg["proposal"]`` describes, built by the caller (needed for
            the types above the data layer, e.g. ``bayesgrasp.planning.proposals.build_proposal``),
            or any other :class:`Proposal` (e.g. a :class:`PosteriorProposal`); None: built here
            from the spec.
        objects: the ObjectSet (default: resolved from ``cfg["scene"]["objects"]``).
    """
    from bayesgrasp.perception import fuse_views
    from bayesgrasp.sim import World, generate_scene, get_object_set, render
    from bayesgrasp.sim.gripper import Gripper, pose_to_matrix
    from bayesgrasp.sim.lift import FAST_LIFT, LiftConfig, lift_test
    from bayesgrasp.sim.noise import dex

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    seed = int(seed)
    if isinstance(grasps_per_scene, bool) or not isinstance(grasps_per_scene, (int, np.integer)) or grasps_per_scene < 0:
        raise ValueError(f"grasps_per_scene must be an integer >= 0, got {grasps_per_scene!r}")
    prop = build_proposal(cfg["proposal"]) if proposal is None else proposal
    if objects is None:
        objects = get_object_set(cfg["scene"]["objects"])
    timings = dict.fromkeys(("scene", "render", "perception", "proposal", "lift"), 0.0)
    t = time.perf_counter()
    sc = cfg["scene"]
    # A fresh world per scene: PyBullet results depend on a world's history
    # (body ids, pair order), and per-scene worlds make shards order-free.
    with World(renderer=cfg["renderer"]) as world:
        record = generate_scene(sc["kind"], seed, objects, mode=sc["mode"], n_objects=sc.get("n_objects"),
                                world=world)
        timings["scene"] = time.perf_counter() - t
        t = time.perf_counter()
        K = _intrinsics(cfg["camera"])
        Ts = np.stack(_views(cfg, seed)).astype(np.float64)
        depths = np.stack([render(world, K, T).depth for T in Ts]).astype(np.float32)
        clean = depths
        if cfg["depth_noise"] == "dex":
            rng = np.random.default_rng(derive_seed(seed, _STREAM_NOISE))
            depths = np.stack([dex(d, rng) for d in depths]).astype(np.float32)
        timings["render"] = time.perf_counter() - t
        t = time.perf_counter()
        arrays: dict[str, np.ndarray] = {"depth": depths, "T_world_camera": Ts, "K": K.K}
        context = None
        if cfg["point_cloud"]:
            P, N = _point_cloud(cfg, depths, K.K, Ts, seed)
            arrays["points"], arrays["normals"] = P, N
        if prop.needs_context and not cfg["point_cloud"]:
            raise ValueError("the proposal needs surface points: set point_cloud in the config")
        if prop.needs_context:
            # The proposal may use privileged, noise-free geometry: any q with a recorded
            # density and q > 0 on the prior's support gives valid importance weights, and
            # dex noise shifts a whole image by ~3 % (~2 cm), off the surfaces it aims at.
            pview = cfg["point_cloud"].get("proposal_views")
            if pview is not None:
                # Privileged views for the proposal alone (e.g. the six benchmark views, noise-free,
                # so an antipodal search sees both sides of the objects); the stored observation
                # stays what the configured views saw.
                Tp = np.stack(_views({"views": pview}, seed)).astype(np.float64)
                clean_p = np.stack([render(world, K, T).depth for T in Tp]).astype(np.float32)
                Pc, Nc = _point_cloud(cfg, clean_p, K.K, Tp, seed,
                                      cfg["point_cloud"].get("proposal_n_points", cfg["point_cloud"]["n_points"]))
            elif clean is depths and "points" in arrays:
                Pc, Nc = arrays["points"], arrays["normals"]
            else:
                Pc, Nc = _point_cloud(cfg, clean, K.K, Ts, seed)
            arrays["proposal_points"], arrays["proposal_normals"] = Pc, Nc
            context = context_from_arrays(Pc, Nc)
            context.observation = {k: v for k, v in arrays.items() if not k.startswith("proposal_")}
        if cfg["tsdf"]:
            vol = fuse_views(depths, K.K, Ts, resolution=int(cfg["tsdf"].get("resolution", 40)))
            # The raw running mean and its weights: a reader rebuilds the TSDFVolume
            # (observed = weight > 0) and derives e.g. vgn_grid() from it.
            arrays["tsdf"] = vol.tsdf.numpy().astype(np.float32)
            arrays["tsdf_weight"] = vol.weight.numpy().astype(np.float32)
        if cfg["occupancy"]:
            occ = cfg["occupancy"]
            rng = np.random.default_rng(derive_seed(seed, _STREAM_OCC))
            # Near-surface queries come from the noise-free render: dex noise scales a whole
            # image by ~3 % (about 2 cm at 0.6 m), which would miss the true surfaces.
            q = _occupancy_queries(world, rng, int(occ["n_points"]), float(occ.get("near_fraction", 0.5)),
                                   float(occ.get("pad", 0.01)), _surface_points(clean, K.K, Ts))
            arrays["occ_points"] = q.astype(np.float32)
            arrays["occ_labels"] = occupancy_labels(world, world.bodies, q.astype(np.float32).astype(np.float64))
        timings["perception"] = time.perf_counter() - t

        t = time.perf_counter()
        n = int(grasps_per_scene)
        if prop.needs_context and (context is None or context.points.shape[0] < 3):
            n = 0  # nothing observed to propose from: the scene keeps its observation, no grasps
        if n:
            batch = prop.sample(n, torch_generator(derive_seed(seed, _STREAM_GRASPS)), context)
        else:
            empty = torch.zeros(0, dtype=torch.float64)
            batch = GraspBatch(empty.reshape(0, 3), empty.reshape(0, 4), empty if prop.dof == 4 else None, empty)
        timings["proposal"] = time.perf_counter() - t

        t = time.perf_counter()
        gripper = Gripper(world, _gripper_spec(cfg["gripper"], cfg["lift"].get("closing", "position")))
        reasons = reason_names()
        pos = batch.position.numpy()
        quat = batch.quat_xyzw.numpy()
        label = np.zeros(n, bool)
        width = np.zeros(n, np.float32)
        reason = np.zeros(n, np.int8)
        valid_rows = np.ones(n, bool)
        steps = np.zeros(n, np.int32)
        lift_cfg = cfg["lift"]
        # "scene": the scene's finger-torque latent (the earlier configs); a number: that force (N);
        # [low, high]: drawn per scene (domain randomisation).
        finger_force = _finger_force(lift_cfg.get("finger_force", "scene"), record, seed)
        arrays["finger_force"] = np.float64(finger_force)
        lift_config = FAST_LIFT if lift_cfg.get("fast", False) else LiftConfig()
        for i in range(n):
            T = pose_to_matrix(pos[i], quat[i] / np.linalg.norm(quat[i]))
            r = lift_test(world, gripper, T, finger_force=finger_force,
                          early_exit=bool(lift_cfg.get("early_exit", True)),
                          abort_on_contact=bool(lift_cfg.get("abort_on_contact", True)), config=lift_config)
            label[i], width[i], reason[i] = r.label, r.width, reasons.index(r.reason)
            valid_rows[i], steps[i] = r.valid, r.n_steps
        timings["lift"] = time.perf_counter() - t
    grasps = {
        "position": pos.astype(np.float64), "quat_xyzw": quat.astype(np.float64),
        "label": label, "width": width, "reason": reason, "valid": valid_rows, "n_steps": steps,
        "log_q": batch.log_q.numpy().astype(np.float64),
        "proposal": np.asarray(batch.names if batch.names is not None else [prop.name] * n, dtype=object),
    }
    if prop.dof == 4:
        grasps["angle"] = batch.angle.numpy().astype(np.float64)
    return SceneData(seed, record.to_json(), len(record.objects), arrays, grasps, timings, int(steps.sum()))


@dataclass
class ShardResult:
    """What generating one shard produced (arrays for storage; counts and timings for reports)."""

    seeds: tuple[int, int]
    arrays: dict[str, np.ndarray]
    counts: dict[str, int]
    timings: dict[str, float] = field(default_factory=dict)
    name: str = ""
    checksum: str = ""

    @property
    def meta(self) -> dict[str, Any]:
        return {"seeds": list(self.seeds), "counts": self.counts}


def shard_name(first: int, stop: int) -> str:
    """File name of the shard holding scene seeds ``first .. stop - 1``."""
    return f"shard-{first:010d}-{stop:010d}.h5"


def generate_shard(cfg: Mapping[str, Any], seeds: tuple[int, int], grasps_per_scene: int,
                   proposal: Proposal | None = None,
                   progress: Callable[[int, int], None] | None = None) -> ShardResult:
    """Generate scenes ``seeds[0] .. seeds[1] - 1`` into one shard's arrays (not written).

    A seed where no object could be placed (:class:`~bayesgrasp.sim.scenes.EmptySceneError`)
    is left out and counted (``counts["skipped_scenes"]``); a range where none could be raises it.

    Args:
        cfg: a configuration (see :func:`load_config`).
        seeds: ``(first, stop)`` seed range, ``0 <= first < stop``.
        grasps_per_scene: grasps labelled per scene.
        proposal: the proposal to draw from (as for :func:`generate_scene_data`); None: built
            from ``cfg["proposal"]``.
        progress: called ``progress(scenes_done, grasps_done)`` after each scene.
    """
    first, stop = (int(s) for s in seeds)
    if not 0 <= first < stop:
        raise ValueError(f"seeds must be (first, stop) with 0 <= first < stop, got {seeds!r}")
    from bayesgrasp.sim import get_object_set
    from bayesgrasp.sim.scenes import EmptySceneError

    objects = get_object_set(cfg["scene"]["objects"])
    prop = build_proposal(cfg["proposal"]) if proposal is None else check_proposal(cfg, proposal)
    scenes: list[SceneData] = []
    skipped: list[str] = []
    for s in range(first, stop):
        try:
            scenes.append(generate_scene_data(cfg, s, grasps_per_scene, prop, objects))
        except EmptySceneError as err:
            # A seed whose objects all fell off or overlapped has no scene: it is left out of the
            # shard (its scene_seed says which seeds are there) and counted, as the benchmark's
            # rounds record "nothing_placed"; one such seed no longer ends a whole run.
            skipped.append(str(err))
        if progress is not None:
            progress(len(scenes) + len(skipped), sum(len(x.grasps["label"]) for x in scenes))
    if not scenes:
        raise EmptySceneError(f"no scene of seeds {first}..{stop - 1} could be placed: " + " | ".join(skipped))
    arrays: dict[str, np.ndarray] = {
        "scene_seed": np.asarray([x.seed for x in scenes], np.int64),
        "scene_json": np.asarray([x.scene_json for x in scenes], dtype=object),
        "n_objects": np.asarray([x.n_objects for x in scenes], np.int32),
    }
    for k in scenes[0].arrays:
        arrays[k] = np.stack([x.arrays[k] for x in scenes])
    arrays["grasp_scene"] = np.concatenate(
        [np.full(len(x.grasps["label"]), i, np.int64) for i, x in enumerate(scenes)])
    arrays["grasp_seed"] = arrays["scene_seed"][arrays["grasp_scene"]]
    for k in scenes[0].grasps:
        arrays[k] = np.concatenate([x.grasps[k] for x in scenes])
    reasons = reason_names()
    counts = {"scenes": len(scenes), "skipped_scenes": len(skipped), "grasps": int(len(arrays["label"])),
              "positives": int(arrays["label"].sum()), "physics_steps": int(sum(x.n_steps for x in scenes))}
    for i, r in enumerate(reasons):
        counts[f"reason_{r}"] = int((arrays["reason"] == i).sum())
    timings = {k: float(sum(x.timings[k] for x in scenes)) for k in scenes[0].timings}
    return ShardResult((first, stop), arrays, counts, timings, name=shard_name(first, stop))


def write_generated_shard(folder: str | Path, result: ShardResult) -> ShardResult:
    """Write a generated shard atomically into ``folder``; sets ``checksum`` and ``timings['storage']``."""
    t = time.perf_counter()
    result.checksum = write_shard(Path(folder) / result.name, result.arrays, result.meta)
    result.timings["storage"] = time.perf_counter() - t
    return result


def positive_rate(counts: Mapping[str, int]) -> float:
    """positives / grasps (NaN without grasps)."""
    g = int(counts.get("grasps", 0))
    return float(counts.get("positives", 0)) / g if g else math.nan
