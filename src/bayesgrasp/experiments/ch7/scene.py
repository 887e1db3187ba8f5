"""One Ch. 7 scene: a single object on the table, its depth image, its true state, the hand.

Shared by data generation and evaluation so both see the same observation
model: ``generate_scene("single", seed, objects)`` in a fresh world, one depth
image from the side view (the benchmark camera scaled by ``camera_scale``) with
the benchmark's "dex" noise (stream 1 of the scene seed), and the state vector
z of the "full observation" rows (:data:`STATE_FIELDS`).  Lift tests use the
three-finger hand with ``abort_on_contact=False`` (a contact on the approach
stops it there and the hand closes: the evaluation protocol, for data and
evaluation alike), its own finger torque (``ThreeFingerHand``'s 1.5 N m; the
scene's torque latent is the Panda's, in N).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.nre.multifinger import GRASP_TYPES

__all__ = ["STATE_FIELDS", "STATE_DIM", "Ch7Scene", "open_scene", "lift_hand"]

#: The state vector z: object position (3), rotation matrix (9, row-major), AABB extent (3),
#: scale (1), lateral friction (1).
STATE_FIELDS = ("position", "rotation", "extent", "scale", "friction")
STATE_DIM = 17
_STREAM_NOISE = 1


@dataclass
class Ch7Scene:
    """An open scene: ``world`` (objects placed), ``gripper`` (three-finger hand), observation.

    Attributes:
        seed: the scene seed.
        depth: (H, W) float32 metres, 0 = missing (noisy).
        K: (3, 3) intrinsics; T_world_camera: (4, 4).
        state: (17,) float32, see :data:`STATE_FIELDS`.
        object_name: the placed object's name.
    """

    seed: int
    world: object
    gripper: object
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    state: np.ndarray
    object_name: str


@contextlib.contextmanager
def open_scene(seed: int, objects: object, camera_scale: float) -> Iterator[Ch7Scene]:
    """Build scene ``seed`` of object set ``objects`` (an ObjectSet); yields a :class:`Ch7Scene`.

    Raises:
        EmptySceneError: nothing could be placed (callers skip the seed and record it).
    """
    from bayesgrasp.geometry.transforms import quat_xyzw_to_matrix_np
    from bayesgrasp.sim import World, generate_scene, render
    from bayesgrasp.sim.camera import CameraIntrinsics, side_view
    from bayesgrasp.sim.gripper import Gripper, ThreeFingerHand
    from bayesgrasp.sim.noise import dex

    with World() as world:
        record = generate_scene("single", int(seed), objects, world=world)
        K = CameraIntrinsics.benchmark().scaled(camera_scale)
        T = side_view()
        depth = render(world, K, T).depth
        depth = dex(depth, np.random.default_rng(derive_seed(int(seed), _STREAM_NOISE))).astype(np.float32)
        body = world.bodies[0]
        obj = record.objects[0]
        lo, hi = world.get_aabb(body)
        R = quat_xyzw_to_matrix_np(np.asarray(obj.quat_xyzw, dtype=np.float64))
        state = np.concatenate([np.asarray(obj.pos), R.reshape(-1), hi - lo, [obj.scale],
                                [record.lateral_friction]]).astype(np.float32)
        gripper = Gripper(world, ThreeFingerHand())
        yield Ch7Scene(int(seed), world, gripper, depth, K.K, np.asarray(T, dtype=np.float64), state, obj.name)


def lift_hand(scene: Ch7Scene, h: np.ndarray) -> tuple[bool, str]:
    """Lift-test hand configuration ``h`` (8,) = (x, quat_xyzw, type index) in ``scene``: (label, reason)."""
    from bayesgrasp.sim.gripper import pose_to_matrix
    from bayesgrasp.sim.lift import lift_test

    h = np.asarray(h, dtype=np.float64)
    if h.shape != (8,) or not np.isfinite(h).all():
        raise ValueError(f"h must be 8 finite numbers (x, quat_xyzw, grasp type), got shape {h.shape}")
    q = h[3:7] / np.linalg.norm(h[3:7])
    r = lift_test(scene.world, scene.gripper, pose_to_matrix(h[:3], q), grasp_type=GRASP_TYPES[int(round(h[7]))],
                  abort_on_contact=False)
    return bool(r.label), r.reason
