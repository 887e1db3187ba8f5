"""Scenes: latents follow their laws, determinism, exact rebuilds, physical validity."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bayesgrasp.sim.objects import blocks, random_urdfs_test
from bayesgrasp.sim.scenes import SceneRecord, generate_scene, sample_latents
from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, World


@pytest.fixture(scope="module")
def test_set():
    return random_urdfs_test()


def test_latents_follow_their_laws():
    n = 4000
    lats = [sample_latents(s) for s in range(n)]
    counts = np.array([l.n_objects for l in lats])
    # N ~ Poisson(4) + 1: mean 5 and variance 4, and never below 1.
    assert counts.min() >= 1
    assert abs(counts.mean() - 5.0) < 4 * math.sqrt(4.0 / n)
    assert abs(counts.var() - 4.0) < 0.4
    torque = np.array([l.finger_torque for l in lats])
    mu = np.array([l.lateral_friction for l in lats])
    eta = np.array([l.spinning_friction / l.lateral_friction for l in lats])
    xy = np.array([l.table_offset_xy for l in lats])
    yaw = np.degrees([l.table_yaw for l in lats])
    assert torque.min() >= 35 and torque.max() <= 40 and abs(torque.mean() - 37.5) < 0.1
    assert mu.min() >= 1 and mu.max() <= 2 and abs(mu.mean() - 1.5) < 0.02
    assert abs(eta.mean() - 0.002) < 1e-5 and abs(eta.std() - 0.0001) < 1e-5
    np.testing.assert_allclose(xy.std(axis=0), 0.008, rtol=0.06)
    assert yaw.min() >= -5 and yaw.max() <= 5 and abs(yaw.mean()) < 0.2


def test_latent_count_modes():
    assert {sample_latents(s, mode="eval").n_objects for s in range(50)} == {5}
    assert {sample_latents(s, kind="single").n_objects for s in range(50)} == {1}
    assert sample_latents(0, n_objects=7).n_objects == 7
    # The other latents do not depend on how the count is decided.
    a, b = sample_latents(3), sample_latents(3, mode="eval")
    assert a.finger_torque == b.finger_torque and a.table_offset_xy == b.table_offset_xy
    with pytest.raises(ValueError, match="mode"):
        sample_latents(0, mode="test")
    with pytest.raises(TypeError, match="seed"):
        sample_latents(None)


def test_same_seed_same_scene_and_json_round_trip_rebuilds_exactly(test_set):
    a = generate_scene("packed", 11, test_set, mode="eval")
    b = generate_scene("packed", 11, test_set, mode="eval")
    assert a.to_json() == b.to_json()
    assert generate_scene("packed", 12, test_set, mode="eval").to_json() != a.to_json()
    rec = SceneRecord.from_json(a.to_json())
    assert rec == a and rec.config_name == "packed/eval"
    with World() as w:
        ids = rec.build(w)
        assert w.bodies == sorted(ids)
        for body, o in zip(ids, a.objects):
            pos, quat = w.get_pose(body)
            np.testing.assert_array_equal(pos, o.pos)
            # PyBullet renormalises quaternions: equal to the last bit or two.
            np.testing.assert_allclose(quat, o.quat_xyzw, rtol=0, atol=1e-14)
        with pytest.raises(ValueError, match="already holds"):
            rec.build(w)


def test_scene_does_not_depend_on_the_callers_world_history(test_set):
    ref = [generate_scene("packed", k, test_set, mode="eval") for k in (1, 2)]
    with World() as w:
        w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.3), mass=0.1, role="object")
        w.step(50)
        w.remove_body(w.bodies[0])
        for r in ref:
            got = generate_scene("packed", r.seed, test_set, mode="eval", world=w)
            assert got == r
            assert len(w.bodies) == len(r.objects)
            for b in w.bodies:
                w.remove_body(b)


def _inside(pos) -> bool:
    return bool(np.all(np.asarray(pos) >= 0) and np.all(np.asarray(pos) <= WORKSPACE_SIZE))


def _max_penetration(world: World) -> float:
    worst = 0.0
    for a, b in itertools.combinations(world.bodies, 2):
        for pt in world.closest_points(a, b, 0.0):
            worst = max(worst, -pt[8])
    return worst


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_packed_scene_is_valid_at_rest(test_set, seed):
    rec = generate_scene("packed", seed, test_set, mode="eval")
    assert 1 <= len(rec.objects) <= rec.n_requested == 5
    # (rec.settled may be False: a rocking object can outlast the 2 s time-out.)
    with World() as w:
        rec.build(w)
        assert all(_inside(o.pos) for o in rec.objects)
        assert _max_penetration(w) < 2e-3  # resting neighbours may touch, not overlap
        # At rest where they were recorded: a further settle barely moves them.
        before = {b: w.get_pose(b)[0] for b in w.bodies}
        w.settle()
        moved = max(np.linalg.norm(w.get_pose(b)[0] - p) for b, p in before.items())
        assert moved < 5e-3


def test_packed_respects_the_requested_count(test_set):
    for seed in range(3):
        rec = generate_scene("packed", seed, test_set, n_objects=2)
        assert 1 <= len(rec.objects) <= 2


def test_single_object_rests_on_the_table():
    rec = generate_scene("single", 4, blocks(), mode="train")
    assert len(rec.objects) == 1 and rec.n_requested == 1
    with World() as w:
        (body,) = rec.build(w)
        lo, _ = w.get_aabb(body)
        assert lo[2] == pytest.approx(TABLE_HEIGHT, abs=3e-3)


def test_pile_scene_removes_its_walls(test_set):
    with World() as w:
        rec = generate_scene("pile", 5, test_set, mode="eval", world=w)
        # Only the objects and the table remain; the walls are gone.
        import pybullet

        n_bodies = pybullet.getNumBodies(physicsClientId=w.client)
        assert n_bodies == len(w.bodies) + 1
        assert [w.role(b) for b in w.bodies] == ["object"] * len(rec.objects)
    assert 1 <= len(rec.objects) <= 5
    assert all(_inside(o.pos) for o in rec.objects)
    # Piled objects are dropped with uniform SO(3) orientation, so not all upright.
    assert any(abs(o.quat_xyzw[0]) + abs(o.quat_xyzw[1]) > 0.05 for o in rec.objects)


def test_table_jitter_moves_the_placement(test_set):
    rec = generate_scene("single", 9, test_set)
    T = rec.T_world_table
    assert T[2, 3] == TABLE_HEIGHT
    np.testing.assert_allclose(T[:2, 3], np.array(rec.table_offset_xy) + 0.15)
    with World() as w:
        rec.build(w)
        import pybullet

        pos, quat = pybullet.getBasePositionAndOrientation(w.table_id, physicsClientId=w.client)
        np.testing.assert_allclose(pos[:2], T[:2, 3])
        assert pybullet.getEulerFromQuaternion(quat)[2] == pytest.approx(rec.table_yaw)


def test_bad_arguments(test_set):
    with pytest.raises(ValueError, match="kind"):
        generate_scene("heap", 0, test_set)
    with pytest.raises(TypeError, match="object_set"):
        generate_scene("packed", 0, "blocks")
    with pytest.raises(TypeError, match="seed"):
        generate_scene("packed", None, test_set)
    d = generate_scene("single", 0, test_set).to_dict()
    d["version"] = 99
    with pytest.raises(ValueError, match="version"):
        SceneRecord.from_dict(d)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["packed", "pile"])
def test_many_scenes_are_valid(test_set, kind):
    placed = []
    for seed in range(10):
        for mode in ("eval", "train"):
            rec = generate_scene(kind, seed, test_set, mode=mode)
            assert len(rec.objects) <= rec.n_requested
            assert all(_inside(o.pos) for o in rec.objects)
            placed.append(len(rec.objects) / rec.n_requested)
            with World() as w:
                rec.build(w)
                assert _max_penetration(w) < 2e-3
    # Packed drops a colliding attempt, but 12 attempts fill most requests.
    assert np.mean(placed) > 0.8
