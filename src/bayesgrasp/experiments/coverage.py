"""Posterior coverage on grasps against a brute-force posterior from the simulator (issue 15).

The problem.  One object (a block, ``box_25x100x40`` by default: 2.5 x 10 x
4 cm) rests at a fixed nominal pose in the middle of the table.  A grasp is a
top-down Panda grasp at a fixed height (the 4-DoF top-down family with z held
fixed), ``h = (x, y, yaw)`` with a uniform prior on a box around the object,
yaw in [-pi/2, pi/2) (the hand is symmetric under a half turn).  Each lift test
draws fresh nuisances, the project's scene latents
(:func:`bayesgrasp.sim.scenes.sample_latents`): the table pose (x, y ~ N(0,
8 mm), yaw ~ U(-5, 5) deg) which moves the object with it, the friction
(mu ~ U(1, 2) and its spinning friction) and the finger force ~ U(35, 40) N.
The observation is the outcome S alone, so the posterior p(h | S) is
p(S | h) p(h) / p(S), and the whole problem is small enough to simulate
densely.

Brute force.  The prior box is cut into a regular grid of cells; every cell
is simulated ``repeats`` times, each time at a grasp drawn uniformly inside
the cell and under fresh nuisances.  The cell frequencies estimate the cell
averages of p(S = 1 | h), so p(cell | S) is proportional to them (S = 1) or
to one minus them (S = 0): the true posterior, discretised, up to Monte Carlo
error.  The same rows are draws (h*, S) from the joint (each h* is uniform in
its cell and every cell has the same number: a stratified draw of the prior).

Learned.  An MLP ratio r(h, S) (:class:`~bayesgrasp.nre.estimators.RatioEstimator`,
features (x, y scaled to [-1, 1], cos 2 yaw, sin 2 yaw), S as a 0/1 input)
is trained on separate simulations (h ~ prior, fresh nuisances) with the NRE
loss, and once more, same net, same data, same seed, with the balanced NRE
loss (:class:`~bayesgrasp.nre.losses.BNRELoss`).  Its posterior on the grid
is p(h) r(h, S), the ratio averaged over 2 x 2 x 2 points per cell.

Coverage.  For every brute-force row (h*, S) the exact HPD rank of h*'s cell
under the learned grid posterior for S
(:func:`~bayesgrasp.inference.diagnostics.grid_hpd_ranks`) gives the expected
coverage curve; above the diagonal is conservative.  Total variation
between the grid posteriors is reported beside that between the brute-force
posteriors of the even and of the odd repeats (each from half the rows), a
Monte Carlo floor.

Stages (each resumable; its output kept in the study folder): ``fidelity``
(the fast lift test against the full one on prior grasps), ``grid`` (brute
force), ``train`` (NRE and BNRE simulations and training), ``evaluate``.
Every simulated row stores its seed; the row's grasp (within its cell or the
prior box) and its nuisances are drawn from that seed alone.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bayesgrasp.rng import numpy_rng

__all__ = [
    "BUDGETS",
    "STAGES",
    "CoverageConfig",
    "LiftSimulator",
    "budget_config",
    "brute_force_posterior",
    "grasp_features",
    "grid_cells",
    "run_coverage",
]

STAGES = ("fidelity", "grid", "train", "evaluate")
BUDGETS = ("tiny", "reduced")
#: Seed streams of the row seeds: stream = base + row index.
_STREAM = {"grid": 1_000_000_000, "train": 2_000_000_000, "fidelity": 3_000_000_000}
_RESULT_VERSION = 1

Progress = Callable[[str, int, int], None]
"""progress(stage, n_new, total): ``n_new`` more units of ``total`` done."""


@dataclass(frozen=True)
class CoverageConfig:
    """Settings of the coverage study.

    Attributes:
        budget: the preset's name (recorded).
        object_name: a block of :func:`bayesgrasp.sim.objects.blocks`.
        center: nominal (x, y) of the object and of the prior box, m (world frame).
        half_extent: prior box half sizes (x, y), m.
        grasp_z: height of the grasp frame (palm centre), m; the table top is at 0.05.
        grid: cells along (x, y, yaw).
        repeats: simulations per cell.
        n_train: simulations for the ratio (a ``val_fraction`` of them validate).
        val_fraction: share of the training simulations held out for validation.
        epochs, batch_size, lr, hidden: the ratio's training.
        lmbda: balancing weight of the BNRE loss.
        fast_lift: use :data:`~bayesgrasp.sim.lift.FAST_LIFT` (its agreement is the ``fidelity`` stage).
        n_fidelity: prior grasps simulated with both lift tests.
        train_seeds: training replicates per loss on the same simulations; replicate k
            seeds the network and the batch order with ``seed + k`` (replicate 0 is
            named ``nre`` / ``bnre``, the others ``nre_r<k>`` / ``bnre_r<k>``).  It may
            grow in a kept folder: more replicates add to the ones trained.
        chunk: rows per stored chunk (the unit of resumption).
        seed: master seed.
    """

    budget: str = "reduced"
    object_name: str = "box_25x100x40"
    center: tuple[float, float] = (0.15, 0.15)
    half_extent: tuple[float, float] = (0.04, 0.07)
    grasp_z: float = 0.11
    grid: tuple[int, int, int] = (16, 24, 12)
    repeats: int = 6
    n_train: int = 20_000
    val_fraction: float = 0.1
    epochs: int = 40
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (64, 64, 64)
    lmbda: float = 100.0
    fast_lift: bool = True
    n_fidelity: int = 300
    train_seeds: int = 1
    chunk: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("repeats", "n_train", "epochs", "batch_size", "chunk", "train_seeds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if isinstance(self.n_fidelity, bool) or not isinstance(self.n_fidelity, int) or self.n_fidelity < 0:
            raise ValueError(f"n_fidelity must be an int >= 0, got {self.n_fidelity!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        if len(self.grid) != 3 or any(isinstance(g, bool) or not isinstance(g, int) or g < 1 for g in self.grid):
            raise ValueError(f"grid must be three ints >= 1, got {self.grid!r}")
        if len(self.half_extent) != 2 or not all(math.isfinite(e) and e > 0 for e in self.half_extent):
            raise ValueError(f"half_extent must be two sizes > 0, got {self.half_extent!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction!r}")
        n_val = int(round(self.n_train * self.val_fraction))
        if n_val < 2 or self.n_train - n_val < 2:
            raise ValueError(f"n_train = {self.n_train} leaves too few training or validation rows")
        if not (math.isfinite(self.lmbda) and self.lmbda >= 0):
            raise ValueError(f"lmbda must be finite and >= 0, got {self.lmbda!r}")

    @property
    def low(self) -> np.ndarray:
        """(3,) lower corner of the prior box (x, y, yaw)."""
        return np.array([self.center[0] - self.half_extent[0], self.center[1] - self.half_extent[1], -math.pi / 2])

    @property
    def high(self) -> np.ndarray:
        """(3,) upper corner of the prior box (x, y, yaw)."""
        return np.array([self.center[0] + self.half_extent[0], self.center[1] + self.half_extent[1], math.pi / 2])

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.grid))

    @property
    def n_grid_rows(self) -> int:
        return self.n_cells * self.repeats

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CoverageConfig:
        d = dict(d)
        for k in ("center", "half_extent", "grid", "hidden"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def budget_config(budget: str, **overrides: Any) -> CoverageConfig:
    """The preset ``budget``: ``reduced`` (the study: about 12 CPU-minutes) or ``tiny`` (seconds; meaningless numbers)."""
    if budget == "reduced":
        cfg = CoverageConfig()
    elif budget == "tiny":
        cfg = CoverageConfig(budget="tiny", grid=(2, 2, 2), repeats=2, n_train=64, epochs=2, batch_size=16,
                             hidden=(16, 16), n_fidelity=4, chunk=8)
    else:
        raise ValueError(f"budget must be one of {BUDGETS}, got {budget!r}")
    return replace(cfg, **overrides)


# --------------------------------------------------------------------------- grasps and cells


def grid_cells(config: CoverageConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lower corners (G, 3) and the cell size (3,) of the grid, cells in C order over (x, y, yaw)."""
    size = (config.high - config.low) / np.asarray(config.grid, dtype=np.float64)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in config.grid], indexing="ij"), -1).reshape(-1, 3)
    return config.low + idx * size, size


def cell_of(h: np.ndarray, config: CoverageConfig) -> np.ndarray:
    """Cell index (N,) of grasps h (N, 3) inside the prior box (C order, as :func:`grid_cells`)."""
    h = np.asarray(h, dtype=np.float64)
    size = (config.high - config.low) / np.asarray(config.grid, dtype=np.float64)
    ijk = np.floor((h - config.low) / size).astype(np.int64)
    ijk = np.clip(ijk, 0, np.asarray(config.grid) - 1)
    return np.ravel_multi_index(tuple(ijk.T), config.grid)


def grasp_features(h: torch.Tensor, config: CoverageConfig) -> torch.Tensor:
    """Network input of grasps: h (*, 3) = (x, y, yaw) -> (*, 4) = (x, y scaled to [-1, 1], cos 2 yaw, sin 2 yaw)."""
    cx, cy = config.center
    ex, ey = config.half_extent
    return torch.stack([(h[..., 0] - cx) / ex, (h[..., 1] - cy) / ey,
                        torch.cos(2.0 * h[..., 2]), torch.sin(2.0 * h[..., 2])], dim=-1)


def grasp_matrix(h: Sequence[float], grasp_z: float) -> np.ndarray:
    """(4, 4) world transform of the top-down grasp h = (x, y, yaw) at height ``grasp_z``."""
    from bayesgrasp.geometry.rotations import top_down_angle_to_quat_xyzw
    from bayesgrasp.sim.gripper import pose_to_matrix

    q = top_down_angle_to_quat_xyzw(torch.tensor(float(h[2]), dtype=torch.float64)).numpy()
    return pose_to_matrix((float(h[0]), float(h[1]), float(grasp_z)), q)


# --------------------------------------------------------------------------- simulator


class LiftSimulator:
    """The object at its nominal pose, a Panda hand, and lift tests under fresh scene latents.

    The object is dropped onto the table at ``config.center`` (yaw 0) and
    settled once.  :meth:`simulate` then moves it with the table pose drawn
    for the trial, sets the drawn friction and runs one lift test with the
    drawn finger force.  Use as a context manager or call :meth:`close`.
    """

    def __init__(self, config: CoverageConfig) -> None:
        from bayesgrasp.sim import World, blocks
        from bayesgrasp.sim.gripper import Gripper, PandaHand, pose_to_matrix

        self.config = config
        entries = {e.name: e for e in blocks()}
        if config.object_name not in entries:
            raise ValueError(f"object_name must be one of the blocks {sorted(entries)}, got {config.object_name!r}")
        self.world = World()
        try:
            w = self.world
            body = w.load_urdf(entries[config.object_name].urdf, (*config.center, 0.2), (0.0, 0.0, 0.0, 1.0))
            lo, _ = w.get_aabb(body)
            pos, quat = w.get_pose(body)
            pos[2] += 0.05 + 0.002 - lo[2]
            w.set_pose(body, pos, quat)
            w.settle()
            self.body = body
            pos, quat = w.get_pose(body)
            self._T_table_object = np.linalg.inv(_table_matrix(0.0, 0.0, 0.0)) @ pose_to_matrix(pos, quat)
            self.gripper = Gripper(w, PandaHand())
        except BaseException:
            self.world.close()
            raise

    def simulate(self, h: Sequence[float], rng: np.random.Generator, *, fast: bool | None = None) -> tuple[Any, Any]:
        """One lift test of grasp h (3,) under latents drawn from ``rng``: -> (LiftResult, SceneLatents)."""
        import pybullet

        from bayesgrasp.sim.gripper import matrix_to_pose
        from bayesgrasp.sim.lift import FAST_LIFT, LiftConfig, lift_test
        from bayesgrasp.sim.scenes import sample_latents

        lat = sample_latents(rng, kind="single")
        dx, dy = lat.table_offset_xy
        self.world.set_table_pose((dx, dy, 0.0), lat.table_yaw)
        pos, quat = matrix_to_pose(_table_matrix(dx, dy, lat.table_yaw) @ self._T_table_object)
        self.world.set_pose(self.body, pos, quat)
        pybullet.changeDynamics(self.body, -1, lateralFriction=lat.lateral_friction,
                                spinningFriction=lat.spinning_friction, physicsClientId=self.world.client)
        use_fast = self.config.fast_lift if fast is None else fast
        r = lift_test(self.world, self.gripper, grasp_matrix(h, self.config.grasp_z),
                      finger_force=lat.finger_torque, config=FAST_LIFT if use_fast else LiftConfig())
        return r, lat

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> LiftSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _table_matrix(dx: float, dy: float, yaw: float) -> np.ndarray:
    from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE

    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [WORKSPACE_SIZE / 2 + dx, WORKSPACE_SIZE / 2 + dy, TABLE_HEIGHT]
    return T


# --------------------------------------------------------------------------- rows and chunks


def _row_seed(config: CoverageConfig, stage: str, index: int) -> int:
    from bayesgrasp.data.generation import derive_seed

    return derive_seed(config.seed, _STREAM[stage] + int(index))


def _row_grasp(config: CoverageConfig, stage: str, index: int, rng: np.random.Generator,
               corners: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, int]:
    """(h (3,), cell) of row ``index``: uniform in its cell (grid, cell-major) or in the prior box."""
    if stage == "grid":
        cell = index // config.repeats
        return corners[cell] + rng.uniform(size=3) * size, int(cell)
    h = config.low + rng.uniform(size=3) * (config.high - config.low)
    return h, int(cell_of(h[None], config)[0])


def _simulate_chunk(sim: LiftSimulator, config: CoverageConfig, stage: str, rows: range) -> dict[str, np.ndarray]:
    from bayesgrasp.sim.lift import REASONS

    corners, size = grid_cells(config)
    n = len(rows)
    out: dict[str, np.ndarray] = {
        "index": np.asarray(list(rows), dtype=np.int64), "seed": np.zeros(n, np.int64),
        "h": np.zeros((n, 3)), "cell": np.zeros(n, np.int64),
        "label": np.zeros(n, bool), "valid": np.zeros(n, bool), "reason": np.zeros(n, np.int8),
        "n_steps": np.zeros(n, np.int32), "time_s": np.zeros(n),
        "finger_force": np.zeros(n), "friction": np.zeros(n), "table": np.zeros((n, 3)),
    }
    if stage == "fidelity":
        out.update(label_full=np.zeros(n, bool), valid_full=np.zeros(n, bool), reason_full=np.zeros(n, np.int8),
                   time_full_s=np.zeros(n))
    for j, i in enumerate(rows):
        seed = _row_seed(config, stage, i)
        rng = numpy_rng(seed)
        h, cell = _row_grasp(config, stage, i, rng, corners, size)
        state = rng.bit_generator.state
        r, lat = sim.simulate(h, rng, fast=True if stage == "fidelity" else None)
        out["seed"][j], out["h"][j], out["cell"][j] = seed, h, cell
        out["label"][j], out["valid"][j], out["reason"][j] = r.label, r.valid, REASONS.index(r.reason)
        out["n_steps"][j], out["time_s"][j] = r.n_steps, r.time_s
        out["finger_force"][j], out["friction"][j] = lat.finger_torque, lat.lateral_friction
        out["table"][j] = (*lat.table_offset_xy, lat.table_yaw)
        if stage == "fidelity":
            rng.bit_generator.state = state  # the same latents for the full test
            rf, _ = sim.simulate(h, rng, fast=False)
            out["label_full"][j], out["valid_full"][j] = rf.label, rf.valid
            out["reason_full"][j], out["time_full_s"][j] = REASONS.index(rf.reason), rf.time_s
    return out


def _atomic_save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".tmp_{os.getpid()}_{path.name}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _load_chunk(path: Path, rows: range) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None
    if "index" not in d or d["index"].tolist() != list(rows):
        return None
    return d


def simulate_stage(config: CoverageConfig, out: Path, stage: str, n_rows: int,
                   progress: Progress | None = None) -> dict[str, np.ndarray]:
    """Simulate rows [0, n_rows) of ``stage`` in chunks under ``out/stage/``, skipping kept chunks; -> all rows."""
    folder = Path(out) / stage
    folder.mkdir(parents=True, exist_ok=True)
    chunks = [range(s, min(s + config.chunk, n_rows)) for s in range(0, n_rows, config.chunk)]
    parts: list[dict[str, np.ndarray] | None] = []
    todo = []
    for k, rows in enumerate(chunks):
        d = _load_chunk(folder / f"chunk_{k:05d}.npz", rows)
        parts.append(d)
        if d is None:
            todo.append(k)
    if progress is not None:
        progress(stage, n_rows - sum(len(chunks[k]) for k in todo), n_rows)
    if todo:
        with LiftSimulator(config) as sim:
            for k in todo:
                d = _simulate_chunk(sim, config, stage, chunks[k])
                _atomic_save_npz(folder / f"chunk_{k:05d}.npz", d)
                parts[k] = d
                if progress is not None:
                    progress(stage, len(chunks[k]), n_rows)
    if not parts:
        return {}
    return {key: np.concatenate([p[key] for p in parts if p is not None]) for key in parts[0]}  # type: ignore[index]


# --------------------------------------------------------------------------- posteriors


def brute_force_posterior(cell: np.ndarray, label: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Grid posterior from simulated rows, for a uniform prior over equal cells.

    p(c | S=1) is proportional to the cell's success frequency n1_c / n_c and
    p(c | S=0) to its failure frequency; a cell without rows gets no mass.

    Args:
        cell: (N,) cell index of each row.
        label: (N,) bool outcome of each row.
        n_cells: G.

    Returns:
        (posterior (2, G) float64, rows S = 0 then S = 1, each summing to 1;
        p_success (G,) the frequencies, NaN where a cell has no rows).
    """
    cell = np.asarray(cell, dtype=np.int64)
    label = np.asarray(label, dtype=bool)
    if cell.shape != label.shape or cell.ndim != 1:
        raise ValueError(f"cell and label must be (N,) arrays of one shape, got {cell.shape} and {label.shape}")
    if cell.size and (cell.min() < 0 or cell.max() >= n_cells):
        raise ValueError(f"cell indices must lie in [0, {n_cells})")
    n = np.bincount(cell, minlength=n_cells).astype(np.float64)
    n1 = np.bincount(cell, weights=label.astype(np.float64), minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = n1 / n
    post = np.zeros((2, n_cells))
    seen = n > 0
    post[1, seen] = p[seen]
    post[0, seen] = 1.0 - p[seen]
    for s in (0, 1):
        total = post[s].sum()
        if not total > 0:
            raise ValueError(f"no simulated row has S = {s}: the posterior p(h | S = {s}) is undefined")
        post[s] /= total
    return post, p


def _estimator(config: CoverageConfig, seed: int) -> Any:
    from bayesgrasp.nre.estimators import RatioEstimator

    return RatioEstimator(4, 1, hidden=config.hidden, seed=seed)


def learned_log_mass(estimator: Any, config: CoverageConfig, sub: int = 2) -> torch.Tensor:
    """(2, G) log masses (up to a constant per row) of p(h) r(h, S) on the grid, S = 0 then 1.

    The ratio is averaged over sub^3 points per cell (a midpoint rule on a sub-grid).
    """
    corners, size = grid_cells(config)
    offs = (np.stack(np.meshgrid(*[np.arange(sub)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / sub
    pts = torch.as_tensor(corners[:, None, :] + offs[None] * size, dtype=torch.float32)  # (G, sub^3, 3)
    theta = grasp_features(pts, config)
    out = []
    with torch.no_grad():
        for s in (0.0, 1.0):
            log_r = estimator(theta, torch.full((*theta.shape[:-1], 1), s))  # (G, sub^3)
            out.append(torch.logsumexp(log_r.double(), dim=1) - math.log(offs.shape[0]))
    return torch.stack(out)


def _train(config: CoverageConfig, out: Path, rows: dict[str, np.ndarray], loss_name: str, replicate: int,
           progress: Progress | None) -> tuple[Any, dict[str, Any]]:
    from torch.utils.data import DataLoader, TensorDataset

    from bayesgrasp.nre.losses import BNRELoss, NRELoss
    from bayesgrasp.nre.training import fit

    keep = rows["valid"]
    theta = grasp_features(torch.as_tensor(rows["h"][keep], dtype=torch.float32), config)
    s = torch.as_tensor(rows["label"][keep], dtype=torch.float32).unsqueeze(-1)
    n_val = int(round(theta.shape[0] * config.val_fraction))
    train = TensorDataset(theta[n_val:], s[n_val:])
    val = TensorDataset(theta[:n_val], s[:n_val])
    loader = DataLoader(train, batch_size=config.batch_size, shuffle=True, drop_last=True,
                        generator=torch.Generator().manual_seed(config.seed + replicate))
    # One validation batch: its rolled negatives pair rows across the whole set.
    val_loader = DataLoader(val, batch_size=len(val), generator=torch.Generator().manual_seed(config.seed))
    est = _estimator(config, config.seed + replicate)
    loss = NRELoss(est) if loss_name == "nre" else BNRELoss(est, lmbda=config.lmbda)
    t0, c0 = time.perf_counter(), time.process_time()
    name = loss_name if replicate == 0 else f"{loss_name}_r{replicate}"
    stage = f"train {name}"
    history = fit(loss, loader, val_loader, epochs=config.epochs, lr=config.lr,
                  checkpoint_path=Path(out) / "train" / name, resume=True,
                  progress=None if progress is None else (lambda e, tr, va: progress(stage, 1, config.epochs)))
    est.eval()
    info = {"best_epoch": history.best_epoch, "best_val_loss": history.best_loss, "epochs": len(history.train_loss),
            "n_train": len(train), "n_val": len(val), "wall_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0}
    if loss_name == "bnre":
        # The balance of the trained classifier on the validation rows (0 is balanced).
        with torch.no_grad():
            info["val_balance"] = float(BNRELoss(est, lmbda=config.lmbda).balance(val.tensors[0], val.tensors[1]))
    return est, info


def _tv(p: np.ndarray, q: np.ndarray) -> float:
    return float(0.5 * np.abs(p - q).sum())


def _curve(ranks: torch.Tensor, levels: torch.Tensor) -> list[float]:
    from bayesgrasp.inference.diagnostics import coverage_from_ranks

    c = coverage_from_ranks(ranks, levels)
    c[levels >= 1.0] = 1.0  # the level-1 region is the whole grid
    return c.tolist()


def evaluate(config: CoverageConfig, grid_rows: dict[str, np.ndarray], estimators: dict[str, Any],
             n_levels: int = 21) -> dict[str, Any]:
    """Coverage curves and total variations of the learned grid posteriors against the brute-force one.

    Args:
        grid_rows: the ``grid`` stage's rows (``cell``, ``label``, ``valid``, ``index``).
        estimators: name -> trained ratio estimator.
        n_levels: levels on an even grid of [0, 1].

    Returns:
        A JSON-able dict: ``levels``; per pair set (``all``, ``S=1``, ``S=0``)
        the pair count, the 95 % Monte Carlo band and each posterior's
        coverage; total variations per S; the largest shortfall below the
        diagonal of each curve.
    """
    from bayesgrasp.inference.diagnostics import coverage_band, grid_hpd_ranks

    g = config.n_cells
    keep = grid_rows["valid"]
    cell, label = grid_rows["cell"][keep], grid_rows["label"][keep]
    rep = (grid_rows["index"][keep] % config.repeats)
    truth, p_success = brute_force_posterior(cell, label, g)
    even, odd = rep % 2 == 0, rep % 2 == 1
    levels = torch.linspace(0.0, 1.0, n_levels, dtype=torch.float64)
    s_idx = torch.as_tensor(label.astype(np.int64))
    c_idx = torch.as_tensor(cell)
    log_masses: dict[str, torch.Tensor] = {name: learned_log_mass(est, config) for name, est in estimators.items()}
    masses = {name: torch.softmax(lm, 1).numpy() for name, lm in log_masses.items()}
    ranks: dict[str, tuple[torch.Tensor, np.ndarray]] = {}
    for k, (name, lm) in enumerate(log_masses.items()):
        ranks[name] = (grid_hpd_ranks(lm, s_idx, c_idx, generator=config.seed + 17 * (k + 1)), np.ones(len(cell), bool))
    split_tv: dict[str, float] = {}
    if even.any() and odd.any():
        try:
            half_a, _ = brute_force_posterior(cell[even], label[even], g)
            half_b, _ = brute_force_posterior(cell[odd], label[odd], g)
            split_tv = {f"S={s}": _tv(half_a[s], half_b[s]) for s in (0, 1)}
        except ValueError:
            pass  # one half has no success (tiny budgets)
    sets = {"all": np.ones(len(cell), bool), "S=1": label, "S=0": ~label}
    coverage: dict[str, Any] = {}
    for set_name, sel in sets.items():
        entry: dict[str, Any] = {"curves": {}, "n": {}, "max_shortfall": {}, "outside_band": {}}
        for name, (r, mask) in ranks.items():
            m = sel & mask
            if not m.any():
                continue
            n = int(m.sum())
            cov = _curve(r[torch.as_tensor(m)], levels)
            lo, _ = coverage_band(levels, n)
            entry["curves"][name] = cov
            entry["n"][name] = n
            entry["max_shortfall"][name] = float(max(float(lv) - c for lv, c in zip(levels, cov)))
            entry["outside_band"][name] = [float(lv) for lv, c, b in zip(levels, cov, lo.tolist()) if c < b - 1e-12]
        n_all = int(sel.sum())
        if n_all:
            lo, hi = coverage_band(levels, n_all)
            entry["band"] = [lo.tolist(), hi.tolist()]
        coverage[set_name] = entry
    tv = {name: {f"S={s}": _tv(masses[name][s], truth[s]) for s in (0, 1)} for name in estimators}
    tv_prior = {f"S={s}": _tv(np.full(g, 1.0 / g), truth[s]) for s in (0, 1)}
    return {
        "levels": levels.tolist(), "coverage": coverage, "tv": tv, "tv_prior": tv_prior,
        "tv_split_half": split_tv, "n_pairs": int(len(cell)), "n_invalid": int((~keep).sum()),
        "p_success": float(label.mean()) if len(label) else float("nan"),
        "cells_ever_successful": int(np.sum(np.nan_to_num(p_success) > 0)),
        "truth": truth.tolist(), "learned": {name: m.tolist() for name, m in masses.items()},
    }


# --------------------------------------------------------------------------- the study


@dataclass
class CoverageResult:
    """What :func:`run_coverage` wrote to ``results.json`` (``evaluation`` empty before that stage)."""

    config: dict[str, Any]
    fidelity: dict[str, Any] = field(default_factory=dict)
    simulation: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    evaluation: dict[str, Any] = field(default_factory=dict)
    version: int = _RESULT_VERSION


def _sim_cost(rows: dict[str, np.ndarray]) -> dict[str, Any]:
    if not rows:
        return {"rows": 0, "sim_s": 0.0}
    t = float(rows["time_s"].sum()) + float(rows.get("time_full_s", np.zeros(1)).sum())
    return {"rows": int(len(rows["label"])), "sim_s": t, "success_rate": float(rows["label"].mean()),
            "invalid": int((~rows["valid"]).sum())}


def _check_folder(config: CoverageConfig, out: Path) -> None:
    f = out / "config.json"
    if f.exists():
        kept = CoverageConfig.from_dict(json.loads(f.read_text()))
        if replace(kept, train_seeds=config.train_seeds) != config:
            diff = sorted(k for k, v in config.to_dict().items() if kept.to_dict().get(k) != v and k != "train_seeds")
            raise ValueError(f"{out} holds a study with other settings ({', '.join(diff)}): use another --out")
    f.write_text(json.dumps(config.to_dict(), indent=2))


def run_coverage(config: CoverageConfig, out: str | os.PathLike[str], stages: Sequence[str] = STAGES,
                 progress: Progress | None = None) -> CoverageResult:
    """Run (or resume) the study in folder ``out``; write ``results.json`` and ``report.md`` after ``evaluate``.

    Simulated chunks and finished training are kept and reused; a folder
    made with other settings is refused.
    """
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"stages must be some of {STAGES}, got {list(stages)}")
    from bayesgrasp.data.lock import FolderLock

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out, command="bayesgrasp study coverage"):
        return _run(config, out, stages, progress)


def _run(config: CoverageConfig, out: Path, stages: Sequence[str], progress: Progress | None) -> CoverageResult:
    _check_folder(config, out)
    result = CoverageResult(config=config.to_dict())
    if "fidelity" in stages and config.n_fidelity:
        rows = simulate_stage(config, out, "fidelity", config.n_fidelity, progress)
        both = rows["valid"] & rows["valid_full"]
        stepped = both & (rows["n_steps"] > 0)  # not decided by the early-exit queries
        agree = rows["label"] == rows["label_full"]
        result.fidelity = {"n": int(both.sum()), "agree": int((agree & both).sum()),
                           "stepped": int(stepped.sum()), "agree_stepped": int((agree & stepped).sum()),
                           "success_fast": int((rows["label"] & both).sum()),
                           "success_full": int((rows["label_full"] & both).sum()),
                           "fast_s": float(rows["time_s"].sum()), "full_s": float(rows["time_full_s"].sum())}
        result.simulation["fidelity"] = _sim_cost(rows)
    grid_rows: dict[str, np.ndarray] = {}
    if "grid" in stages or "evaluate" in stages:
        grid_rows = simulate_stage(config, out, "grid", config.n_grid_rows, progress)
        result.simulation["grid"] = _sim_cost(grid_rows)
    estimators: dict[str, Any] = {}
    if "train" in stages or "evaluate" in stages:
        rows = simulate_stage(config, out, "train", config.n_train, progress)
        result.simulation["train"] = _sim_cost(rows)
        for k in range(config.train_seeds):
            for loss_name in ("nre", "bnre"):
                name = loss_name if k == 0 else f"{loss_name}_r{k}"
                estimators[name], result.training[name] = _train(config, out, rows, loss_name, k, progress)
    if "evaluate" in stages:
        result.evaluation = evaluate(config, grid_rows, estimators)
        (out / "results.json").write_text(json.dumps(asdict(result), indent=1))
        (out / "report.md").write_text(report_markdown(result))
    return result


def report_markdown(result: CoverageResult) -> str:
    """A Markdown summary: coverage at chosen levels, shortfalls, total variations, fidelity, cost."""
    ev = result.evaluation
    cfg = result.config
    lines = [f"# Posterior coverage against brute force ({cfg['object_name']}, budget {cfg['budget']}, seed {cfg['seed']})",
             ""]
    levels = ev["levels"]
    show = [i for i, lv in enumerate(levels) if round(lv * 20) in (2, 6, 10, 14, 18, 19)]
    for set_name, entry in ev["coverage"].items():
        lines.append(f"## pairs: {set_name} (n = {entry.get('band') and max(entry['n'].values())})")
        lines.append("")
        lines.append("| posterior | " + " | ".join(f"{levels[i]:.2f}" for i in show) + " | max shortfall | levels below band |")
        lines.append("|---|" + "---:|" * (len(show) + 2))
        if "band" in entry:
            lo, hi = entry["band"]
            lines.append("| 95 % band (calibrated) | " + " | ".join(f"{lo[i]:.3f}-{hi[i]:.3f}" for i in show) + " | | |")
        for name, cov in entry["curves"].items():
            below = entry["outside_band"][name]
            lines.append(f"| {name} | " + " | ".join(f"{cov[i]:.3f}" for i in show)
                         + f" | {entry['max_shortfall'][name]:+.3f} | {', '.join(f'{b:.2f}' for b in below) or 'none'} |")
        lines.append("")
    lines.append("## total variation to the brute-force grid posterior")
    lines.append("")
    lines.append("| posterior | S=1 | S=0 |")
    lines.append("|---|---:|---:|")
    for name, tv in ev["tv"].items():
        lines.append(f"| {name} | {tv['S=1']:.3f} | {tv['S=0']:.3f} |")
    lines.append(f"| prior | {ev['tv_prior']['S=1']:.3f} | {ev['tv_prior']['S=0']:.3f} |")
    if ev["tv_split_half"]:
        lines.append(f"| brute force, even vs odd repeats (MC floor, half data each) | "
                     f"{ev['tv_split_half']['S=1']:.3f} | {ev['tv_split_half']['S=0']:.3f} |")
    lines.append("")
    lines.append(f"pairs {ev['n_pairs']} (invalid rows dropped: {ev['n_invalid']}), p(S=1) = {ev['p_success']:.3f}, "
                 f"cells with a success: {ev['cells_ever_successful']} of {int(np.prod(cfg['grid']))}")
    if result.fidelity:
        f = result.fidelity
        lines.append(f"fast vs full lift test: {f['agree']}/{f['n']} labels agree ({f['agree_stepped']}/{f['stepped']} "
                     f"of the simulated ones); successes {f['success_fast']} fast, {f['success_full']} full")
    sim_s = sum(v["sim_s"] for v in result.simulation.values())
    train_s = sum(v["cpu_s"] for v in result.training.values())
    lines.append(f"cost: lift tests {sim_s / 60:.1f} min of their own wall time (" + ", ".join(
        f"{k} {v['rows']} rows {v['sim_s'] / 60:.1f}" for k, v in result.simulation.items())
        + f"), training {train_s / 60:.1f} CPU-min")
    for name, t in result.training.items():
        lines.append(f"{name}: best epoch {t['best_epoch']} of {t['epochs']}, val loss {t['best_val_loss']:.4f}"
                     + (f", val balance {t['val_balance']:+.4f}" if "val_balance" in t else ""))
    return "\n".join(lines) + "\n"
