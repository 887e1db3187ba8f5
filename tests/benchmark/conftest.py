"""Shared by the benchmark tests: analytic scenes (a box on the table rendered by exact ray casting) and a
loader for the scripts in ``benchmarks/``."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from bayesgrasp.benchmark.planner import Observation
from bayesgrasp.perception.depth import Box, Plane, raycast_depth
from bayesgrasp.sim.camera import CameraIntrinsics, benchmark_views


def box_observation(box: Box, views: list[np.ndarray] | None = None, scale: float = 0.5) -> Observation:
    """Observation of ``box`` on the table (z = 0.05) from the benchmark's views at ``scale`` x 640x480."""
    intr = CameraIntrinsics.benchmark().scaled(scale)
    views = benchmark_views() if views is None else views
    w, h = intr.shape[1], intr.shape[0]
    depths = np.stack([raycast_depth([Plane(), box], intr.K, T, w, h)[0] for T in views])
    return Observation(depths, intr.K, np.stack(views))


def _box_distance(points: np.ndarray, box: Box) -> np.ndarray:
    """Euclidean distance (0 inside) of points (N, 3) to a yawed :class:`Box`."""
    d = points - np.asarray(box.center)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    local = np.c_[d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]]
    return np.linalg.norm(np.maximum(np.abs(local) - np.asarray(box.extent) / 2, 0.0), axis=1)


@pytest.fixture(scope="session")
def box_distance():
    """``(points (N, 3), box) -> (N,)`` distance to the box (0 inside)."""
    return _box_distance


@pytest.fixture(scope="session")
def occupancy_network():
    """The shipped occupancy network, loaded once for the benchmark tests."""
    from bayesgrasp.models import load_default_occupancy

    return load_default_occupancy()


@pytest.fixture(scope="session")
def render_box():
    """:func:`box_observation` as a fixture (test modules cannot import conftest under importlib mode)."""
    return box_observation


@pytest.fixture(scope="session")
def thin_box() -> Box:
    """A 3 x 10 x 6 cm box (narrow along its x axis) at the workspace centre, yaw 0.4 rad."""
    return Box((0.15, 0.15, 0.05 + 0.03), (0.03, 0.10, 0.06), 0.4)


@pytest.fixture(scope="session")
def thin_box_observation(thin_box: Box) -> Observation:
    return box_observation(thin_box)


@pytest.fixture(scope="session")
def sim_single_block():
    """A simulated single-block scene (blocks set, seed 0) with six half-resolution benchmark views.

    Returns a factory ``make() -> (world, gripper, observation)``; the caller closes the world.
    """
    pytest.importorskip("pybullet")
    from bayesgrasp.sim import World, blocks, generate_scene, render
    from bayesgrasp.sim.gripper import Gripper, PandaHand

    def make(seed: int = 0):
        world = World()
        generate_scene("single", seed, blocks(), mode="eval", world=world)
        gripper = Gripper(world, PandaHand())
        intr = CameraIntrinsics.benchmark().scaled(0.5)
        views = benchmark_views()
        depths = np.stack([render(world, intr, T).depth for T in views])
        return world, gripper, Observation(depths, intr.K, np.stack(views))

    return make


BENCH_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="session")
def load_bench():
    """``load_bench(name)`` -> the script ``benchmarks/<name>.py`` as a module.

    Imported with ``benchmarks/`` on ``sys.path`` (the scripts import ``benchmarks/_common.py``) and
    registered in ``sys.modules`` (dataclasses resolve their module through it); removed after the session.
    """
    loaded: list[str] = []

    def load(name: str):
        sys.path.insert(0, str(BENCH_DIR))
        try:
            spec = importlib.util.spec_from_file_location(name, BENCH_DIR / f"{name}.py")
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        finally:
            sys.path.remove(str(BENCH_DIR))
        loaded.append(name)
        return module

    yield load
    for name in loaded:
        sys.modules.pop(name, None)
