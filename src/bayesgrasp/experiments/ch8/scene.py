"""One Ch. 8 scene: one object anywhere on the table, a TSDF from a short view trajectory, the Panda hand.

Shared by data generation and evaluation so both see the same observation
model: ``generate_scene("packed", seed, objects, n_objects=1)`` (the packed
placement, x, y ~ U[0.08, 0.22] m over the 0.3 m workspace, rather than the
``single`` kind's central [0.12, 0.18]), ``n_views`` depth images along
:func:`~bayesgrasp.sim.camera.random_view_trajectory` (a 90 degree arc at one random
radius and elevation, stream 2 of the scene seed) from the benchmark camera
scaled by ``camera_scale``, with the benchmark's "dex" noise (stream 1), fused
by :meth:`~bayesgrasp.planning.observation.Observation.tsdf` (40^3) exactly as
the shipped planner does; the object's box and 4-D pose from the TSDF's
surface (:func:`~bayesgrasp.planning.scene6.observe_tsdf`).  Lift tests use the
Panda hand with ``abort_on_contact=False`` (the evaluation protocol: a contact
on the approach stops the hand there and it closes), the fast lift test for
data (:data:`~bayesgrasp.sim.lift.FAST_LIFT`) and the full one for evaluation.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.perception.pointcloud import ObjectBox
from bayesgrasp.planning.observation import Observation
from bayesgrasp.planning.scene6 import GRASP_CENTRE_DEPTH, grasp_frame, observe_tsdf, prior_box

__all__ = ["Ch8Scene", "open_scene", "lift_grasp", "scene_views"]

_STREAM_NOISE = 1
_STREAM_VIEWS = 2


@dataclass
class Ch8Scene:
    """An open scene.

    Attributes:
        seed: the scene seed.
        world, gripper: the simulation (object placed) and the loaded Panda hand.
        observation: the ``n_views`` noisy depth views (world = workspace frame).
        x: ``(40^3 + 4,)`` float32 observation vector (the TSDF grid and the object's 4-D pose).
        box: the object's box from the TSDF; box_low / box_high: ``(3,)`` the position prior's box.
        true_low / true_high: ``(3,)`` the object's true AABB (simulator).
        object_name: the placed object's name.
    """

    seed: int
    world: object
    gripper: object
    observation: Observation
    x: torch.Tensor
    box: ObjectBox
    box_low: np.ndarray
    box_high: np.ndarray
    true_low: np.ndarray
    true_high: np.ndarray
    object_name: str


def scene_views(seed: int, n_views: int) -> list[np.ndarray]:
    """The scene's camera trajectory: ``n_views`` poses ``T_world_camera`` (4, 4)."""
    from bayesgrasp.sim.camera import random_view_trajectory

    return random_view_trajectory(derive_seed(int(seed), _STREAM_VIEWS), int(n_views))


@contextlib.contextmanager
def open_scene(seed: int, objects: object, n_views: int, camera_scale: float) -> Iterator[Ch8Scene]:
    """Build scene ``seed`` of object set ``objects`` (an ObjectSet); yields a :class:`Ch8Scene`.

    Raises:
        EmptySceneError: nothing could be placed.
        EmptyObservationError: the TSDF shows no object (callers skip the seed and record it).
    """
    from bayesgrasp.sim import World, generate_scene
    from bayesgrasp.sim.camera import CameraIntrinsics
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.noise import dex

    with World() as world:
        record = generate_scene("packed", int(seed), objects, n_objects=1, world=world)
        K = CameraIntrinsics.benchmark().scaled(camera_scale)
        obs = Observation.from_world(world, scene_views(seed, n_views), intrinsics=K, noise=dex,
                                     rng=np.random.default_rng(derive_seed(int(seed), _STREAM_NOISE)))
        _, box, x = observe_tsdf(obs)
        low, high = prior_box(box)
        lo, hi = world.get_aabb(world.bodies[0])
        gripper = Gripper(world, PandaHand())
        yield Ch8Scene(int(seed), world, gripper, obs, x, box, low, high, np.asarray(lo), np.asarray(hi),
                       record.objects[0].name)


def lift_grasp(scene: Ch8Scene, h: np.ndarray, *, fast: bool) -> tuple[bool, str]:
    """Lift-test h ``(7,)`` (grasp centre, quat_xyzw) in ``scene``: ``(label, reason)``.

    ``fast``: the fast lift test (data) or the full one (evaluation).
    """
    from bayesgrasp.sim.lift import FAST_LIFT, lift_test

    T = grasp_frame(np.asarray(h, dtype=np.float64), GRASP_CENTRE_DEPTH)
    r = lift_test(scene.world, scene.gripper, T, abort_on_contact=False, config=FAST_LIFT if fast else None)
    return bool(r.label), r.reason
