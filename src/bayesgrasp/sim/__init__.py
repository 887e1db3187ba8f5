"""bayesgrasp.sim: PyBullet worlds, object sets, scenes, cameras and depth noise.

The world frame is the clutter benchmark's workspace frame (a 0.3 m cube,
origin at a bottom corner, table top at z = 0.05 m).
"""

from bayesgrasp.sim.camera import (
    CameraIntrinsics,
    Frame,
    benchmark_views,
    look_at,
    random_view_trajectory,
    random_views,
    render,
    side_view,
    spherical_view,
)
from bayesgrasp.sim.objects import (
    ObjectEntry,
    ObjectSet,
    blocks,
    get_object_set,
    random_urdfs_test,
    random_urdfs_train,
)
from bayesgrasp.sim.scenes import PlacedObject, SceneLatents, SceneRecord, generate_scene, sample_latents
from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, PhysicsConfig, World

__all__ = [
    "TABLE_HEIGHT", "WORKSPACE_SIZE", "PhysicsConfig", "World",
    "ObjectEntry", "ObjectSet", "blocks", "get_object_set", "random_urdfs_test", "random_urdfs_train",
    "PlacedObject", "SceneLatents", "SceneRecord", "generate_scene", "sample_latents",
    "CameraIntrinsics", "Frame", "benchmark_views", "look_at", "random_view_trajectory",
    "random_views", "render", "side_view", "spherical_view",
]

# The gripper and lift test are written separately; export them once present.
try:
    from bayesgrasp.sim.gripper import GripperSpec, PandaHand, ThreeFingerHand  # noqa: F401

    __all__ += ["GripperSpec", "PandaHand", "ThreeFingerHand"]
except ImportError:  # pragma: no cover - depends on the other module's progress
    pass
try:
    from bayesgrasp.sim.lift import LiftResult, lift_test  # noqa: F401

    __all__ += ["LiftResult", "lift_test"]
except ImportError:  # pragma: no cover
    pass
