"""Property-based fuzz of the public entry points (Hypothesis).

Every entry point fed a malformed input must either refuse it with a clear
``ValueError`` / ``TypeError`` (or a documented subclass: EmptyObservationError,
CheckpointError, URDFError, MeshError; FileNotFoundError for missing paths) whose
message is not empty, or return a valid result.  Never an unrelated exception
(IndexError, KeyError, AttributeError, RuntimeError from torch, pybullet.error,
numpy's LinAlgError...) and never a silent result outside the workspace.

Covered:

- :meth:`Observation.from_depth` (+ :meth:`Observation.point_cloud` on what it accepts):
  shapes, dtypes (float16/32/64, ints, uint16, bool, object, complex), millimetre
  magnitudes, NaN / inf / negative / empty images, torch tensors and lists, bad K
  and camera poses, units;
- :func:`plan` with the shipped 4-DoF model on ray-cast depth scenes (random boxes,
  cameras, workspace poses, depth-scale noise, dropouts) and on point clouds
  (mutated dtypes, units, frames, shapes, NaN, degenerate clouds); the grasps must
  be finite, unit-quaternion, with probabilities in [0, 1], the grasp point in
  the prior box and the TCP within 6 cm of the workspace cube;
- :func:`bayesgrasp.nre.checkpoint.load` / :func:`bayesgrasp.models.load_grasp_model`
  on mutated checkpoints in tmp dirs (wrong types, missing keys, huge / negative /
  NaN numbers, unknown classes and modules, truncated and junk files), with and
  without a recomputed checksum;
- :func:`bayesgrasp.sim.objects.get_object_set` on names, non-strings, files,
  missing paths, empty folders and folders of junk files.

The default run uses small ``max_examples`` (deterministic: ``derandomize=True``);
the ``slow`` variants run more examples.  Regression tests of the bugs the fuzz
found are the plain tests at the end.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bayesgrasp import models
from bayesgrasp.nre import checkpoint
from bayesgrasp.nre.checkpoint import CheckpointError, content_checksum
from bayesgrasp.perception.depth import Box, Plane, look_at, raycast_depth
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW
from bayesgrasp.planning.observation import EmptyObservationError, Observation
from bayesgrasp.planning.planner import plan

FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    print_blob=False,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
CHEAP = settings(FUZZ, max_examples=40)
PLAN = settings(FUZZ, max_examples=8)
SLOW = settings(FUZZ, max_examples=300)

WORKSPACE = 0.30
#: The TCP may lie up to the fingertip offset (5 cm) from the prior box; 6 cm of margin.
TCP_MARGIN = 0.06
PLAN_OPTIONS = dict(n_prior=48, k=3, steps=4, n_alternatives=3)

W, H = 48, 36
K_SMALL = np.array([[80.0, 0.0, (W - 1) / 2], [0.0, 80.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
CENTRE = (0.15, 0.15, 0.05)


# --------------------------------------------------------------------------- outcome checks


def _unrelated(err: BaseException) -> bool:
    """ValueError subclasses that are not the library's refusals."""
    return isinstance(err, (np.linalg.LinAlgError, json.JSONDecodeError, UnicodeError))


def refused_or(call, *, allowed=(ValueError, TypeError)):
    """``call()``'s result, or None when it raised a clear ``allowed`` error (anything else fails the test)."""
    try:
        return call()
    except allowed as err:
        if _unrelated(err):
            raise AssertionError(f"unrelated {type(err).__name__} leaked: {err}") from err
        assert str(err).strip(), f"{type(err).__name__} with an empty message"
        return None


def check_observation(obs: Observation) -> None:
    assert obs.depth.dtype == np.float32 and obs.depth.ndim == 3
    v = obs.depth.shape[0]
    assert obs.K.shape == (v, 3, 3) and obs.T_world_camera.shape == (v, 4, 4)
    d = obs.depth[np.isfinite(obs.depth)]
    assert d.size > 0 and (d > 0).all() and float(np.median(d)) <= 20.0


def check_cloud(P: np.ndarray, n: int) -> None:
    assert P.shape == (n, 3) and P.dtype == np.float32 and np.isfinite(P).all()
    assert (P >= np.array(CROP_LOW) - 1e-4).all() and (P <= np.array(CROP_HIGH) + 1e-4).all(), (P.min(0), P.max(0))


def check_plan(result, model, T_world_workspace: np.ndarray = np.eye(4)) -> None:
    assert 1 <= len(result.grasps) <= PLAN_OPTIONS["n_alternatives"]
    T_ws_w = np.linalg.inv(T_world_workspace)
    lo, hi = np.array(model.prior_low), np.array(model.prior_high)
    for g in result.grasps:
        for value in (g.T_world_grasp, g.position, g.quat_xyzw, g.h.numpy()):
            assert np.isfinite(value).all()
        assert math.isfinite(g.log_posterior) and math.isfinite(g.log_ratio) and math.isfinite(g.log_prior)
        assert 0.0 <= g.success_probability <= 1.0, g.success_probability
        assert abs(float(np.linalg.norm(g.quat_xyzw)) - 1.0) < 1e-6
        R = g.T_world_grasp[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        assert np.allclose(g.position, g.T_world_grasp[:3, 3])
        assert g.width == pytest.approx(model.max_opening) and g.width > 0
        T_ws = T_ws_w @ g.T_world_grasp  # the grasp in the workspace frame
        p = T_ws[:3, 3]
        assert (p >= -TCP_MARGIN).all() and (p <= WORKSPACE + TCP_MARGIN).all(), p
        tip = p + model.fingertip_offset * T_ws[:3, 2]  # the prior's point: inside the prior box
        assert (tip >= lo - 1e-3).all() and (tip <= hi + 1e-3).all(), tip


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model4():
    return models.load_default_grasp_model(4)


def _scene(boxes, eye, target=CENTRE, K=K_SMALL, w=W, h=H, up=(0.0, 0.0, 1.0)):
    T = look_at(eye, target, up)
    depth, _ = raycast_depth([Plane(), *boxes], K, T, w, h)
    return depth, T


BOX = Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))
GOOD_DEPTH, GOOD_T = _scene([BOX], (0.15, -0.15, 0.45))


def _good_cloud() -> np.ndarray:
    return Observation.from_depth(GOOD_DEPTH, K_SMALL, GOOD_T).point_cloud(512, rng=0).astype(np.float64)


GOOD_CLOUD = _good_cloud()


# --------------------------------------------------------------------------- strategies

DTYPES = ["float16", "float32", "float64", "int32", "int64", "uint16", "uint8", "bool", "complex64", "complex128",
          "object"]
SPECIAL = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), -1.0, 1e-12, 1e30, 65535.0, 1e308]


def _cast(a: np.ndarray, dtype: str) -> np.ndarray:
    with np.errstate(all="ignore"):
        if dtype == "object":
            return a.astype(object)
        if np.issubdtype(np.dtype(dtype), np.integer):
            return np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0).clip(-1e9, 1e9).astype(dtype)
        return a.astype(dtype)


@st.composite
def depth_inputs(draw):
    """(depth, K, T, units, T_world_workspace) built from a good view by a chain of mutations."""
    d = GOOD_DEPTH.astype(np.float64).copy()
    K, T = K_SMALL.copy(), GOOD_T.copy()
    units = "m"
    for op in draw(st.lists(st.sampled_from(
            ["mm", "scale", "special", "constant", "empty", "batch", "transpose", "ndim", "list", "torch",
             "grad", "dtype", "units", "K", "T", "T_ws", "pylist"]), max_size=4)):
        if not isinstance(d, np.ndarray) and op not in ("units", "K", "T"):
            continue  # d is a list or tensor now: only the other arguments change
        if op == "mm":
            d, units = d * 1000.0, draw(st.sampled_from(["m", "mm"]))
        elif op == "scale":
            d = d * draw(st.sampled_from([1e-3, 0.5, 2.0, 30.0, -1.0, 1e6]))
        elif op == "special" and isinstance(d, np.ndarray) and d.size:
            frac = draw(st.sampled_from([0.01, 0.3, 0.999, 1.0]))
            idx = np.random.default_rng(draw(st.integers(0, 9))).random(d.shape) < frac
            d = d.astype(np.float64)
            d[idx] = draw(st.sampled_from(SPECIAL))
        elif op == "constant":
            d = np.full(draw(st.sampled_from([(H, W), (1, 1), (2, H, W)])), draw(st.sampled_from(SPECIAL + [0.5])))
        elif op == "empty":
            d = np.zeros(draw(st.sampled_from([(0, W), (H, 0), (0, 0, 0), (0,), ()])))
        elif op == "batch" and isinstance(d, np.ndarray):
            d = np.stack([d] * draw(st.integers(1, 3)))
        elif op == "transpose" and isinstance(d, np.ndarray):
            d = d.T
        elif op == "ndim" and isinstance(d, np.ndarray):
            d = d.reshape(-1) if draw(st.booleans()) else d[None, None]
        elif op == "list" and isinstance(d, np.ndarray) and d.ndim >= 2:
            d = [d, d[: max(1, d.shape[0] // 2)]] if draw(st.booleans()) else [d, d]
        elif op == "pylist" and isinstance(d, np.ndarray):
            d = d.tolist()
        elif op == "torch" and isinstance(d, np.ndarray) and d.dtype != object:
            d = torch.from_numpy(np.ascontiguousarray(d))
        elif op == "grad" and isinstance(d, np.ndarray) and np.issubdtype(d.dtype, np.floating):
            d = torch.tensor(d, dtype=torch.float32, requires_grad=True)
        elif op == "dtype" and isinstance(d, np.ndarray):
            d = _cast(d, draw(st.sampled_from(DTYPES)))
        elif op == "units":
            units = draw(st.sampled_from(["m", "mm", "cm", "", None, 1]))
        elif op == "K" and isinstance(K, np.ndarray) and K.dtype.kind == "f":
            kind = draw(st.sampled_from(["nan", "zero_f", "neg_f", "shape", "row", "dtype", "list", "batch", "skew10"]))
            if kind == "nan":
                K = K.copy(); K[0, 2] = np.nan  # noqa: E702
            elif kind == "zero_f":
                K = K.copy(); K[0, 0] = 0.0  # noqa: E702
            elif kind == "neg_f":
                K = K.copy(); K[1, 1] = -80.0  # noqa: E702
            elif kind == "shape":
                K = K[:2]
            elif kind == "row":
                K = K.copy(); K[2] = (0.0, 0.0, 2.0)  # noqa: E702
            elif kind == "dtype":
                K = _cast(K, draw(st.sampled_from(DTYPES)))
            elif kind == "list":
                K = K.tolist()
            elif kind == "batch":
                K = np.stack([K] * draw(st.integers(1, 3)))
            else:
                K = K.copy(); K[1, 0] = 10.0  # noqa: E702
        elif op == "T" and isinstance(T, np.ndarray) and T.dtype.kind == "f":
            kind = draw(st.sampled_from(["nan", "scale", "mirror", "shape", "row", "dtype", "batch", "none"]))
            if kind == "nan":
                T = T.copy(); T[0, 3] = np.inf  # noqa: E702
            elif kind == "scale":
                T = T.copy(); T[:3, :3] *= 2.0  # noqa: E702
            elif kind == "mirror":
                T = T.copy(); T[:3, 0] *= -1.0  # noqa: E702
            elif kind == "shape":
                T = T[:3]
            elif kind == "row":
                T = T.copy(); T[3, 3] = 2.0  # noqa: E702
            elif kind == "dtype":
                T = _cast(T, draw(st.sampled_from(DTYPES)))
            elif kind == "batch":
                T = np.stack([T] * draw(st.integers(1, 3)))
            else:
                T = None
    T_ws = draw(st.sampled_from([None, np.eye(4), np.eye(3), np.full((4, 4), np.nan), np.diag([1.0, 1.0, -1.0, 1.0])]))
    return d, K, T, units, T_ws


def _rigid(yaw: float, t) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


@st.composite
def scenes(draw):
    """A ray-cast view of 0-3 boxes (anywhere near the workspace), a random camera and workspace pose."""
    boxes = []
    for _ in range(draw(st.integers(0, 3))):
        ext = [draw(st.floats(0.004, 0.12)) for _ in range(3)]
        x, y = draw(st.floats(-0.1, 0.4)), draw(st.floats(-0.1, 0.4))
        boxes.append(Box((x, y, 0.05 + ext[2] / 2), tuple(ext), draw(st.floats(0.0, 3.1))))
    r = draw(st.floats(0.25, 1.5))
    azim, elev = draw(st.floats(0.0, 2 * math.pi)), draw(st.floats(-0.5, 1.45))
    target = np.array(CENTRE) + np.array([draw(st.floats(-0.15, 0.15)) for _ in range(2)] + [0.0])
    eye = target + r * np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    f = draw(st.sampled_from([30.0, 80.0, 200.0]))
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    depth, T = _scene(boxes, eye, tuple(target), K)
    k = draw(st.sampled_from([1.0, 1.0, 0.97, 1.04, 1.3]))  # dex-like depth-scale error, and a too-large one
    depth = depth * k
    drop = draw(st.sampled_from([0.0, 0.0, 0.2, 0.9]))
    if drop:
        depth[np.random.default_rng(draw(st.integers(0, 9))).random(depth.shape) < drop] = np.nan
    T_ww = _rigid(draw(st.floats(-math.pi, math.pi)), [draw(st.floats(-1.0, 1.0)) for _ in range(3)]) \
        if draw(st.booleans()) else np.eye(4)
    return depth, K, T_ww @ T, T_ww


@st.composite
def clouds(draw):
    """A point cloud given to plan in place of an observation: the good cloud after mutations."""
    P: object = GOOD_CLOUD.copy()
    for op in draw(st.lists(st.sampled_from(
            ["mm", "shift", "far", "special", "subset", "one", "same", "flat", "dtype", "transpose", "torch",
             "grad", "list", "empty", "bits"]), max_size=3)):
        if not isinstance(P, np.ndarray):
            break
        if op == "mm" and P.ndim == 2 and P.dtype.kind == "f":
            P = P * 1000.0
        elif op in ("mm", "shift", "far", "special", "subset", "one", "same", "flat", "bits") and \
                (P.ndim != 2 or P.shape[1] != 3 or P.dtype.kind not in "f"):
            continue  # those mutate an (N, 3) float cloud only
        elif op == "shift":
            P = P + np.array([draw(st.sampled_from([-0.12, -0.05, 0.08, 0.2])), 0.0, 0.0])
        elif op == "far":
            P = P + np.array([0.0, 0.0, draw(st.sampled_from([-1.0, 3.0, 1e6]))])
        elif op == "special" and P.size and np.issubdtype(P.dtype, np.floating):
            P = P.copy()
            P[draw(st.integers(0, P.shape[0] - 1)) if P.ndim else ...] = draw(st.sampled_from(SPECIAL[2:5]))
        elif op == "subset" and P.ndim == 2:
            P = P[: draw(st.sampled_from([1, 2, 5, 12, 40]))]
        elif op == "one" and P.ndim == 2 and len(P):
            P = P[:1]
        elif op == "same" and P.ndim == 2 and len(P):
            P = np.repeat(P[:1], len(P), axis=0)
        elif op == "flat" and P.ndim == 2:
            P = P.copy(); P[:, 2] = draw(st.sampled_from([0.05, 0.051, 0.0]))  # noqa: E702
        elif op == "dtype":
            P = _cast(P, draw(st.sampled_from(DTYPES)))
        elif op == "transpose":
            P = P.T
        elif op == "torch" and P.dtype != object:
            P = torch.from_numpy(np.ascontiguousarray(P))
        elif op == "grad" and np.issubdtype(P.dtype, np.floating):
            P = torch.tensor(P, dtype=torch.float32, requires_grad=True)
        elif op == "list":
            P = P.tolist()
        elif op == "empty":
            P = np.zeros(draw(st.sampled_from([(0, 3), (0,), (3,), (), (5, 2), (2, 3, 3)])))
        elif op == "bits" and np.issubdtype(P.dtype, np.floating) and P.size:
            P = P.copy(); P.flat[draw(st.integers(0, P.size - 1))] = draw(st.sampled_from([1e-30, 50.0, -50.0]))  # noqa: E702
    return P


# --------------------------------------------------------------------------- Observation.from_depth


def _from_depth_case(args) -> None:
    d, K, T, units, T_ws = args
    obs = refused_or(lambda: Observation.from_depth(d, K, T, units=units, T_world_workspace=T_ws))
    if obs is None:
        return
    check_observation(obs)
    for name, value in (("K", K), ("T_world_camera", T)):
        kind = (value.dtype.kind if isinstance(value, np.ndarray) else "f")
        assert kind not in "bcO", f"{name} of dtype {value.dtype} was accepted"
    P = refused_or(lambda: obs.point_cloud(256, rng=0))
    if P is not None:
        check_cloud(P, 256)


@CHEAP
@given(depth_inputs())
def test_fuzz_from_depth(args):
    _from_depth_case(args)


@pytest.mark.slow
@SLOW
@given(depth_inputs())
def test_fuzz_from_depth_slow(args):
    _from_depth_case(args)


@CHEAP
@given(st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=5), st.binary(max_size=5),
                 st.lists(st.floats(), max_size=4), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2)))
def test_fuzz_from_depth_non_arrays(junk):
    """Junk in every argument position is refused, never crashed on."""
    for args in ((junk, K_SMALL, GOOD_T), (GOOD_DEPTH, junk, GOOD_T), (GOOD_DEPTH, K_SMALL, junk)):
        assert refused_or(lambda: Observation.from_depth(*args)) is None
    assert refused_or(lambda: Observation.from_depth(GOOD_DEPTH, K_SMALL, GOOD_T, T_world_workspace=junk)) is None \
        or junk is None


# --------------------------------------------------------------------------- plan


def _plan_scene_case(model, case) -> None:
    depth, K, T, T_ww = case
    obs = refused_or(lambda: Observation.from_depth(depth, K, T, T_world_workspace=T_ww))
    if obs is None:
        return
    result = refused_or(lambda: plan(obs, model, generator=0, **PLAN_OPTIONS))
    if result is not None:
        check_plan(result, model, T_ww)


@PLAN
@given(scenes())
def test_fuzz_plan_on_depth_scenes(model4, case):
    _plan_scene_case(model4, case)


@pytest.mark.slow
@settings(FUZZ, max_examples=60)
@given(scenes())
def test_fuzz_plan_on_depth_scenes_slow(model4, case):
    _plan_scene_case(model4, case)


def _plan_cloud_case(model, P) -> None:
    result = refused_or(lambda: plan(P, model, generator=0, **PLAN_OPTIONS))
    if result is not None:
        assert not isinstance(P, (list, tuple)) and not (isinstance(P, np.ndarray) and P.dtype.kind in "biucOV")
        check_plan(result, model)


@settings(FUZZ, max_examples=12)
@given(clouds())
def test_fuzz_plan_on_point_clouds(model4, P):
    _plan_cloud_case(model4, P)


@pytest.mark.slow
@settings(FUZZ, max_examples=80)
@given(clouds())
def test_fuzz_plan_on_point_clouds_slow(model4, P):
    _plan_cloud_case(model4, P)


@CHEAP
@given(st.fixed_dictionaries({}, optional={
    "n_prior": st.sampled_from([0, -1, 1, 2.5, True, "8", None, 10**12]),
    "k": st.sampled_from([0, -3, 1, 100, 2.0, None]),
    "steps": st.sampled_from([-1, 0, 1, 1.5, "2"]),
    "n_alternatives": st.sampled_from([0, 1, -1, 1.0]),
    "method": st.sampled_from(["adam", "gd", "cg", "bogus", None, 3]),
    "min_separation": st.sampled_from([(0.01, 0.2), (float("nan"), 0.2), (-1.0, -1.0), (0.01,), "ab", None]),
    "objective": st.sampled_from(["posterior", "ratio", "map", None]),
    "n_posterior_samples": st.sampled_from([0, -1, 2, 1.5]),
    "n_success_samples": st.sampled_from([None, 0, 1, 3, -5]),
    "generator": st.sampled_from([0, -1, 2**70, 1.5, "seed", None, torch.Generator().manual_seed(1)]),
    "prior_sampler": st.sampled_from(["rejection", "hmc", "bogus", None]),
}))
def test_fuzz_plan_options(model4, options):
    """plan's options on a valid small cloud: refused clearly or a valid plan."""
    opts = dict(n_prior=16, k=2, steps=2, n_alternatives=2)
    opts.update(options)
    generator = opts.pop("generator", 0)
    if opts.get("n_prior") == 10**12 or opts.get("n_posterior_samples", 0) not in (0, -1, 1.5):
        opts["n_prior"] = 16  # keep the run small: a huge valid n_prior only costs time
    if isinstance(opts.get("n_posterior_samples"), int) and opts["n_posterior_samples"] > 0:
        opts.update(hmc_burn_in=2, hmc_leapfrog=2)
    result = refused_or(lambda: plan(GOOD_CLOUD, model4, generator=generator, **opts))
    if result is not None:
        assert 1 <= len(result.grasps) <= opts["n_alternatives"]
        for g in result.grasps:
            assert np.isfinite(g.T_world_grasp).all() and 0.0 <= g.success_probability <= 1.0
            assert (g.position >= -TCP_MARGIN).all() and (g.position <= WORKSPACE + TCP_MARGIN).all()


@CHEAP
@given(st.fixed_dictionaries({}, optional={
    "n_cells": st.sampled_from([0, -1, 1, 8, 2.5, True, "8", None, 10**6]),
    "k": st.sampled_from([0, -3, 1, 2, 17, 2.0, None]),
    "steps": st.sampled_from([-1, 0, 1, 1.5, "2"]),
    "n_alternatives": st.sampled_from([0, 1, -1, 1.0]),
    "method": st.sampled_from(["adam", "gd", "cg", "bogus", None]),
    "n_success_samples": st.sampled_from([0, 1, 3, -5, None]),
    "objective": st.sampled_from(["posterior", None]),
    "generator": st.sampled_from([0, -1, 1.5, "seed", None, torch.Generator().manual_seed(1)]),
}))
def test_fuzz_plan_amortised_options(model4, amortised4, options):
    """plan(..., amortised=) options on a valid small cloud: refused clearly or a valid plan."""
    opts = dict(n_cells=8, k=2, steps=1, n_alternatives=2)
    opts.update(options)
    generator = opts.pop("generator", 0)
    result = refused_or(lambda: plan(GOOD_CLOUD, model4, generator=generator, amortised=amortised4, **opts))
    if result is not None:
        assert 1 <= len(result.grasps) <= opts["n_alternatives"]
        for g in result.grasps:
            assert np.isfinite(g.T_world_grasp).all() and 0.0 <= g.success_probability <= 1.0
            assert (g.position >= -TCP_MARGIN).all() and (g.position <= WORKSPACE + TCP_MARGIN).all()


@pytest.fixture(scope="module")
def amortised4():
    return models.load_amortised_head("amortised4_r9")


# --------------------------------------------------------------------------- checkpoints


def _tiny_grasp_model():
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.planning.posterior import GraspModel

    occ = ConvOccupancyNetwork(feature_dim=4, resolution=8, hidden=4, unet_channels=(4, 4), decoder_hidden=4,
                               init_seed=0)
    ratio = grasp_ratio_ensemble(4, 2, seed=0, feature_dim=4, resolution=8, reduced_dim=2, hidden=(8,))
    return GraspModel(occ, ratio, 4, n_points=64)


@pytest.fixture(scope="module")
def checkpoint_sources(tmp_path_factory):
    """{"tiny": stem, "shipped": stem} of two good GraspModel checkpoints in a tmp folder."""
    root = tmp_path_factory.mktemp("ckpt_sources")
    tiny = root / "tiny"
    checkpoint.save(_tiny_grasp_model(), tiny)
    shipped = root / "shipped"
    for ext in (".pt", ".json"):
        shutil.copy(models.default_grasp_stem(4).with_name("grasp4_r9" + ext), shipped.with_name("shipped" + ext))
    return {"tiny": tiny, "shipped": shipped}


BAD_VALUES = [None, True, False, "", "x", 0, -1, 1, 3, 10**9, 2**63, -(10**9), 0.5, -0.5, 1e308, -1e308,
              float("nan"), float("inf"), -float("inf"), [], {}, [1, 2], [0.1, "a", None], {"class": "X"},
              {"class": "GraspModel", "config": {}}, [10**9, 10**9]]
BAD_CLASSES = ["UnknownNet", "", "os.system", "builtins:eval", "Posterior", "GraspModel ", "graspmodel",
               "RatioEnsemble", "ConvOccupancyNetwork", "UNetSegmenter", "AngleS1"]
BAD_MODULES = ["os", "builtins", "bayesgrasp.nre.checkpoint", "bayesgrasp.planning.posterior", "", "..", None, 7]


def _paths_of(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k in sorted(node):
            yield from _paths_of(node[k], (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths_of(v, (*prefix, i))


def _set(root, path, value, delete=False):
    node = root
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value


@st.composite
def checkpoint_mutations(draw):
    """(source, mutate(meta, text) -> text or bytes) describing one mutated JSON."""
    source = draw(st.sampled_from(["tiny", "tiny", "tiny", "shipped"]))
    kind = draw(st.sampled_from(["value", "value", "delete", "class", "module", "rename", "raw", "top"]))
    recheck = draw(st.booleans())  # recompute the checksum (a hand-made JSON), else a tampered one
    choice = draw(st.integers(0, 10**6))
    value = draw(st.sampled_from(BAD_VALUES))
    cls, mod = draw(st.sampled_from(BAD_CLASSES)), draw(st.sampled_from(BAD_MODULES))
    raw = draw(st.sampled_from(["truncate", "empty", "junk", "latin1", "list", "null", "number", "nan"]))
    cut = draw(st.floats(0.0, 1.0))

    def mutate(meta: dict, text: str):
        meta = copy.deepcopy(meta)
        paths = [p for p in _paths_of(meta) if p and p[0] not in ("checksum", "checksum_parts")]
        if kind == "raw":
            if raw == "truncate":
                return text[: int(cut * len(text))]
            return {"empty": "", "junk": b"\x00\xff\xfe" * 10, "latin1": text.encode("utf-8").replace(b'"', b"\xe9", 1),
                    "list": "[1, 2]", "null": "null", "number": "1e999", "nan": "NaN"}[raw]
        if kind == "top":
            meta[draw_key(choice, ["format_version", "class", "module", "config", "sha256", "checksum"])] = value
        elif kind == "value":
            _set(meta, paths[choice % len(paths)], value)
        elif kind == "delete":
            _set(meta, paths[choice % len(paths)], None, delete=True)
        elif kind == "rename":
            path = paths[choice % len(paths)]
            parent = meta
            for key in path[:-1]:
                parent = parent[key]
            if isinstance(parent, dict):
                parent[str(path[-1]) + "_x"] = parent.pop(path[-1])
        else:
            targets = [p for p in paths if p[-1] == kind]
            target = targets[choice % len(targets)]
            _set(meta, target, cls if kind == "class" else mod)
        if recheck:
            meta["checksum"] = content_checksum(meta)
        return json.dumps(meta, indent=1)

    return source, mutate


def draw_key(i, keys):
    return keys[i % len(keys)]


def _checkpoint_case(sources, case, via_models: bool) -> None:
    source, mutate = case
    stem = sources[source]
    text = stem.with_name(stem.name + ".json").read_text()
    out = mutate(json.loads(text), text)
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "model"
        os.link(stem.with_name(stem.name + ".pt"), dst.with_name("model.pt"))
        target = dst.with_name("model.json")
        target.write_bytes(out) if isinstance(out, bytes) else target.write_text(out)
        if via_models:
            module = refused_or(lambda: models.load_grasp_model(4, dst))
        else:
            module = refused_or(lambda: checkpoint.load(dst))
    if module is not None:
        assert isinstance(module, torch.nn.Module)
        assert all(torch.isfinite(p).all() for p in module.state_dict().values() if p.is_floating_point())


@settings(FUZZ, max_examples=50)
@given(checkpoint_mutations(), st.booleans())
def test_fuzz_checkpoint_load(checkpoint_sources, case, via_models):
    _checkpoint_case(checkpoint_sources, case, via_models)


@pytest.mark.slow
@settings(FUZZ, max_examples=400)
@given(checkpoint_mutations(), st.booleans())
def test_fuzz_checkpoint_load_slow(checkpoint_sources, case, via_models):
    _checkpoint_case(checkpoint_sources, case, via_models)


@CHEAP
@given(st.one_of(st.none(), st.integers(), st.text(max_size=8), st.sampled_from(["", ".", "/", "..", "model.pt",
                                                                              "missing/x.json"])))
def test_fuzz_checkpoint_paths(path):
    """Missing or odd paths: FileNotFoundError (or a clear refusal), never anything else."""
    allowed = (ValueError, TypeError, FileNotFoundError, IsADirectoryError, NotADirectoryError)
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            assert refused_or(lambda: checkpoint.load(path), allowed=allowed) is None
            if path is not None:
                assert refused_or(lambda: models.load_grasp_model(4, path), allowed=allowed) is None
        finally:
            os.chdir(cwd)


# --------------------------------------------------------------------------- object sets

VALID_URDF = ('<?xml version="1.0"?>\n<robot name="b"><link name="l"><inertial><mass value="0.1"/>'
              '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
              '<collision><geometry><box size="0.03 0.03 0.03"/></geometry></collision></link></robot>\n')
CONTENTS = {
    "valid_urdf": VALID_URDF,
    "missing_mesh_urdf": VALID_URDF.replace('<box size="0.03 0.03 0.03"/>', '<mesh filename="nope.obj"/>'),
    "no_filename_urdf": VALID_URDF.replace('<box size="0.03 0.03 0.03"/>', "<mesh/>"),
    "not_robot": "<foo/>",
    "truncated_xml": VALID_URDF[:40],
    "empty": "",
    "binary": b"\x00\x01\xff\xfe\x80" * 20,
    "nan_obj": "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "bad_face_obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
    "no_face_obj": "v 0 0 0\nv 1 0 0\n",
    "text": "hello world\n",
    "json_scales": '{"a": 2.0, "b": -1}',
    "json_bad": "{not json",
    "json_list": "[1, 2]",
    "json_ok": '{"a": 0.5}',
}
NAMES = ["a.urdf", "b.obj", "c.stl", "scales.json", "d.txt", "E.URDF", "sub/f.urdf", "g.OBJ", "sub/deep/h.stl",
         ".hidden.urdf", "a_vhacd.obj"]


@st.composite
def object_specs(draw):
    """(kind, files) : a name / non-string, or a path to build in a tmp folder."""
    kind = draw(st.sampled_from(["name", "name", "junk_type", "file", "missing", "empty_dir", "folder", "folder"]))
    if kind == "name":
        return kind, draw(st.one_of(
            st.sampled_from(["", " ", ".", "..", "/", "~", "blocks ", "BLOCKS", "vgn_unknown", "random_urdfs",
                             "a\x00b", "vgn_packed_test", "blocks", "vgn_blocks"]),
            st.text(max_size=12)))
    if kind == "junk_type":
        return kind, draw(st.sampled_from([None, 0, 1.5, b"blocks", ["blocks"], {"a": 1}, object()]))
    files = draw(st.dictionaries(st.sampled_from(NAMES), st.sampled_from(sorted(CONTENTS)), max_size=4))
    return kind, files


def _object_set_case(spec) -> None:
    from bayesgrasp.sim.objects import ObjectSet, get_object_set

    kind, arg = spec
    allowed = (ValueError, TypeError, FileNotFoundError)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "objs"
        cache = Path(tmp) / "cache"
        if kind in ("name", "junk_type"):
            spec_arg = arg
        elif kind == "missing":
            spec_arg = str(root / "nowhere")
        elif kind == "empty_dir":
            root.mkdir()
            spec_arg = root
        else:
            root.mkdir()
            for name, content in arg.items():
                f = root / name
                f.parent.mkdir(parents=True, exist_ok=True)
                data = CONTENTS[content]
                f.write_bytes(data) if isinstance(data, bytes) else f.write_text(data)
            spec_arg = root
            if kind == "file":
                spec_arg = next((root / n for n in arg), root / "x.urdf")
                if not spec_arg.exists():
                    spec_arg.write_text(VALID_URDF)
        old = os.environ.get("BAYESGRASP_CACHE")
        os.environ["BAYESGRASP_CACHE"] = str(cache)
        cwd = os.getcwd()
        os.chdir(tmp)  # a name that is a relative path must not reach the caller's folder
        try:
            result = refused_or(lambda: get_object_set(spec_arg), allowed=allowed)
        finally:
            os.chdir(cwd)
            if old is None:
                os.environ.pop("BAYESGRASP_CACHE", None)
            else:
                os.environ["BAYESGRASP_CACHE"] = old
        if result is not None:
            assert isinstance(result, ObjectSet) and len(result) > 0
            for entry in result:
                assert entry.urdf.is_file() and math.isfinite(entry.scale) and entry.scale > 0
            if kind == "file" or kind == "missing" or kind == "empty_dir" or kind == "junk_type":
                raise AssertionError(f"get_object_set({spec_arg!r}) returned {result!r} for a {kind}")


@CHEAP
@given(object_specs())
def test_fuzz_get_object_set(spec):
    _object_set_case(spec)


@pytest.mark.slow
@SLOW
@given(object_specs())
def test_fuzz_get_object_set_slow(spec):
    _object_set_case(spec)


# --------------------------------------------------------------------------- regressions (bugs the fuzz found)


def test_from_depth_accepts_a_tensor_that_requires_grad():
    """Bug: np.asarray on such a tensor raised torch's RuntimeError; it is detached now."""
    d = torch.tensor(GOOD_DEPTH, requires_grad=True)
    obs = Observation.from_depth(d, K_SMALL, GOOD_T)
    assert np.array_equal(obs.depth[0], Observation.from_depth(GOOD_DEPTH, K_SMALL, GOOD_T).depth[0], equal_nan=True)
    assert Observation.from_depth([d], K_SMALL, [torch.from_numpy(GOOD_T)]).n_views == 1
    assert Observation(d, K_SMALL, GOOD_T).n_views == 1


def test_object_folder_with_a_binary_scales_json_is_refused_clearly(tmp_path):
    """Bug: a scales.json that is not UTF-8 leaked a UnicodeDecodeError."""
    from bayesgrasp.sim.objects import get_object_set

    (tmp_path / "a.urdf").write_text(VALID_URDF)
    (tmp_path / "scales.json").write_bytes(b"\x00\xff\xfe" * 5)
    with pytest.raises(ValueError, match="scales.json: not UTF-8") as info:
        get_object_set(tmp_path)
    assert not isinstance(info.value, UnicodeError)


@pytest.mark.parametrize("key, value", [("n_blocks", 10**6), ("decoder_blocks", 10**6), ("hidden", 10**9)])
def test_checkpoint_with_absurd_sizes_is_refused_at_once(checkpoint_sources, tmp_path, key, value):
    """Bug: a JSON edited to huge sizes (checksum recomputed) ran for minutes and then raised torch's
    RuntimeError (can't allocate memory); it is now refused by a meta-device probe before any allocation."""
    import time

    stem = checkpoint_sources["tiny"]
    meta = json.loads(stem.with_name("tiny.json").read_text())
    meta["config"]["occupancy"]["config"][key] = value
    meta["checksum"] = content_checksum(meta)
    shutil.copy(stem.with_name("tiny.pt"), tmp_path / "m.pt")
    (tmp_path / "m.json").write_text(json.dumps(meta))
    t = time.perf_counter()
    with pytest.raises(CheckpointError, match="m.json: its config builds more than|has shape"):
        checkpoint.load(tmp_path / "m")
    assert time.perf_counter() - t < 5.0


@pytest.mark.parametrize("dtype", [np.complex128, np.bool_])
def test_complex_or_boolean_intrinsics_and_poses_are_refused(dtype):
    """Bug: complex K / T lost their imaginary part silently (bool ones became 0/1 matrices)."""
    with pytest.raises(TypeError, match="K must hold real numbers"):
        Observation.from_depth(GOOD_DEPTH, K_SMALL.astype(dtype), GOOD_T)
    with pytest.raises(TypeError, match="T_world_camera must hold real numbers"):
        Observation.from_depth(GOOD_DEPTH, K_SMALL, GOOD_T.astype(dtype))
