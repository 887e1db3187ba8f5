"""``bayesgrasp demo``: plan and execute one grasp in a simulated clutter scene, with pictures.

One pass of the method end to end: build a seeded scene the way the clutter
benchmark does (the first round of benchmark seed ``--seed``: same scene
seed, same object set, 5 objects in eval mode), render GIGA's single side
view with the benchmark camera (optionally with dex depth noise), plan with
a :class:`~bayesgrasp.planning.posterior.GraspModel`
(:func:`bayesgrasp.planning.plan`: MAP of p(h | S = 1, obs) plus posterior
samples by independence Metropolis-Hastings around the optimised grasps, or geodesic
HMC with ``--sampler hmc``), execute the best grasp with the lift test in the
same world, and write into ``--out``:

- ``scene.png``: the observed depth and the RGB image with the planned
  grasps (coloured by estimated success probability, the best numbered #1)
  and the positions of the posterior samples;
- ``posterior.png``: the posterior samples' marginals: a corner plot of the
  position x and the orientation (6-DoF: the approach axis on a Mollweide
  map; 4-DoF: the planar angle);
- ``result.json``: outcome, failure reason, planning time per stage,
  p(S = 1 | h, obs), the grasp pose, seeds and the model's sha256;
- ``scene.json``: the scene record (``bayesgrasp.sim.scenes.SceneRecord``);
- with ``--arm panda|ur5``: the grasp is planned for and executed by that arm (only grasps it
  reaches, a collision-free path, position control: :mod:`bayesgrasp.planning.motion`,
  :mod:`bayesgrasp.sim.arm_grasp`) instead of the free hand, and with ``--gif`` the execution
  is filmed into ``arm.gif`` (TinyRenderer frames, Pillow).

:func:`run_demo` is the whole job as a function (the CLI adds argument
parsing and printing).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["DEMO_PLAN_OPTIONS", "SCENES", "demo_noise_seed", "load_model", "register", "run", "run_demo"]

SCENES: tuple[str, ...] = ("packed", "pile", "single")
#: The demo's defaults for :func:`bayesgrasp.planning.plan` (overridden by ``plan_options``): with
#: ``posterior_sampler="hmc"`` the chains start at the optimised points, already in the posterior's bulk,
#: so a short burn-in keeps the demo fast (the default sampler, IMH, does not use it).
DEMO_PLAN_OPTIONS: dict[str, Any] = {"hmc_burn_in": 10}
#: Stream of the depth noise under the scene seed: the benchmark's (stream 1, attempt 0).
_STREAM_NOISE = 1


def demo_noise_seed(scene_seed: int) -> int:
    """Seed of the dex noise on the demo's view: the clutter benchmark's first observation of that scene."""
    import numpy as np

    state = np.random.SeedSequence([int(scene_seed), _STREAM_NOISE, 0]).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def _sha256(path: Path) -> str:
    from bayesgrasp.models.checkpoint import _sha256 as file_sha256

    return file_sha256(path)


def load_model(stem: str | Path | None, dof: int) -> tuple[Any, dict[str, Any]]:
    """The grasp model to plan with and its provenance ``{"path", "sha256"}``.

    Args:
        stem: a checkpoint stem written by :func:`bayesgrasp.models.checkpoint.save`
            (``STEM.pt`` + ``STEM.json``; a trailing ``.pt``/``.json`` is
            accepted), or None for the shipped default of ``dof``.
        dof: 4 or 6; the model's DoF must match.

    Raises:
        FileNotFoundError: the checkpoint files are missing, or (``stem`` None)
            this version ships no trained model of that DoF.
        TypeError: the checkpoint is not a GraspModel.
        ValueError: the checkpoint is corrupted (``CheckpointError``) or has another DoF.
    """
    from bayesgrasp.models import (
        DEFAULT_GRASP_SHA256,
        default_grasp_stem,
        load_grasp_model,
    )

    model = load_grasp_model(dof, stem, option="--model", dof_option="--dof")
    if stem is None:
        return model, {"path": str(default_grasp_stem(dof)), "sha256": DEFAULT_GRASP_SHA256.get(dof)}
    base = Path(stem)
    base = base.with_suffix("") if base.suffix in (".pt", ".json") else base
    return model, {"path": str(base), "sha256": _sha256(base.with_name(base.name + ".pt"))}


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def _zoom_to_workspace(fig: Any, depth: Any, K: Any, T_world_camera: Any, T_world_workspace: Any,
                       margin_px: float = 20.0) -> None:
    """Crop the image axes of a scene figure to the projected workspace cube, depth colours to its range.

    The benchmark camera sees the whole table and floor; the objects fill a
    small part of the 640 x 480 view.
    """
    import numpy as np

    from bayesgrasp.viz.scene import project_points

    corners = np.array([[x, y, z] for x in (0.0, 0.3) for y in (0.0, 0.3) for z in (0.05, 0.3)])
    corners = corners @ np.asarray(T_world_workspace)[:3, :3].T + np.asarray(T_world_workspace)[:3, 3]
    uv, z = project_points(corners, K, T_world_camera)
    h, w = depth.shape
    if not (np.isfinite(uv).all() and (z > 0).all()):
        return
    u0, v0 = np.clip(uv.min(axis=0) - margin_px, -0.5, [w - 0.5, h - 0.5])
    u1, v1 = np.clip(uv.max(axis=0) + margin_px, -0.5, [w - 0.5, h - 0.5])
    if u1 - u0 < 10 or v1 - v0 < 10:
        return
    crop = depth[int(max(v0, 0)):int(v1) + 1, int(max(u0, 0)):int(u1) + 1]
    finite = crop[np.isfinite(crop) & (crop > 0)]
    for ax in fig.axes:
        if not ax.images:
            continue  # colour bars
        ax.set_xlim(u0, u1)
        ax.set_ylim(v1, v0)
        im = ax.images[0]
        if im.get_array().ndim == 2 and finite.size:
            lo, hi = np.percentile(finite, [1, 99])
            im.set_clim(lo, hi if hi > lo else lo + 1e-3)


def run_demo(
    *,
    scene: str = "packed",
    seed: int = 0,
    dof: int = 6,
    model: Any | None = None,
    out: str | Path = "demo_out",
    n_samples: int = 200,
    noise: str = "dex",
    objects: str = "random_urdfs_test",
    plan_seed: int = 0,
    plan_options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    arm: str | None = None,
    gif: bool = False,
) -> dict[str, Any]:
    """Build a scene, render one view, plan, execute the best grasp and save the figures.

    Args:
        scene: ``"packed"``, ``"pile"`` or ``"single"``.
        seed: benchmark seed; the scene is round 0 of its evaluation list
            (:func:`bayesgrasp.benchmark.rounds.scene_seed` ``(seed, 0)``).
        dof: 6 (R^3 x S^3, default: the better planner on every benchmark row, docs/BENCHMARKS.md 11.13)
            or 4 (top-down, R^3 x S^1).
        model: a loaded GraspModel, a checkpoint stem (str / Path), or None
            for the shipped default (:func:`load_model`).
        out: output folder (created).
        n_samples: posterior samples by HMC (0: none, and no ``posterior.png``).
        noise: ``"none"`` or ``"dex"`` (GIGA's depth noise) on the view.
        objects: object set name or folder (``bayesgrasp.sim.get_object_set``).
        plan_seed: seed of the planner (prior draws, HMC, point-cloud resampling).
        plan_options: keyword arguments of :func:`bayesgrasp.planning.plan`
            (e.g. ``n_prior``, ``k``, ``steps``, ``hmc_burn_in``) over
            :data:`DEMO_PLAN_OPTIONS`.
        progress: called with a short message as each stage starts.
        arm: None (the free hand executes, default) or ``"panda"`` / ``"ur5"``: plan only grasps
            that arm reaches (``plan(..., arm=)``) and execute through it.
        gif: with ``arm``: film the execution into ``out/arm.gif``.

    Returns:
        The dict written to ``out/result.json`` (JSON types only): ``success``,
        ``outcome``, ``reason``, ``timing`` (planning stages, s), ``p_success`` (and its ensemble
        spread ``p_success_spread``),
        ``pose`` (world frame: ``position``, ``quat_xyzw``, ``T_world_grasp``),
        seeds, model provenance and ``files`` (paths written).

    Raises:
        ValueError / TypeError: bad arguments (``out`` an existing file: ``OutputPathError``),
            an empty observation, a model of another DoF.
        FileNotFoundError: the model checkpoint is missing.
    """
    import numpy as np
    import torch

    from bayesgrasp import __version__
    from bayesgrasp.benchmark.rounds import scene_seed
    from bayesgrasp.cli._common import output_dir
    from bayesgrasp.planning import plan
    from bayesgrasp.planning.observation import Observation
    from bayesgrasp.planning.posterior import GraspModel
    from bayesgrasp.sim import World, generate_scene, get_object_set
    from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test
    from bayesgrasp.sim.noise import dex

    say = progress if progress is not None else (lambda msg: None)
    if arm is not None and arm not in ("panda", "ur5"):
        raise ValueError(f"arm must be None, 'panda' or 'ur5', got {arm!r}")
    if gif and arm is None:
        raise ValueError("gif needs an arm (the free hand's lift test is not filmed)")
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    if noise not in ("none", "dex"):
        raise ValueError(f"noise must be 'none' or 'dex', got {noise!r}")
    for name, v in (("seed", seed), ("plan_seed", plan_seed), ("n_samples", n_samples)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name} must be an int >= 0, got {v!r}")
    options = {**DEMO_PLAN_OPTIONS, **dict(plan_options or {})}
    for key in ("generator", "n_posterior_samples"):
        if key in options:
            raise ValueError(f"plan_options must not set {key!r} (use plan_seed / n_samples)")
    output_dir(out, "out")  # before the model and the objects load
    if isinstance(model, GraspModel):
        if int(model.dof) != dof:
            raise ValueError(f"model is a {model.dof}-DoF model but dof is {dof}")
        net, provenance = model.eval(), {"path": None, "sha256": None}
    else:
        net, provenance = load_model(model, dof)
    object_set = get_object_set(objects)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)

    sseed = scene_seed(seed, 0)
    say(f"scene: {scene}, benchmark seed {seed} (scene seed {sseed}), objects {object_set.name}")
    with World() as world:
        record = generate_scene(scene, sseed, object_set, mode="eval", world=world)
        names = {body: o.name for body, o in zip(world.bodies, record.objects)}  # record order
        say(f"render: GIGA side view, 640x480, noise {noise}")
        intr = CameraIntrinsics.benchmark()
        T_world_camera = side_view()
        frame = render(world, intr, T_world_camera)
        depth = dex(frame.depth, demo_noise_seed(sseed)) if noise == "dex" else frame.depth
        obs = Observation.from_depth(depth, intr.K, T_world_camera,
                                     metadata={"scene_seed": sseed, "renderer": frame.renderer})

        say(f"plan: {dof}-DoF, plan seed {plan_seed}, {n_samples} posterior samples"
            + (f", reachable by the {arm} arm" if arm else ""))
        arm_info: dict[str, Any] | None = None
        if arm is None:
            result_plan = plan(obs, net, generator=plan_seed, n_posterior_samples=n_samples, **options)
            best = result_plan.best
            say("execute: lift test of the best grasp (Panda hand)")
            t = time.perf_counter()
            gripper = Gripper(world, PandaHand())
            lift = lift_test(world, gripper, best.T_world_grasp, finger_force=record.finger_torque,
                             abort_on_contact=False, restore=False)
            execute_s = time.perf_counter() - t
            # As in the benchmark: success means the object is still held by the lifted hand.
            success = bool(lift.label) and lift.object_id in world.bodies
            reason = lift.reason if success or lift.reason != "success" else "object_not_held"
            held = lift.object_id
        else:
            result_plan, best, success, reason, held, execute_s, arm_info = _execute_with_arm(
                world, obs, net, arm, gif, out_dir, plan_seed, n_samples, options, record.finger_torque, say)
        touched = names.get(held) if held is not None else None

    say("figures: scene.png, posterior.png")
    import matplotlib

    matplotlib.use("Agg")
    from bayesgrasp.viz.frames import save_figure
    from bayesgrasp.viz.posterior import posterior_figure
    from bayesgrasp.viz.scene import scene_figure

    T_grasps = np.stack([g.T_world_grasp for g in result_plan.grasps]) if result_plan.grasps else None
    p = np.array([g.success_probability for g in result_plan.grasps])
    scores = p if T_grasps is not None and np.isfinite(p).all() else None
    samples = None if result_plan.samples is None else result_plan.samples.detach().to(torch.float64).numpy()
    sample_world = None
    if samples is not None:
        # Samples live in the workspace frame; the image is in the world frame.
        T_ww = obs.T_world_workspace
        sample_world = samples[:, :3] @ T_ww[:3, :3].T + T_ww[:3, 3]
    files = {"scene": out_dir / "scene.png", "result": out_dir / "result.json", "record": out_dir / "scene.json"}
    if arm_info is not None and arm_info.get("gif"):
        files["gif"] = Path(arm_info["gif"])
    outcome = "success" if success else f"failure ({reason})"
    fig = scene_figure(obs.depth[0], frame.rgb, K=intr.K, T_world_camera=T_world_camera,
                       grasps=T_grasps, scores=scores, sample_positions=sample_world,
                       title=f"{scene} seed {seed}, {dof}-DoF plan: {outcome}")
    _zoom_to_workspace(fig, obs.depth[0], intr.K, T_world_camera, obs.T_world_workspace)
    save_figure(fig, files["scene"])
    sampler_name = "IMH" if result_plan.imh is not None else "HMC"
    if samples is not None:
        files["posterior"] = out_dir / "posterior.png"
        posterior_figure(samples, "r3s1" if dof == 4 else "r3s3",
                         title=f"Grasp posterior ({len(samples)} {sampler_name} samples)", path=files["posterior"])
    record.save(files["record"])

    result: dict[str, Any] = {
        "scene": scene,
        "seed": seed,
        "scene_seed": sseed,
        "objects": object_set.name,
        "n_objects": len(record.objects),
        "noise": noise,
        "noise_seed": demo_noise_seed(sseed) if noise == "dex" else None,
        "dof": dof,
        "plan_seed": plan_seed,
        "plan_options": {k: v for k, v in options.items() if isinstance(v, (int, float, str, bool))},
        "n_posterior_samples": 0 if samples is None else len(samples),
        "posterior_sampler": None if samples is None else sampler_name.lower(),
        "effective_sample_size": None if samples is None else _finite_or_none(result_plan.effective_sample_size),
        "sampler_acceptance": None if result_plan.sampler is None else float(result_plan.sampler.overall_acceptance),
        "success": success,
        "outcome": "success" if success else "failure",
        "reason": reason,
        "object": touched,
        "timing": {k: float(v) for k, v in result_plan.timing.items()},
        "execute_s": execute_s,
        **_grasp_fields(best, result_plan.success_rate.prior_mean),
        **({} if arm_info is None else {"arm": arm_info}),
        "model": provenance,
        "renderer": frame.renderer,
        "bayesgrasp_version": __version__,
        "files": {k: str(v) for k, v in files.items()},
    }
    files["result"].write_text(json.dumps(result, indent=2) + "\n")
    return result


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _grasp_fields(best: Any, p_scene: float) -> dict[str, Any]:
    """result.json's fields of the executed grasp (None when the arm reached none)."""
    import torch

    if best is None:
        return {"p_success": None, "p_success_spread": None, "p_success_scene": _finite_or_none(p_scene),
                "log_posterior": None,
                "log_ratio": None, "width": None, "pose": None, "h": None}
    return {
        "p_success": _finite_or_none(best.success_probability),
        "p_success_spread": _finite_or_none(getattr(best, "success_probability_spread", float("nan"))),
        "p_success_scene": _finite_or_none(p_scene),
        "log_posterior": _finite_or_none(best.log_posterior),
        "log_ratio": _finite_or_none(best.log_ratio),
        "width": float(best.width),
        "pose": {
            "frame": "world",
            "position": [float(v) for v in best.position],
            "quat_xyzw": [float(v) for v in best.quat_xyzw],
            "T_world_grasp": [[float(v) for v in row] for row in best.T_world_grasp],
        },
        "h": [float(v) for v in best.h.detach().to(torch.float64)],
    }


def _execute_with_arm(world: Any, obs: Any, net: Any, arm: str, gif: bool, out_dir: Path, plan_seed: int,
                      n_samples: int, options: Mapping[str, Any], finger_force: float,
                      say: Callable[[str], None]) -> tuple:
    """Plan grasps the arm reaches and execute the first through it; optionally film it."""
    from bayesgrasp.planning import plan
    from bayesgrasp.planning.motion import MotionPlanner
    from bayesgrasp.sim.arm import Arm, get_arm
    from bayesgrasp.sim.arm_grasp import execute_grasp
    from bayesgrasp.sim.gripper import PandaHand

    planner = MotionPlanner(Arm(world, get_arm(arm), PandaHand()))
    result_plan = plan(obs, net, generator=plan_seed, n_posterior_samples=n_samples, arm=planner, **options)
    log = result_plan.reachability
    info: dict[str, Any] = {"name": arm, "motion_planning_s": float(log.planning_time_s),
                            "skipped_unreachable": list(log.skipped_unreachable), "replans": log.n_replans,
                            "gif": None}
    if result_plan.motion is None:
        failures = [f for _, f in log.tried if f is not None]
        reason = "no_path" if any(f.reason == "no_path" for f in failures) else "unreachable"
        say(f"execute: the {arm} arm reaches none of the planned grasps ({reason})")
        return result_plan, None, False, reason, None, 0.0, info
    motion = result_plan.motion
    say(f"execute: the {arm} arm (motion planned in {log.planning_time_s:.2f} s)")
    recorder = None
    if gif:
        from bayesgrasp.viz.arm_frames import FrameRecorder

        recorder = FrameRecorder(world)
        recorder.snapshot()
    t = time.perf_counter()
    out = execute_grasp(planner.arm, motion.transit, motion.approach, motion.retreat,
                        cartesian_step=planner.config.cartesian_step, finger_force=finger_force, on_step=recorder)
    execute_s = time.perf_counter() - t
    success = bool(out.label) and out.object_id in world.bodies
    reason = out.reason if success or out.reason != "success" else "object_not_held"
    info.update(motion_time_s=float(out.motion_time_s), path_time_s=float(motion.path_time_s),
                transit_waypoints=int(len(motion.transit)))
    if recorder is not None:
        from bayesgrasp.viz.arm_frames import save_gif

        recorder.snapshot()
        say(f"film: {len(recorder.frames)} frames -> arm.gif")
        info["gif"] = str(save_gif(recorder.frames, out_dir / "arm.gif", fps=20.0))
    return result_plan, result_plan.best, success, reason, out.object_id, execute_s, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="plan and execute one grasp in a simulated scene; save pictures of the plan and posterior",
        description="Build a seeded clutter scene (the benchmark's), render GIGA's side view, plan a grasp by "
        "Bayesian inference with a trained grasp model, execute it in PyBullet and report the outcome and "
        "planning time; writes OUT/scene.png, OUT/posterior.png and OUT/result.json. "
        "Example: bayesgrasp demo --scene packed --seed 0 --dof 6 --out demo_out",
    )
    p.add_argument("--scene", choices=SCENES, default="packed", help="scene kind (default packed)")
    p.add_argument("--seed", type=int, default=0, help="benchmark seed: the scene is its round 0 (default 0)")
    p.add_argument("--dof", type=int, choices=(4, 6), default=6,
                   help="6 (any orientation, default) or 4 (top-down grasps)")
    p.add_argument("--model", default=None,
                   help="GraspModel checkpoint stem (STEM.pt + STEM.json); default: the shipped model of --dof")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--samples", type=int, default=200, help="posterior samples (default 200; 0 = none)")
    p.add_argument("--sampler", choices=("imh", "hmc"), default="imh",
                   help="posterior sampler: independence Metropolis-Hastings around the optimised grasps "
                        "(default, exact and batched) or geodesic HMC (the seed's)")
    p.add_argument("--noise", choices=("none", "dex"), default="dex", help="depth noise (default dex)")
    p.add_argument("--objects", default="random_urdfs_test",
                   help="object set or folder (default random_urdfs_test, the held-out set)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--plan-seed", type=int, default=0, help="planner seed (default 0)")
    p.add_argument("--arm", choices=("panda", "ur5"), default=None,
                   help="plan grasps this arm reaches and execute through it (IK, OMPL path, position control)")
    p.add_argument("--gif", action="store_true", help="--arm: film the execution into OUT/arm.gif")
    # Advanced / testing: extra keyword arguments of bayesgrasp.planning.plan as a JSON object.
    p.add_argument("--plan-options", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from bayesgrasp.cli._common import json_object, output_dir

    output_dir(args.out)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.samples < 0:
        raise ValueError(f"--samples must be >= 0, got {args.samples}")
    if args.seed < 0 or args.plan_seed < 0:
        raise ValueError("--seed and --plan-seed must be >= 0")
    options = json_object(args.plan_options, "--plan-options")
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    r = run_demo(scene=args.scene, seed=args.seed, dof=args.dof, model=args.model, out=args.out,
                 n_samples=args.samples, noise=args.noise, objects=args.objects, plan_seed=args.plan_seed,
                 plan_options={"posterior_sampler": args.sampler, **options}, progress=progress, arm=args.arm,
                 gif=args.gif)
    timing = r["timing"]
    stages = ", ".join(f"{k} {v:.2f}" for k, v in timing.items() if k != "total")
    p = "n/a" if r["p_success"] is None else f"{r['p_success']:.3f}"
    print(f"{r['scene']} scene, seed {r['seed']}: {r['n_objects']} objects; {r['dof']}-DoF model "
          f"{r['model']['path']}")
    print(f"outcome: {'SUCCESS' if r['success'] else 'FAILURE'} ({r['reason']}"
          f"{', object ' + r['object'] if r['object'] else ''})")
    print(f"planning time: {timing['total']:.2f} s ({stages}); execution {r['execute_s']:.2f} s")
    spread = r.get("p_success_spread")
    scene = r.get("p_success_scene")
    print(f"estimated p(S=1 | h, obs) = {p}"
          + ("" if spread is None else f" (+- {spread:.3f} over the ensemble's members)")
          + ("" if scene is None else f"; the scene's p(S=1 | obs) = {scene:.3f}"))
    if r["pose"] is not None:
        pos, q = r["pose"]["position"], r["pose"]["quat_xyzw"]
        print(f"grasp (world frame): position ({pos[0]:.4f}, {pos[1]:.4f}, {pos[2]:.4f}) m, "
              f"quat_xyzw ({q[0]:.4f}, {q[1]:.4f}, {q[2]:.4f}, {q[3]:.4f})")
    if r.get("arm") is not None:
        a = r["arm"]
        print(f"arm {a['name']}: motion planning {a['motion_planning_s']:.2f} s, {a['replans']} replans, "
              f"{len(a['skipped_unreachable'])} grasps out of reach"
              + (f"; motion {a['motion_time_s']:.2f} s simulated" if "motion_time_s" in a else ""))
    for key in ("scene", "posterior", "result", "record", "gif"):
        if key in r["files"]:
            print(f"wrote {r['files'][key]}")
    if r["n_posterior_samples"]:
        ess = r["effective_sample_size"]
        print(f"posterior samples: {r['n_posterior_samples']} by {r['posterior_sampler'].upper()}, "
              f"acceptance {r['sampler_acceptance']:.2f}, effective sample size "
              f"{'n/a' if ess is None else f'{ess:.0f}'} (smallest over the coordinates)")
    if "posterior" not in r["files"]:
        print("no posterior.png (--samples 0)")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
