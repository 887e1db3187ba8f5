"""Object sets: the committed split, scales that fit the hand, blocks, mesh folders."""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data
import pytest

from bayesgrasp.sim import objects as obj
from bayesgrasp.sim.world import World

PANDA_OPENING = 0.08


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_split_is_fixed_disjoint_and_complete():
    train, test = obj.random_urdfs_train(), obj.random_urdfs_test()
    assert (len(train), len(test)) == (900, 100)
    assert set(train.names).isdisjoint(test.names)
    every = sorted(os.listdir(Path(pybullet_data.getDataPath()) / "random_urdfs"))
    assert sorted(train.names + test.names) == every
    assert all(e.urdf.is_file() for e in test)
    doc = json.loads(resources.files("bayesgrasp").joinpath(
        "assets", "objects", "random_urdfs_split.json").read_text())
    assert doc["base_scale"] == obj.RANDOM_URDFS_BASE_SCALE
    # The committed lists are the ones the documented permutation gives.
    perm = np.random.default_rng(20201116).permutation(1000)
    assert sorted(every[i] for i in perm[:100]) == test.names


def test_scaled_random_urdfs_fit_the_panda_opening():
    test = obj.random_urdfs_test()
    with World() as w:
        for e in test:
            # The largest scene factor is 1.0 (pile); packed uses at most 0.9.
            b = w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=e.scale)
            lo, hi = w.get_aabb(b)
            assert np.sort(hi - lo)[0] < PANDA_OPENING, e.name
            w.remove_body(b)


def test_sample_is_seeded():
    s = obj.random_urdfs_test()
    assert [s.sample(np.random.default_rng(3)).name for _ in range(3)] == [s.sample(3).name] * 3
    with pytest.raises(TypeError, match="seed"):
        s.sample(None)


def test_blocks_are_deterministic_and_match_their_shapes(cache):
    a, b = obj.blocks(), obj.blocks()
    assert [e.urdf for e in a] == [e.urdf for e in b]
    assert all(str(e.urdf).startswith(str(cache)) for e in a)
    with World() as w:
        for e in a:
            shape = obj.block_shape(e)
            dims = shape[1:] if shape[0] == "box" else (2 * shape[1], 2 * shape[1], shape[2])
            body = w.load_urdf(e.urdf, (0.15, 0.15, 0.2))
            lo, hi = w.get_aabb(body)
            # PyBullet pads AABBs by up to 2 mm a side.
            assert np.all(hi - lo >= np.asarray(dims) - 1e-4)
            assert np.all(hi - lo <= np.asarray(dims) + 4.5e-3)
            assert min(dims) <= 0.06 < PANDA_OPENING
            mass = pybullet.getDynamicsInfo(body, -1, physicsClientId=w.client)[0]
            assert mass == pytest.approx(obj.DENSITY * float(np.prod(dims)) *
                                         (np.pi / 4 if shape[0] == "cylinder" else 1), rel=1e-3)
            w.remove_body(body)


def test_mesh_folder_gets_cached_vhacd_urdf(tmp_path, cache):
    trimesh = pytest.importorskip("trimesh")
    folder = tmp_path / "set"
    folder.mkdir()
    trimesh.creation.box((0.04, 0.05, 0.06)).export(folder / "brick.obj")
    (folder / "scales.json").write_text(json.dumps({"brick": 0.5}))
    s = obj.ObjectSet.from_folder(folder, scale=2.0)
    (e,) = list(s)
    assert e.name == "brick" and e.scale == pytest.approx(1.0)
    assert str(e.urdf).startswith(str(cache)) and e.urdf.is_file()
    with World() as w:
        body = w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=e.scale)
        lo, hi = w.get_aabb(body)
        assert np.all(hi - lo >= np.array((0.04, 0.05, 0.06)) - 1e-3)
        # AABB = convex parts + Bullet's collision margin (a few mm a side).
        assert np.all(hi - lo <= np.array((0.04, 0.05, 0.06)) + 8e-3)
        mass = pybullet.getDynamicsInfo(body, -1, physicsClientId=w.client)[0]
        assert mass == pytest.approx(obj.DENSITY * 0.04 * 0.05 * 0.06, rel=1e-2)
    hull = [line.split()[1:4] for line in next(e.urdf.parent.glob("*_vhacd.obj")).read_text().splitlines()
            if line.startswith("v ")]
    ext = np.ptp(np.asarray(hull, dtype=float), axis=0)
    np.testing.assert_allclose(ext, (0.04, 0.05, 0.06), atol=1.5e-3)  # the decomposition hugs the box
    mtime = e.urdf.stat().st_mtime_ns
    again = obj.ObjectSet.from_folder(folder)[0]
    assert again.urdf == e.urdf and again.urdf.stat().st_mtime_ns == mtime  # cached, not redone
    trimesh.creation.box((0.03, 0.05, 0.06)).export(folder / "brick.obj")
    assert obj.ObjectSet.from_folder(folder)[0].urdf != e.urdf  # new content, new entry


def test_urdf_folder_is_used_in_place(tmp_path, cache):
    folder = tmp_path / "urdfs"
    folder.mkdir()
    src = obj.blocks()[0].urdf
    (folder / "cube.urdf").write_text(src.read_text())
    s = obj.ObjectSet.from_folder(folder, name="mine")
    assert s.name == "mine" and s[0].urdf == (folder / "cube.urdf").resolve()
    assert s["cube"] is s[0]


def test_meshes_referenced_by_a_urdf_are_not_objects(tmp_path, cache):
    folder = tmp_path / "rnd"
    (folder / "000").mkdir(parents=True)
    src = Path(pybullet_data.getDataPath()) / "random_urdfs" / "000"
    for f in ("000.urdf", "000.obj"):
        (folder / "000" / f).write_bytes((src / f).read_bytes())
    (folder / "000" / "renamed.urdf").write_text((src / "000.urdf").read_text())
    s = obj.ObjectSet.from_folder(folder)
    assert s.names == ["000", "renamed"]  # the shared 000.obj got no URDF of its own


def test_bad_folders_and_names(tmp_path):
    with pytest.raises(FileNotFoundError, match="path"):
        obj.ObjectSet.from_folder(tmp_path / "missing")
    with pytest.raises(ValueError, match="no .urdf"):
        obj.ObjectSet.from_folder(tmp_path)
    with pytest.raises(ValueError, match="objects must be"):
        obj.get_object_set("ycb")
    with pytest.raises(ValueError, match="scale"):
        obj.ObjectEntry("x", Path("x.urdf"), 0.0)


# ---------------------------------------------------------------- standard sets
from bayesgrasp.sim.objects import STANDARD_SETS, get_object_set, standard_set_available  # noqa: E402

#: Counts from shared/objects/vgn/README.md.
STANDARD_COUNTS = {"vgn_packed_train": 114, "vgn_packed_test": 16, "vgn_pile_train": 303, "vgn_pile_test": 40,
                   "vgn_blocks": 5}


@pytest.mark.parametrize("name", sorted(STANDARD_SETS))
def test_standard_sets_load_by_name_at_natural_scale(name):
    if not standard_set_available(name):
        pytest.skip(f"{name} is not in the shared folder")
    s = get_object_set(name)
    assert s.name == name and len(s) == STANDARD_COUNTS[name]
    assert {e.scale for e in s} == ({1.67} if name == "vgn_blocks" else {1.0})
    assert all(e.urdf.is_file() and e.urdf.suffix == ".urdf" for e in s)


def test_packed_and_pile_test_sets_are_disjoint_from_their_train_sets():
    names = ("vgn_packed_train", "vgn_packed_test", "vgn_pile_train", "vgn_pile_test")
    if not all(standard_set_available(n) for n in names):
        pytest.skip("standard sets absent")
    for kind in ("packed", "pile"):
        train = set(get_object_set(f"vgn_{kind}_train").names)
        test = set(get_object_set(f"vgn_{kind}_test").names)
        assert not train & test


def test_missing_standard_set_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_SHARED", str(tmp_path))
    assert not standard_set_available("vgn_packed_test")
    with pytest.raises(FileNotFoundError, match="vgn_packed_test.*BAYESGRASP_SHARED"):
        get_object_set("vgn_packed_test")
    with pytest.raises(ValueError, match="vgn_pile_test"):
        get_object_set("vgn_heap_test")
