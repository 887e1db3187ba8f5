"""Bring your own objects (issue 19): units, mass and inertia at scale, metadata, formats, the report command."""

from __future__ import annotations

import json

import numpy as np
import pybullet
import pytest

trimesh = pytest.importorskip("trimesh")

from bayesgrasp.sim import objects as obj  # noqa: E402
from bayesgrasp.sim.world import TABLE_HEIGHT, World  # noqa: E402


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _folder(tmp_path, name: str = "set"):
    folder = tmp_path / name
    folder.mkdir()
    return folder


def _dynamics(world: World, body: int) -> tuple[float, np.ndarray, np.ndarray]:
    d = pybullet.getDynamicsInfo(body, -1, physicsClientId=world.client)
    return float(d[0]), np.asarray(d[2]), np.asarray(d[3])


# ------------------------------------------------------------------ units
def test_millimetre_mesh_without_its_unit_is_refused_naming_file_and_fix(tmp_path, cache):
    folder = _folder(tmp_path)
    trimesh.creation.box((50.0, 50.0, 50.0)).export(folder / "cube.stl")
    with pytest.raises(obj.MeshError, match=r"cube\.stl is 50 m across at scale 1 if read as metres") as err:
        obj.ObjectSet.from_folder(folder)
    msg = str(err.value)
    assert '"units": "mm"' in msg and str(folder / "objects.json") in msg and "0.05 m across" in msg
    assert "scale it by 0.001" in msg
    # Too small is refused too (a mesh in km, say), with a scale to try.
    tiny = _folder(tmp_path, "tiny")
    trimesh.creation.box((5e-5, 5e-5, 5e-5)).export(tiny / "speck.obj")
    with pytest.raises(obj.MeshError, match=r"speck\.obj is 5e-05 m across .* scale it by about 1000"):
        obj.ObjectSet.from_folder(tiny)


def test_millimetre_mesh_with_its_unit_stated_loads_in_metres(tmp_path, cache):
    folder = _folder(tmp_path)
    box = trimesh.creation.box((50.0, 40.0, 30.0))
    box.apply_translation((100.0, 0.0, 0.0))  # a CAD origin 10 cm off the part
    box.export(folder / "part.obj")
    (folder / "objects.json").write_text(json.dumps({"units": "mm"}))
    (e,) = obj.ObjectSet.from_folder(folder)
    info = obj.mesh_info(e.urdf)
    np.testing.assert_allclose(info.extents, (0.05, 0.04, 0.03), rtol=1e-6)
    np.testing.assert_allclose(info.center_of_mass, (0.1, 0.0, 0.0), atol=1e-9)
    with World() as w:
        body = w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=e.scale)
        mass, _, com = _dynamics(w, body)
        assert mass == pytest.approx(obj.DENSITY * 0.05 * 0.04 * 0.03, rel=1e-6)
        np.testing.assert_allclose(com, (0.1, 0.0, 0.0), atol=1e-9)
        lo, hi = w.get_aabb(body)
        assert np.all(hi - lo < np.array((0.05, 0.04, 0.03)) + 0.01)


def test_scale_from_scales_json_makes_a_millimetre_mesh_plausible(tmp_path, cache):
    # The folder: meshes ~100 units across with scales.json 0.0006: 6 cm, so accepted,
    # and its mass is that of the 6 cm object, not of a 100 m one.
    folder = _folder(tmp_path)
    trimesh.creation.box((100.0, 100.0, 100.0)).export(folder / "crate.obj")
    (folder / "scales.json").write_text(json.dumps({"crate": 0.0006}))
    (e,) = obj.ObjectSet.from_folder(folder)
    with World() as w:
        mass, inertia, _ = _dynamics(w, w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=e.scale))
    assert mass == pytest.approx(obj.DENSITY * 0.06**3, rel=1e-6)
    np.testing.assert_allclose(inertia, mass * 2 * 0.06**2 / 12, rtol=1e-5)


# ------------------------------------------------------------- mass at scale
@pytest.mark.parametrize("fmt", ["obj", "stl", "ply", "glb"])
def test_five_cm_cube_weighs_what_it_should_at_scale_1_and_half(tmp_path, cache, fmt):
    folder = _folder(tmp_path)
    trimesh.creation.box((0.05, 0.05, 0.05)).export(folder / f"cube.{fmt}")
    (folder / "objects.json").write_text(json.dumps({"density": 1000}))
    (e,) = obj.ObjectSet.from_folder(folder)
    with World() as w:
        for scale, want in ((1.0, 0.125), (0.5, 0.015625)):
            body = w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=scale)
            mass, inertia, _ = _dynamics(w, body)
            side = 0.05 * scale
            assert mass == pytest.approx(want, rel=1e-6)
            np.testing.assert_allclose(inertia, want * 2 * side**2 / 12, rtol=1e-5)  # I = m (a^2 + b^2) / 12
            # ... and a scene's record replay (set_pose after load) keeps it.
            w.set_pose(body, (0.15, 0.15, 0.1), (0, 0, 0, 1))
            assert _dynamics(w, body)[0] == pytest.approx(want, rel=1e-6)


def test_hand_written_urdfs_keep_their_mass_at_any_scale(tmp_path, cache):
    entry = obj.blocks()[0]
    with World() as w:
        masses = [_dynamics(w, w.load_urdf(entry.urdf, (0.15, 0.15, 0.2), scale=s))[0] for s in (1.0, 0.5)]
    assert masses[0] == masses[1] == pytest.approx(obj.DENSITY * 0.05**3, rel=1e-5)


def test_density_and_mass_per_object_override_the_folder(tmp_path, cache):
    folder = _folder(tmp_path)
    for n in ("a", "b", "c"):
        trimesh.creation.box((0.04, 0.04, 0.04)).export(folder / f"{n}.obj")
    (folder / "objects.json").write_text(json.dumps({
        "density": 800, "objects": {"b": {"density": 2000}, "c": {"mass": 0.3, "scale": 0.5}}}))
    s = obj.ObjectSet.from_folder(folder)
    assert s["c"].scale == 0.5
    with World() as w:
        got = {e.name: _dynamics(w, w.load_urdf(e.urdf, (0.15, 0.15, 0.2), scale=e.scale))[0] for e in s}
        # A scene's random factor f on top of the base scale: mass * f^3.
        scaled = _dynamics(w, w.load_urdf(s["c"].urdf, (0.1, 0.1, 0.2), scale=s["c"].scale * 0.8))[0]
    assert got["a"] == pytest.approx(800 * 0.04**3, rel=1e-6)
    assert got["b"] == pytest.approx(2000 * 0.04**3, rel=1e-6)
    assert got["c"] == pytest.approx(0.3, rel=1e-6)  # the stated mass, at the stated scale
    assert scaled == pytest.approx(0.3 * 0.8**3, rel=1e-6)


def test_non_watertight_mesh_is_repaired_or_weighed_by_its_convex_parts(tmp_path, cache):
    folder = _folder(tmp_path)
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    holed = trimesh.Trimesh(box.vertices, box.faces[:-1])  # one triangle missing: trimesh can fill it
    holed.export(folder / "holed.obj")
    can = trimesh.creation.cylinder(radius=0.02, height=0.04, sections=32)
    top = np.flatnonzero(can.triangles_center[:, 2] > 0.019)
    open_can = trimesh.Trimesh(can.vertices, np.delete(can.faces, top, axis=0))  # a 32-gon hole: it cannot
    open_can.export(folder / "open_can.obj")
    s = obj.ObjectSet.from_folder(folder)
    holed_info, open_info = obj.mesh_info(s["holed"].urdf), obj.mesh_info(s["open_can"].urdf)
    assert (holed_info.watertight, holed_info.repaired, holed_info.mass_from) == (False, True, "mesh volume")
    assert holed_info.mass == pytest.approx(obj.DENSITY * 0.04**3, rel=1e-6)
    assert (open_info.watertight, open_info.repaired, open_info.mass_from) == (False, False, "convex parts")
    # Weighed as what PyBullet simulates: the convex parts of the collision file (VHACD leaves an
    # open can hollow, so it weighs less than a full one).
    parts = obj._obj_parts(s["open_can"].urdf.parent / "open_can_vhacd.obj")  # its "o" groups
    assert len(parts) == open_info.convex_parts > 1
    assert open_info.volume == pytest.approx(sum(p.convex_hull.volume for p in parts), rel=1e-3)
    assert 0 < open_info.mass < obj.DENSITY * np.pi * 0.02**2 * 0.04


def test_bad_metadata_is_named(tmp_path, cache):
    folder = _folder(tmp_path)
    trimesh.creation.box((0.04, 0.04, 0.04)).export(folder / "a.obj")
    cases = [
        ({"unit": "mm"}, r"objects\.json: unknown key\(s\) \['unit'\]"),
        ({"units": "furlong"}, r"objects\.json: units must be one of \['m', 'cm', 'mm', 'in'\]"),
        ({"density": -1}, r"density \(kg/m\^3\) must be a number > 0"),
        ({"objects": {"a": {"mass": 0.1, "density": 500}}}, r"object 'a': give a mass or a density"),
        ({"objects": {"zz": {"scale": 2}}}, r"objects\.json names \['zz'\]"),
        ({"decomposition": "qhull"}, r"decomposition must be one of \['vhacd', 'coacd'\]"),
    ]
    for meta, match in cases:
        (folder / "objects.json").write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=match):
            obj.ObjectSet.from_folder(folder)
    (folder / "objects.json").unlink()
    (folder / "scales.json").write_text(json.dumps({"units": "mm"}))
    with pytest.raises(ValueError, match=r"scales\.json: 'units' is a folder setting.*objects\.json"):
        obj.ObjectSet.from_folder(folder)
    (folder / "scales.json").write_text(json.dumps({"a": 0.5}))
    (folder / "objects.json").write_text(json.dumps({"objects": {"a": {"scale": 0.5}}}))
    with pytest.raises(ValueError, match="given twice"):
        obj.ObjectSet.from_folder(folder)


def test_coacd_is_an_option(tmp_path, cache):
    pytest.importorskip("coacd")
    folder = _folder(tmp_path)
    trimesh.creation.box((0.04, 0.04, 0.04)).export(folder / "a.obj")
    (folder / "objects.json").write_text(json.dumps({"decomposition": "coacd"}))
    (e,) = obj.ObjectSet.from_folder(folder)
    info = obj.mesh_info(e.urdf)
    assert info.decomposition == "coacd" and info.convex_parts >= 1
    assert (e.urdf.parent / "a_coacd.obj").is_file()
    with World() as w:
        lo, hi = w.get_aabb(w.load_urdf(e.urdf, (0.15, 0.15, 0.2)))
    assert np.all(np.abs((hi - lo) - 0.04) < 0.01)


# ------------------------------------------------------------------ physics
@pytest.mark.parametrize("how", ["units", "scale"])
def test_lift_of_a_scaled_millimetre_mesh_succeeds(tmp_path, cache, how):
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test

    from tests.sim.test_lift import PANDA_Z, top_down

    # A 100 mm cube made a 5 cm, 50 g cube (at 400 kg/m^3), by its unit and a scale of 0.5 or by a
    # scales.json of 0.0005 (the folder).  Before the fix the second one weighed as a
    # 100 m cube does (4e8 kg) and every grasp slipped.
    folder = _folder(tmp_path)
    trimesh.creation.box((100.0, 100.0, 100.0)).export(folder / "cube.stl")
    if how == "units":
        (folder / "objects.json").write_text(json.dumps({"units": "mm", "objects": {"cube": {"scale": 0.5}}}))
    else:
        (folder / "scales.json").write_text(json.dumps({"cube": 0.0005}))
    (e,) = obj.ObjectSet.from_folder(folder)
    with World() as w:
        body = w.load_urdf(e.urdf, (0.15, 0.15, TABLE_HEIGHT + 0.03), scale=e.scale)
        w.settle()
        assert _dynamics(w, body)[0] == pytest.approx(obj.DENSITY * 0.05**3, rel=1e-6)
        hand = Gripper(w, PandaHand())
        r = lift_test(w, hand, top_down(0.15, 0.15, PANDA_Z))
    assert r.label and r.reason == "success" and r.object_id == body, r


# ------------------------------------------------------------------ report
def test_objects_command_reports_a_folder(tmp_path, cache, capsys):
    from bayesgrasp.cli import main

    folder = _folder(tmp_path)
    trimesh.creation.box((50.0, 50.0, 50.0)).export(folder / "cube.obj")
    trimesh.creation.box((120.0, 100.0, 90.0)).export(folder / "crate.ply")
    trimesh.creation.cylinder(radius=20.0, height=80.0).export(folder / "can.stl")
    assert main(["objects", str(folder)]) == 2  # millimetres, unit not stated
    assert "can.stl is 80 m across" in capsys.readouterr().err  # meshes load in path order
    (folder / "objects.json").write_text(json.dumps({"units": "mm", "objects": {"cube": {"density": 1000}}}))
    out = tmp_path / "report"
    assert main(["objects", str(folder), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    lines = {line.split()[0]: line for line in text.splitlines() if line.split()}
    assert "0.050 x 0.050 x 0.050" in lines["cube"] and "0.125" in lines["cube"] and lines["cube"].endswith("yes")
    assert lines["crate"].rstrip().endswith("NO") and "too wide" in text and "crate" in text.splitlines()[-2]
    report = {r["name"]: r for r in json.loads((out / "objects.json").read_text())}
    assert report["can"]["mass"] == pytest.approx(obj.DENSITY * np.pi * 0.02**2 * 0.08, rel=0.02)
    assert report["cube"]["watertight"] is True and report["cube"]["convex_parts"] == 1
    from PIL import Image

    img = np.asarray(Image.open(out / "objects.png"))
    assert img.shape[0] > 200 and img.shape[1] > 600 and img[..., :3].std() > 10
