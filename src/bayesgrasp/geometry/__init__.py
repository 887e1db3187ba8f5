"""bayesgrasp.geometry: manifolds for grasp poses and rotation conversions."""

from bayesgrasp.geometry.manifolds import (
    Euclidean,
    Manifold,
    Product,
    R3S1,
    R3S3,
    Sphere,
)
from bayesgrasp.geometry.rotations import (
    angle_to_s1,
    matrix_to_quat_xyzw,
    quat_xyzw_angle,
    quat_xyzw_conjugate,
    quat_xyzw_multiply,
    quat_xyzw_normalize,
    quat_xyzw_rotate,
    quat_xyzw_to_matrix,
    quat_xyzw_to_top_down_angle,
    quat_xyzw_to_top_down_s1,
    s1_to_angle,
    s1_to_top_down_quat_xyzw,
    top_down_angle_to_quat_xyzw,
    yaw_to_quat_xyzw,
)

__all__ = [
    "Manifold",
    "Euclidean",
    "Sphere",
    "Product",
    "R3S3",
    "R3S1",
    "angle_to_s1",
    "matrix_to_quat_xyzw",
    "quat_xyzw_angle",
    "quat_xyzw_conjugate",
    "quat_xyzw_multiply",
    "quat_xyzw_normalize",
    "quat_xyzw_rotate",
    "quat_xyzw_to_matrix",
    "quat_xyzw_to_top_down_angle",
    "quat_xyzw_to_top_down_s1",
    "s1_to_angle",
    "s1_to_top_down_quat_xyzw",
    "top_down_angle_to_quat_xyzw",
    "yaw_to_quat_xyzw",
]
