"""Generation: scene -> observation -> labelled grasps; determinism; recorded densities; occupancy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bayesgrasp.data.generation import (
    SHIPPED_CONFIGS,
    derive_seed,
    generate_scene_data,
    generate_shard,
    load_config,
    context_from_arrays,
    occupancy_labels,
    reason_names,
)
from bayesgrasp.data.proposals import Proposal, build_proposal
from bayesgrasp.sim.objects import blocks, block_shape
from bayesgrasp.sim.scenes import SceneRecord
from bayesgrasp.sim.world import World

#: Tiny but real: 64x48 images, block objects, a mixture proposal.
TINY = {
    "name": "tiny",
    "scene": {"kind": "packed", "objects": "blocks", "n_objects": 2},
    "camera": {"preset": "benchmark", "scale": 0.1},
    "point_cloud": {"n_points": 128},
    "proposal": {"type": "mixture", "weights": [0.3, 0.7],
                 "components": [{"type": "uniform"}, {"type": "surface"}]},
}


@pytest.fixture(scope="module")
def tiny_cfg() -> dict:
    return load_config(TINY)


@pytest.fixture(scope="module")
def shard(tiny_cfg):
    return generate_shard(tiny_cfg, (3, 5), 12)


class _NetworkProposal(Proposal):
    """Stands in for a proposal built above the data layer (dof from its spec)."""

    needs_context = True

    def __init__(self, spec) -> None:
        self.dof, self.name = int(spec.get("dof", 6)), spec.get("name", "stub")

    def sample(self, n, generator, context=None):
        raise NotImplementedError

    def log_prob(self, h, context=None):
        raise NotImplementedError


#: Builders for the network-conditioned types of the shipped configs (validation builds, never samples).
STUB_BUILDERS = {"occupancy_prior": _NetworkProposal, "posterior": _NetworkProposal}


def test_shipped_configs_load_and_validate() -> None:
    kinds = {}
    for name in SHIPPED_CONFIGS:
        cfg = load_config(name, builders=STUB_BUILDERS)
        assert cfg["name"] == name
        kinds[name] = cfg["scene"]["kind"]
    assert kinds == {"single_depth": "single", "single_tsdf": "single", "packed_depth": "packed",
                     "occupancy": "packed", "grasp4_packed": "packed", "grasp6_packed": "packed",
                     "grasp4_vgn_packed": "packed", "grasp6_vgn_packed": "packed", "grasp4_vgn_pile": "pile",
                     "grasp6_vgn_pile": "pile"}
    # The shipped models' data used the earlier velocity closing (kept so their commands reproduce them);
    # the standard-set configs label with the reference's position closing on the standard train objects.
    load = lambda n: load_config(n, builders=STUB_BUILDERS)  # noqa: E731
    assert {n: load(n)["lift"]["closing"] for n in ("grasp4_packed", "grasp6_vgn_pile")} == {
        "grasp4_packed": "velocity", "grasp6_vgn_pile": "position"}
    assert load("grasp6_vgn_pile")["scene"]["objects"] == "vgn_pile_train"
    assert load_config("packed_depth")["lift"]["closing"] == "position"  # the default
    # The benchmark's 20 N for the standard-set configs; the scene latent (U(35, 40)) for the earlier ones.
    assert load("grasp4_vgn_packed")["lift"]["finger_force"] == 20.0
    assert load("grasp6_packed")["lift"]["finger_force"] == "scene"
    # The grasp configs mix in the occupancy prior, built above this layer: without builders, a clear error;
    # with them, a component of the wrong dof is caught.
    with pytest.raises(ValueError, match="occupancy_prior.*PROPOSAL_BUILDERS"):
        load_config("grasp6_packed")
    bad = load_config("grasp6_packed", builders=STUB_BUILDERS)["proposal"]
    bad["components"][0]["dof"] = 4
    with pytest.raises(ValueError, match="mix dof"):
        load_config("grasp6_packed", {"proposal": bad}, builders=STUB_BUILDERS)
    assert load_config("single_tsdf")["tsdf"]["resolution"] == 40
    assert load_config("occupancy")["occupancy"]["n_points"] > 0
    assert load_config("packed_depth")["views"] == "side"


def test_bad_configs_are_refused_by_name(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown keys"):
        load_config({**TINY, "colour": 1})
    with pytest.raises(ValueError, match="scene.kind"):
        load_config(TINY, {"scene": {"kind": "heap"}})
    with pytest.raises(ValueError, match="lift.closing must be one of"):
        load_config(TINY, {"lift": {"closing": "torque"}})
    with pytest.raises(ValueError, match="lift.finger_force must be"):
        load_config(TINY, {"lift": {"finger_force": -1.0}})
    with pytest.raises(ValueError, match="lift.finger_force must be"):
        load_config(TINY, {"lift": {"finger_force": [25.0, 15.0]}})
    with pytest.raises(ValueError, match="lift.finger_force must be"):
        load_config(TINY, {"lift": {"finger_force": [15.0]}})
    with pytest.raises(ValueError, match="lift has unknown keys"):
        load_config(TINY, {"lift": {"fst": True}})
    with pytest.raises(ValueError, match="lift.fast must be"):
        load_config(TINY, {"lift": {"fast": "yes"}})
    assert load_config(TINY, {"lift": {"finger_force": [15, 25]}})["lift"]["finger_force"] == [15, 25]
    with pytest.raises(ValueError, match="dof"):
        load_config(TINY, {"dof": 4})  # the mixture is 6-DoF
    with pytest.raises(ValueError, match="needs surface points"):
        load_config({**TINY, "point_cloud": None})
    with pytest.raises(ValueError, match="config must be"):
        load_config(str(tmp_path / "missing.json"))
    p = tmp_path / "c.json"
    p.write_text(json.dumps(TINY))
    assert load_config(p) == load_config(TINY)


def test_derive_seed_streams() -> None:
    assert derive_seed(0, 1) == derive_seed(0, 1)
    assert len({derive_seed(s, k) for s in range(20) for k in range(5)}) == 100
    with pytest.raises(ValueError, match="seed"):
        derive_seed(-1, 0)


def test_shard_arrays_and_rows(shard, tiny_cfg) -> None:
    a = shard.arrays
    assert a["scene_seed"].tolist() == [3, 4]
    assert a["depth"].shape == (2, 1, 48, 64) and a["depth"].dtype == np.float32
    assert a["T_world_camera"].shape == (2, 1, 4, 4) and a["K"].shape == (2, 3, 3)
    assert a["points"].shape == (2, 128, 3) and a["normals"].shape == (2, 128, 3)
    g = len(a["label"])
    assert g == 24 == shard.counts["grasps"]
    assert a["position"].shape == (g, 3) and a["quat_xyzw"].shape == (g, 4)
    np.testing.assert_allclose(np.linalg.norm(a["quat_xyzw"], axis=1), 1.0, atol=1e-9)
    assert a["grasp_seed"].tolist() == [3] * 12 + [4] * 12
    # The mixture's rows name the component that drew them; log_q is the whole mixture's density.
    assert set(a["proposal"].tolist()) == {"uniform", "surface"}
    names = reason_names()
    assert ((a["reason"] == names.index("success")) == a["label"]).all()
    assert shard.counts["positives"] == int(a["label"].sum())
    assert sum(shard.counts[f"reason_{r}"] for r in names) == g
    for i, seed in enumerate(a["scene_seed"]):
        rec = SceneRecord.from_json(a["scene_json"][i])
        assert rec.seed == seed and rec.kind == "packed" and len(rec.objects) == a["n_objects"][i]
    # Depth sees the scene: objects stand above the table, nearer to the side camera than the far table.
    assert (a["depth"] > 0).mean() > 0.5


def test_recorded_log_q_is_the_proposal_density_at_h(shard, tiny_cfg) -> None:
    """Any later estimator can recompute q(h) from the stored observation and correct for it."""
    a = shard.arrays
    prop = build_proposal(tiny_cfg["proposal"])
    for i in range(2):
        rows = a["grasp_scene"] == i
        ctx = context_from_arrays(a["proposal_points"][i], a["proposal_normals"][i])
        h = torch.from_numpy(np.concatenate([a["position"][rows], a["quat_xyzw"][rows]], 1))
        torch.testing.assert_close(prop.log_prob(h, ctx), torch.from_numpy(a["log_q"][rows]))


def test_noisy_observation_and_noise_free_proposal_context(tiny_cfg) -> None:
    cfg = load_config(TINY, {"depth_noise": "dex"})
    a = generate_shard(cfg, (3, 4), 4).arrays
    clean = generate_shard(tiny_cfg, (3, 4), 4).arrays
    # The observation carries the noise; the proposal drew from the noise-free render.
    assert not np.array_equal(a["depth"], clean["depth"])
    np.testing.assert_array_equal(a["proposal_points"], clean["proposal_points"])
    np.testing.assert_array_equal(clean["proposal_points"], clean["points"])
    np.testing.assert_array_equal(a["position"], clean["position"])


def test_a_posterior_proposal_sees_the_observation(tiny_cfg) -> None:
    from bayesgrasp.data.proposals import PosteriorProposal, uniform_prior

    seen = {}

    class Fitted:
        def sample(self, n, generator):
            return uniform_prior().sample((n,), generator=generator)

        def log_prob(self, h):
            return uniform_prior().log_prob(h)

    def conditional(ctx):
        seen.update(ctx.observation)
        return Fitted()

    from bayesgrasp.data.generation import generate_scene_data

    data = generate_scene_data(tiny_cfg, 3, 5, proposal=PosteriorProposal(conditional, name="round1"))
    assert set(seen) >= {"depth", "T_world_camera", "K", "points", "normals"}
    np.testing.assert_array_equal(seen["depth"], data.arrays["depth"])
    assert data.grasps["proposal"].tolist() == ["round1"] * 5


def test_same_seeds_same_arrays_in_any_order(shard, tiny_cfg) -> None:
    # Scene 4 generated alone, after another scene ran in this process, equals its rows in shard (3, 5).
    generate_shard(tiny_cfg, (7, 8), 5)
    alone = generate_shard(tiny_cfg, (4, 5), 12).arrays
    rows = shard.arrays["grasp_scene"] == 1
    for k in ("position", "quat_xyzw", "label", "width", "reason", "log_q"):
        np.testing.assert_array_equal(alone[k], shard.arrays[k][rows], err_msg=k)
    for k in ("depth", "points", "normals", "scene_json"):
        np.testing.assert_array_equal(alone[k][0], shard.arrays[k][1], err_msg=k)


def test_occupancy_labels_against_a_known_block(tmp_path) -> None:
    objs = blocks(tmp_path)
    entry = next(e for e in objs if block_shape(e) == ("box", 0.05, 0.05, 0.05))
    with World() as w:
        body = w.load_urdf(entry.urdf, (0.15, 0.15, 0.1))
        pts = np.array([[0.15, 0.15, 0.1],      # centre
                        [0.17, 0.17, 0.12],     # 5 mm inside a corner region
                        [0.15, 0.15, 0.1255],   # 0.5 mm above the top face
                        [0.181, 0.15, 0.1],     # 6 mm beside a face
                        [0.15, 0.15, 0.124]])   # 1 mm below the top face
        got = occupancy_labels(w, [body], pts)
    assert got.tolist() == [True, True, False, False, True]
    with pytest.raises(ValueError, match="points"):
        occupancy_labels(None, [], np.zeros((3, 2)))


@pytest.mark.parametrize("name", ["occupancy"])
def test_tsdf_and_occupancy_observations(name) -> None:
    cfg = load_config(name, {"scene": {"objects": "blocks", "n_objects": 2}, "camera": {"scale": 0.1},
                             "point_cloud": {"n_points": 64}, "tsdf": {"resolution": 16},
                             "occupancy": {"n_points": 512}})
    a = generate_shard(cfg, (0, 1), 4).arrays
    assert a["tsdf"].shape == (1, 16, 16, 16) and a["tsdf"].dtype == np.float32
    assert a["tsdf"].min() >= -1 and a["tsdf"].max() <= 1 and (a["tsdf"] != 0).any()
    assert a["tsdf_weight"].shape == a["tsdf"].shape and (a["tsdf_weight"] > 0).any()
    assert (a["tsdf"][a["tsdf_weight"] == 0] == 0).all()
    # Voxels the camera saw as solid (tsdf <= 0 and observed) lie in the objects' region, not in the air.
    R = 16
    solid = np.argwhere((a["tsdf"][0] <= 0) & (a["tsdf_weight"][0] > 0))
    assert solid.shape[0] > 0 and (((solid[:, 2] + 0.5) * 0.3 / R) < 0.2).all()
    assert a["occ_points"].shape == (1, 512, 3) and a["occ_labels"].shape == (1, 512)
    rec = SceneRecord.from_json(a["scene_json"][0])
    inside = a["occ_points"][0][a["occ_labels"][0]]
    # Every occupied sample lies within some object's reach; the near-object half of the
    # queries (default near_fraction 0.5) makes both labels common.
    centres = np.array([o.pos for o in rec.objects])
    assert 0.05 * 512 < inside.shape[0] < 0.5 * 512
    assert (np.linalg.norm(inside[:, None] - centres[None], axis=-1).min(1) < 0.08).all()
    # Uniform workspace queries alone are nearly all free space.
    cfg_u = load_config(cfg, {"occupancy": {"near_fraction": 0.0}})
    assert generate_shard(cfg_u, (0, 1), 0).arrays["occ_labels"].mean() < 0.05


def test_four_dof_config_stores_the_angle() -> None:
    cfg = load_config({**TINY, "dof": 4, "proposal": {"type": "top_down"}, "point_cloud": None})
    a = generate_shard(cfg, (0, 1), 6).arrays
    assert a["angle"].shape == (6,)
    prop = build_proposal({"type": "top_down"})
    h = torch.from_numpy(np.concatenate([a["position"], a["angle"][:, None]], 1))
    torch.testing.assert_close(prop.log_prob(h), torch.from_numpy(a["log_q"]))


def test_generate_shard_refuses_bad_ranges(tiny_cfg) -> None:
    with pytest.raises(ValueError, match="seeds"):
        generate_shard(tiny_cfg, (5, 5), 1)
    with pytest.raises(ValueError, match="grasps_per_scene"):
        generate_shard(tiny_cfg, (0, 1), -1)


@pytest.mark.slow
def test_surface_proposal_finds_positives_on_packed_scenes() -> None:
    cfg = load_config("packed_depth", {"camera": {"scale": 0.5}, "proposal": {"type": "surface"}})
    shard = generate_shard(cfg, (0, 4), 100)
    assert shard.counts["positives"] > 0


@pytest.mark.parametrize("force", ["scene", 20.0])
def test_lift_finger_force_reaches_every_lift_test(monkeypatch, force) -> None:
    """lift.finger_force: the scene's latent, or the configured force, is what each lift test closes with."""
    import bayesgrasp.sim.lift as lift

    seen = []
    real = lift.lift_test

    def spy(*args, **kwargs):
        seen.append(kwargs["finger_force"])
        return real(*args, **kwargs)

    monkeypatch.setattr(lift, "lift_test", spy)
    cfg = load_config(TINY, {"lift": {"finger_force": force}})
    data = generate_scene_data(cfg, 3, 4)
    want = json.loads(data.scene_json)["finger_torque"] if force == "scene" else 20.0
    assert len(seen) == 4 and all(f == pytest.approx(want) for f in seen)


def test_point_cloud_table_estimate_removes_the_noisy_table_known_keeps_it() -> None:
    """Dex noise scales each depth image by one Gamma draw, lifting or sinking the table by up to ~1 cm:
    the default ("estimate", the planner's pipeline) fits the table and corrects the scale, so no table
    point reaches the cloud; "known" (the earlier data) keeps table points whenever the table rose."""
    with pytest.raises(ValueError, match="point_cloud.table must be"):
        load_config(TINY, {"point_cloud": {"table": "guess"}})
    low = {"estimate": [], "known": []}
    for table in low:
        cfg = load_config(TINY, {"depth_noise": "dex", "camera": {"scale": 0.5}, "point_cloud": {"table": table}})
        for seed in range(6):
            z = generate_scene_data(cfg, seed, 1).arrays["points"][:, 2]
            low[table].append(float(np.mean(z < 0.065)))  # the table band: the table, or the blocks' feet
    # Measured: estimate 0.13-0.35 (block sides), known 0.85-0.87 on the three seeds whose table rose.
    assert max(low["estimate"]) < 0.5, low
    assert sum(v > 0.8 for v in low["known"]) >= 2, low
    assert all(e <= k + 1e-9 for e, k in zip(low["estimate"], low["known"])), low


def test_finger_force_range_is_drawn_per_scene_and_recorded(monkeypatch) -> None:
    """lift.finger_force = [low, high]: one force per scene, from the scene's seed, in the range, stored."""
    import bayesgrasp.sim.lift as lift

    seen = []
    real = lift.lift_test

    def spy(*args, **kwargs):
        seen.append((kwargs["finger_force"], kwargs["config"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(lift, "lift_test", spy)
    cfg = load_config(TINY, {"lift": {"finger_force": [15.0, 25.0], "fast": True}})
    forces = []
    for seed in (3, 4):
        data = generate_scene_data(cfg, seed, 3)
        forces.append(float(data.arrays["finger_force"]))
    assert all(15.0 <= f <= 25.0 for f in forces) and forces[0] != forces[1]
    assert [f for f, _ in seen] == [forces[0]] * 3 + [forces[1]] * 3
    # lift.fast selects the fast lift test for every trial.
    assert all(c is lift.FAST_LIFT for _, c in seen)
    again = generate_scene_data(cfg, 3, 0)
    assert float(again.arrays["finger_force"]) == forces[0]


def test_proposal_views_render_a_privileged_six_view_context_and_keep_the_observation(tiny_cfg) -> None:
    """``point_cloud.proposal_views``: the proposal's cloud comes from the six noise-free views
    (``proposal_n_points`` points, both sides of the blocks), the stored observation stays the side view's."""
    cfg = load_config(TINY, {"depth_noise": "dex", "point_cloud": {"proposal_views": "benchmark",
                                                                  "proposal_n_points": 300}})
    six = generate_shard(cfg, (3, 4), 4).arrays
    side = generate_shard(load_config(TINY, {"depth_noise": "dex"}), (3, 4), 4).arrays
    assert six["depth"].shape == side["depth"].shape and six["depth"].shape[1] == 1  # still one view observed
    np.testing.assert_array_equal(six["depth"], side["depth"])
    np.testing.assert_array_equal(six["points"], side["points"])
    assert six["proposal_points"].shape == (1, 300, 3) and side["proposal_points"].shape == (1, 128, 3)
    # Normals of the six views face every way; the side camera sees only the faces turned towards it.
    def spread(n):
        n = n[0][np.linalg.norm(n[0], axis=1) > 0.5]
        return np.linalg.norm(n.mean(axis=0))
    assert spread(six["proposal_normals"]) < spread(side["proposal_normals"])
    with pytest.raises(ValueError, match="proposal_views must be"):
        load_config(TINY, {"point_cloud": {"proposal_views": "six"}})
    with pytest.raises(ValueError, match="proposal_n_points must be"):
        load_config(TINY, {"point_cloud": {"proposal_n_points": 0}})


def test_a_seed_with_nothing_placed_is_left_out_of_its_shard_and_counted(monkeypatch, tiny_cfg, tmp_path) -> None:
    """Seed 600031 of the standard packed training set places nothing; such a seed once ended a whole run."""
    import bayesgrasp.data.generation as gen
    from bayesgrasp.data.dataset import GraspDataset
    from bayesgrasp.data.parallel import run_generation
    from bayesgrasp.sim.scenes import EmptySceneError

    real = gen.generate_scene_data

    def sometimes_empty(cfg, seed, *args, **kwargs):
        if seed in (4, 8, 9):
            raise EmptySceneError(f"packed scene seed {seed}: none of the objects could be placed")
        return real(cfg, seed, *args, **kwargs)

    monkeypatch.setattr(gen, "generate_scene_data", sometimes_empty)
    summary = run_generation(tiny_cfg, tmp_path / "ds", n_scenes=6, grasps_per_scene=3, shard_size=3,
                             seed_offset=3)
    ds = GraspDataset(tmp_path / "ds")
    assert ds.scene_seeds.tolist() == [3, 5, 6, 7] and summary.scenes == 4
    assert len(ds.grasp_arrays["label"]) == 4 * 3
    with pytest.raises(EmptySceneError, match="no scene of seeds 8..9"):
        gen.generate_shard(tiny_cfg, (8, 10), 2)
