"""Checkpoints: exact round trips, integrity and version checks, registry."""

from __future__ import annotations

import json
import math
import sys

import pytest
import torch
from torch import nn

from bayesgrasp.nre import checkpoint
from bayesgrasp.nre.checkpoint import CheckpointError, load, register_checkpointable, save
from bayesgrasp.nre.embeddings import AngleS1, BoxScale, IdentityEmbedding, ProductEmbedding, r3s3_embedding
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.estimators import RatioEstimator


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _grasps(n: int, seed: int) -> torch.Tensor:
    g = _gen(seed)
    q = torch.randn(n, 4, generator=g)
    return torch.cat((torch.rand(n, 3, generator=g), q / q.norm(dim=-1, keepdim=True)), dim=-1)


def _estimator(seed: int = 0) -> RatioEstimator:
    return RatioEstimator(
        7,
        6,
        theta_embedding=r3s3_embedding([-0.3, -0.3, 0.0], [0.3, 0.3, 0.4]),
        x_embedding=ProductEmbedding([BoxScale([0.0] * 4, [2.0] * 4), AngleS1(2, pi_symmetric=True)], [4, 2]),
        hidden=(16, 8),
        activation="silu",
        seed=seed,
    )


def _obs(n: int, seed: int) -> torch.Tensor:
    g = _gen(seed)
    a = torch.rand(n, generator=g) * 6
    return torch.cat((2 * torch.rand(n, 4, generator=g), torch.stack((a.cos(), a.sin()), -1)), -1)


def test_estimator_with_embeddings_round_trips_exactly(tmp_path) -> None:
    est = _estimator(seed=3)
    pt, js = save(est, tmp_path / "model")
    assert pt.name == "model.pt" and js.name == "model.json"
    meta = json.loads(js.read_text())
    assert meta["format_version"] == 1 and meta["class"] == "RatioEstimator"
    assert set(meta) >= {"config", "bayesgrasp_version", "sha256", "created"}
    back = load(tmp_path / "model")
    assert type(back) is RatioEstimator and type(back.x_embedding) is ProductEmbedding
    theta, x = _grasps(20, seed=1), _obs(20, seed=2)
    assert torch.equal(back(theta, x), est(theta, x))
    # loading by either file name works too
    assert torch.equal(load(pt)(theta, x), est(theta, x))
    # the .pt is a plain state dict readable without pickled code
    state = torch.load(pt, weights_only=True)
    assert set(state) == set(est.state_dict())
    assert not list(tmp_path.glob("*.tmp"))


def test_ensemble_and_float64_round_trip(tmp_path) -> None:
    ens = RatioEnsemble([_estimator(seed=s) for s in range(3)], combine="mean_prob").double()
    save(ens, tmp_path / "ens")
    back = load(tmp_path / "ens")
    assert back.combine == "mean_prob" and len(back.members) == 3
    theta, x = _grasps(5, seed=4).double(), _obs(5, seed=5).double()
    out = back(theta, x)
    assert out.dtype == torch.float64
    assert torch.equal(out, ens(theta, x))


@pytest.mark.parametrize(
    "module",
    [IdentityEmbedding(3), BoxScale([0.0, -1.0], [1.0, 1.0]), AngleS1(3), r3s3_embedding([0.0] * 3, [1.0] * 3)],
)
def test_embeddings_round_trip(tmp_path, module: nn.Module) -> None:
    save(module, tmp_path / "emb")
    back = load(tmp_path / "emb")
    assert type(back) is type(module)
    x = torch.rand(4, module.in_features, generator=_gen(6), dtype=torch.float64)
    if isinstance(module, AngleS1):
        x = x / x.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(back(x), module(x), atol=0, rtol=0)


def test_tampered_weights_fail_the_checksum(tmp_path) -> None:
    est = _estimator()
    pt, _ = save(est, tmp_path / "m")
    other = _estimator(seed=9)
    torch.save(other.state_dict(), pt)  # same keys and shapes, different weights
    with pytest.raises(CheckpointError, match="checksum"):
        load(tmp_path / "m")


def test_future_format_version_is_refused(tmp_path) -> None:
    _, js = save(_estimator(), tmp_path / "m")
    meta = json.loads(js.read_text())
    meta["format_version"] = 2
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format_version 2"):
        load(tmp_path / "m")


def test_unknown_class_and_mismatched_config(tmp_path) -> None:
    _, js = save(_estimator(), tmp_path / "m")
    meta = json.loads(js.read_text())
    bad = dict(meta, **{"class": "os.system"})
    js.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="unknown checkpoint class"):
        load(tmp_path / "m")
    # the recorded module is imported only inside bayesgrasp
    assert meta["module"] == "bayesgrasp.nre.estimators"
    already = "this" in sys.modules
    js.write_text(json.dumps(dict(meta, **{"class": "Zen", "module": "this"})))
    with pytest.raises(CheckpointError, match="unknown checkpoint class"):
        load(tmp_path / "m")
    assert ("this" in sys.modules) == already
    bad = json.loads(json.dumps(meta))
    bad["config"]["hidden"] = [16, 8, 8]
    js.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="missing keys"):
        load(tmp_path / "m")
    bad["config"]["hidden"] = [32, 8]
    js.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="shape"):
        load(tmp_path / "m")
    del meta["sha256"]
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="sha256"):
        load(tmp_path / "m")
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "absent")


def test_save_checks_the_config_and_registration(tmp_path) -> None:
    est = RatioEstimator(3, 2, hidden=(8,), seed=0)
    with pytest.raises(CheckpointError, match="missing keys"):
        save(est, tmp_path / "m", config={"theta_dim": 3, "x_dim": 2, "hidden": [8, 8]})
    with pytest.raises(TypeError, match="JSON"):
        save(est, tmp_path / "m", config={"theta_dim": 3, "x_dim": 2, "hidden": [8], "activation": nn.ReLU})
    with pytest.raises(TypeError, match="not a registered"):
        save(nn.Linear(2, 2), tmp_path / "lin")
    assert not (tmp_path / "m.pt").exists()


def test_register_checkpointable(tmp_path) -> None:
    @register_checkpointable("test_checkpoint.Scale")
    class Scale(nn.Module):
        def __init__(self, n: int) -> None:
            super().__init__()
            self.w = nn.Parameter(torch.full((n,), math.pi))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.w * x

    try:
        save(Scale(3), tmp_path / "s", config={"n": 3})
        assert torch.equal(load(tmp_path / "s").w, torch.full((3,), math.pi))
        with pytest.raises(ValueError, match="already registered"):
            register_checkpointable("test_checkpoint.Scale")(type("Other", (nn.Module,), {}))
        # a subclass of a registered class is not silently saved as its parent
        sub = type("SubEstimator", (RatioEstimator,), {})(3, 2, hidden=(4,), seed=0)
        with pytest.raises(TypeError, match="not a registered"):
            save(sub, tmp_path / "sub")
    finally:
        checkpoint.REGISTRY.pop("test_checkpoint.Scale", None)
