"""The procedural household family (issue 13): deterministic, closed, graspable, concave where it should be,
and every object comes to rest on the table in PyBullet."""

from __future__ import annotations

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")

from bayesgrasp.sim import objects as obj  # noqa: E402
from bayesgrasp.sim import procedural_objects as po  # noqa: E402
from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, World  # noqa: E402

N = 16  # two of each kind: enough for the geometry checks, quick to build


@pytest.fixture(scope="module")
def family() -> list[po.ProceduralObject]:
    return po.household_objects(0, N)


def test_kinds_cycle_and_an_object_does_not_depend_on_the_count(family):
    assert [o.kind for o in family] == list(po.KINDS) * 2
    assert [o.name for o in family[:3]] == ["00_mug", "01_bowl", "02_bottle"]
    few = po.household_objects(0, 3)
    for a, b in zip(few, family):
        assert a.params == b.params and po.obj_text(a.mesh) == po.obj_text(b.mesh)


def test_same_seed_writes_the_same_bytes_and_another_seed_differs(tmp_path):
    a = po.write_household(tmp_path / "a", seed=3, n=9)
    b = po.write_household(tmp_path / "b", seed=3, n=9)
    c = po.write_household(tmp_path / "c", seed=4, n=9)
    files = sorted(p.name for p in a.iterdir())
    assert len([f for f in files if f.endswith(".obj")]) == 9 and "objects.json" in files and "family.json" in files
    assert files == sorted(p.name for p in b.iterdir())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert all((a / f).read_bytes() != (c / f).read_bytes() for f in files if f.endswith(".obj"))


def test_a_written_folder_is_kept_and_a_stale_one_rewritten(tmp_path):
    folder = po.write_household(tmp_path / "f", seed=1, n=2)
    mug = folder / "00_mug.obj"
    mug.write_text("edited")
    po.write_household(folder, seed=1, n=2)  # same key: left as it is
    assert mug.read_text() == "edited"
    po.write_household(folder, seed=2, n=2)  # another seed: rewritten
    assert mug.read_text() != "edited"


def test_every_mesh_is_closed_sized_and_graspable(family):
    for o in family:
        m = o.mesh
        assert m.is_watertight, o.name
        assert m.volume > 1e-6, o.name  # > 1 cm^3, outward normals
        lo, hi = m.bounds
        assert abs(lo[2]) < 1e-9 and np.allclose((lo[:2] + hi[:2]) / 2, 0, atol=1e-9), o.name
        assert max(m.extents) <= 0.2 < WORKSPACE_SIZE, o.name  # fits the 30 cm workspace
        assert obj._min_width(m) <= 0.07, o.name  # the Panda opens 8 cm
        mass = m.volume * o.density
        assert 0.02 <= mass <= 0.5, (o.name, mass)
        for k, (a, b) in po.PARAMETER_RANGES[o.kind].items():
            assert a <= o.params[k] <= b


def test_mugs_and_bowls_have_their_cavity_and_bottles_are_solid(family):
    for o in family:
        ratio = o.mesh.volume / o.mesh.convex_hull.volume
        if o.kind in ("mug", "bowl"):
            assert not o.mesh.is_convex and ratio < 0.4, (o.name, ratio)
        elif o.kind in ("bottle", "wedge"):
            assert ratio > 0.85, (o.name, ratio)
        else:  # ring, L, T, cross: concave outlines
            assert ratio < 0.8, (o.name, ratio)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="kind"):
        po.make_object("teapot", np.random.default_rng(0))
    with pytest.raises(ValueError, match="seed"):
        po.household_objects(-1, 3)
    with pytest.raises(ValueError, match="n must"):
        po.household_objects(0, 0)


def _inside_any(parts: list, point: np.ndarray) -> bool:
    for p in parts:
        h = p.convex_hull
        if np.all(np.einsum("ij,ij->i", h.face_normals, point - h.triangles[:, 0]) <= 0):
            return True
    return False


def _rests_on_table(objects: obj.ObjectSet) -> None:
    for e in objects:
        with World() as world:
            body = world.load_urdf(e.urdf, (WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT + 0.03),
                                   scale=e.scale)
            lo, _ = world.get_aabb(body)
            pos, quat = world.get_pose(body)
            pos[2] += TABLE_HEIGHT + 0.002 - lo[2]
            world.set_pose(body, pos, quat)
            assert world.settle(max_time=3.0), e.name
            assert body in world.bodies, e.name  # not dropped outside the workspace
            lo, hi = world.get_aabb(body)
            assert TABLE_HEIGHT - 0.005 < lo[2] < TABLE_HEIGHT + 0.005, (e.name, lo[2])
            assert np.all(lo[:2] > 0) and np.all(hi[:2] < WORKSPACE_SIZE), e.name


def test_three_objects_load_keep_their_cavity_and_rest_on_the_table(tmp_path, monkeypatch, family):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "three"
    folder.mkdir()
    chosen = [family[0], family[2], family[4]]  # mug, bottle, L-block (quick to decompose)
    for o in chosen:
        (folder / f"{o.name}.obj").write_text(po.obj_text(o.mesh))
    objects = obj.ObjectSet.from_folder(folder)
    assert objects.names == [o.name for o in chosen]
    mug = chosen[0]
    info = obj.mesh_info(objects["00_mug"].urdf)
    assert info.watertight and info.mass_from == "mesh volume" and info.convex_parts > 1
    # The collision shape keeps the mug open: the cavity's centre lies in no convex part.
    parts = obj._obj_parts(objects["00_mug"].urdf.parent / f"00_mug_{info.decomposition}.obj")
    axis_x = -mug.params["handle_reach"] / 2  # the cup's axis, once the bounding box is centred
    assert not _inside_any(parts, np.array([axis_x, 0.0, 0.6 * mug.params["height"]]))
    assert _inside_any(parts, np.array([axis_x, 0.0, mug.params["bottom"] / 2]))  # the bottom is solid
    _rests_on_table(objects)


def test_registered_name_resolves(monkeypatch, tmp_path):
    # Written (not decomposed) through the same code path the name uses.
    folder = po.household_folder(cache=tmp_path)
    assert folder.name == f"v{po.FAMILY_VERSION}_seed{po.DEFAULT_SEED}_n{po.DEFAULT_COUNT}"
    assert len(list(folder.glob("*.obj"))) == po.DEFAULT_COUNT
    with pytest.raises(ValueError, match="household_procedural"):
        obj.get_object_set("no_such_set")


def test_objects_command_names_the_family_when_a_name_is_unknown(capsys):
    from bayesgrasp.cli import main

    assert main(["objects", "no_such_set"]) == 2
    assert "household_procedural" in capsys.readouterr().err


@pytest.mark.slow
def test_the_whole_registered_family_rests_on_the_table_and_fits_the_hand(capsys):
    from bayesgrasp.cli import main

    objects = obj.get_object_set("household_procedural")  # the user cache: decomposed once (minutes)
    assert objects.name == "household_procedural" and len(objects) == po.DEFAULT_COUNT
    _rests_on_table(objects)
    assert main(["objects", "household_procedural"]) == 0
    text = capsys.readouterr().out
    assert "household_procedural: 40 objects" in text and "too wide" not in text
