"""Broken object files are refused with a message naming the file, not a bare library error.

Fixtures are written to ``tmp_path``: an OBJ with an out-of-range face index,
an OBJ with a NaN vertex, garbage and mesh-less URDFs, a URDF whose mesh is
missing, and an object too tall to stay in the workspace.
"""

from __future__ import annotations

import pytest

from bayesgrasp.sim import objects as obj
from bayesgrasp.sim.objects import MeshError, ObjectSet, mesh_to_urdf
from bayesgrasp.sim.scenes import EmptySceneError, generate_scene
from bayesgrasp.sim.world import URDFError, World, check_urdf

TETRA = "v 0 0 0\nv 0.04 0 0\nv 0 0.04 0\nv 0 0 0.04\n"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _urdf(link: str, geometry: str) -> str:
    return (
        f'<?xml version="1.0"?>\n<robot name="{link}">\n  <link name="{link}">\n'
        '    <inertial><mass value="0.1"/>'
        '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>\n'
        f"    <visual><geometry>{geometry}</geometry></visual>\n"
        f"    <collision><geometry>{geometry}</geometry></collision>\n"
        "  </link>\n</robot>\n"
    )


# ------------------------------------------------------------------ meshes
def test_obj_with_an_out_of_range_face_index_is_named(tmp_path, cache):
    bad = tmp_path / "set" / "broken.obj"
    bad.parent.mkdir()
    bad.write_text(TETRA + "f 1 2 3\nf 1 2 9\n")
    with pytest.raises(MeshError, match=r"broken\.obj has a face whose vertex index is out of range "
                                        r"\(a face uses vertex 9 but only 4 are defined\)"):
        mesh_to_urdf(bad, cache)
    with pytest.raises(MeshError, match=str(bad.parent / "broken.obj")):
        ObjectSet.from_folder(bad.parent)
    assert not (cache / "meshes").exists() or not any((cache / "meshes").rglob("*.urdf"))


def test_mesh_with_nan_vertices_is_refused(tmp_path, cache):
    bad = tmp_path / "set" / "spoiled.obj"
    bad.parent.mkdir()
    bad.write_text("v 0 0 0\nv 0.04 0 0\nv 0 nan 0\nv 0 0 0.04\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    with pytest.raises(MeshError, match=r"spoiled\.obj has 1 vertex with NaN or infinite coordinates "
                                        r"\(first: vertex 3 of 4"):
        ObjectSet.from_folder(bad.parent)


def test_mesh_without_faces_is_refused(tmp_path, cache):
    bad = tmp_path / "points.obj"
    bad.write_text(TETRA)  # vertices only: trimesh keeps none of them
    with pytest.raises(MeshError, match=r"points\.obj holds no vertices"):
        mesh_to_urdf(bad, cache)


def test_bad_scales_json_is_named(tmp_path, cache):
    folder = tmp_path / "set"
    folder.mkdir()
    (folder / "a.urdf").write_text(_urdf("a", '<box size="0.04 0.04 0.04"/>'))
    (folder / "scales.json").write_text('{"a": 0.5,\n "b": }')
    with pytest.raises(ValueError, match=r"scales\.json: invalid JSON at line 2, column 7"):
        ObjectSet.from_folder(folder)
    (folder / "scales.json").write_text('{"a": "big"}')
    with pytest.raises(ValueError, match=r"scales\.json: scale of 'a' must be a number > 0, got 'big'"):
        ObjectSet.from_folder(folder)


# ------------------------------------------------------------------ URDFs
def test_garbage_urdf_is_named_with_its_position(tmp_path):
    junk = tmp_path / "junk.urdf"
    junk.write_text('<?xml version="1.0"?>\n<robot name="x">\n  <link name="l">\n</robot>\n')
    with World() as w, pytest.raises(URDFError, match=rf"{junk} is not a valid URDF: XML mismatched tag "
                                                      r"at line 4, column 3"):
        w.load_urdf(junk, (0.15, 0.15, 0.1))
    text = tmp_path / "notes.urdf"
    text.write_text("this is not xml")
    with pytest.raises(URDFError, match=rf"{text} is not a valid URDF: XML syntax error at line 1, column 1"):
        check_urdf(text)
    other = tmp_path / "other.urdf"
    other.write_text('<?xml version="1.0"?>\n<sdf version="1.6"/>\n')
    with pytest.raises(URDFError, match=r"root element is <sdf>, not <robot>"):
        check_urdf(other)


def test_pybullet_failure_is_wrapped_with_the_file_name(tmp_path):
    empty = tmp_path / "empty.urdf"
    empty.write_text('<?xml version="1.0"?>\n<robot name="nothing"></robot>\n')  # well-formed, no link
    with World() as w, pytest.raises(URDFError, match=rf"{empty}: PyBullet could not load this URDF"):
        w.load_urdf(empty, (0.15, 0.15, 0.1))


def test_urdf_with_a_missing_mesh_is_named(tmp_path, cache):
    folder = tmp_path / "set"
    folder.mkdir()
    urdf = folder / "lost.urdf"
    urdf.write_text(_urdf("lost_link", '<mesh filename="meshes/lost.obj"/>'))
    with World() as w, pytest.raises(FileNotFoundError, match=rf"{urdf}: link 'lost_link' refers to mesh "
                                                              r"'meshes/lost\.obj', which does not exist"):
        w.load_urdf(urdf, (0.15, 0.15, 0.1))
    with pytest.raises(FileNotFoundError, match=r"lost\.urdf: link 'lost_link'"):
        ObjectSet.from_folder(folder)
    # Once the mesh is there, the same URDF loads (the check looks where PyBullet does).
    (folder / "meshes").mkdir()
    (folder / "meshes" / "lost.obj").write_text(TETRA + "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    with World() as w:
        assert w.load_urdf(urdf, (0.15, 0.15, 0.1)) >= 0


def test_good_urdfs_still_load(cache):
    blocks = obj.blocks()
    with World() as w:
        body = w.load_urdf(blocks[0].urdf, (0.15, 0.15, 0.1))
        assert w.bodies == [body]


# ------------------------------------------------------------------ scenes
def test_scene_where_no_object_stays_is_an_error(tmp_path, cache):
    folder = tmp_path / "towers"
    folder.mkdir()
    # A 0.7 m cube: its centre rests above the 0.3 m workspace, so settling removes it.
    (folder / "tower.urdf").write_text(_urdf("tower", '<box size="0.7 0.7 0.7"/>'))
    towers = ObjectSet.from_folder(folder)
    with pytest.raises(EmptySceneError, match=r"packed scene seed 3: none of the 2 requested objects of set "
                                              r"'towers' could be placed.*tower \(.*tower\.urdf\)"):
        generate_scene("packed", 3, towers, n_objects=2)
