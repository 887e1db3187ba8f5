"""Checkpoints: exact round trips, integrity and version checks, the checksum over the JSON, registry."""

from __future__ import annotations

import ast
import json
import math
import re
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from bayesgrasp.models import checkpoint
from bayesgrasp.models.checkpoint import CheckpointError, load, register_checkpointable, save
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


def _rewrite(js: Path, meta: dict) -> None:
    """Write ``meta`` with a checksum matching its content (a consistent, deliberate edit)."""
    meta = {k: v for k, v in meta.items() if k not in ("checksum", "checksum_parts")}
    meta["checksum"] = checkpoint.content_checksum(meta)
    js.write_text(json.dumps(meta))


def _obs(n: int, seed: int) -> torch.Tensor:
    g = _gen(seed)
    a = torch.rand(n, generator=g) * 6
    return torch.cat((2 * torch.rand(n, 4, generator=g), torch.stack((a.cos(), a.sin()), -1)), -1)


def test_estimator_with_embeddings_round_trips_exactly(tmp_path) -> None:
    est = _estimator(seed=3)
    pt, js = save(est, tmp_path / "model")
    assert pt.name == "model.pt" and js.name == "model.json"
    meta = json.loads(js.read_text())
    assert meta["format_version"] == checkpoint.FORMAT_VERSION == 2 and meta["class"] == "RatioEstimator"
    assert set(meta) >= {"config", "bayesgrasp_version", "sha256", "created", "checksum", "checksum_parts"}
    assert meta["checksum"] == checkpoint.content_checksum(meta)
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
    meta["format_version"] = 3
    _rewrite(js, meta)
    with pytest.raises(CheckpointError, match="format_version 3"):
        load(tmp_path / "m")


def test_unknown_class_and_mismatched_config(tmp_path) -> None:
    _, js = save(_estimator(), tmp_path / "m")
    meta = json.loads(js.read_text())
    bad = dict(meta, **{"class": "os.system"})
    _rewrite(js, bad)
    with pytest.raises(CheckpointError, match="unknown checkpoint class"):
        load(tmp_path / "m")
    # the recorded module is imported only inside bayesgrasp
    assert meta["module"] == "bayesgrasp.nre.estimators"
    already = "this" in sys.modules
    _rewrite(js, dict(meta, **{"class": "Zen", "module": "this"}))
    with pytest.raises(CheckpointError, match="unknown checkpoint class"):
        load(tmp_path / "m")
    assert ("this" in sys.modules) == already
    bad = json.loads(json.dumps(meta))
    bad["config"]["hidden"] = [16, 8, 8]
    _rewrite(js, bad)
    with pytest.raises(CheckpointError, match="missing keys"):
        load(tmp_path / "m")
    bad["config"]["hidden"] = [32, 8]
    _rewrite(js, bad)
    with pytest.raises(CheckpointError, match="shape"):
        load(tmp_path / "m")
    del meta["sha256"]
    _rewrite(js, meta)
    with pytest.raises(CheckpointError, match="lacks the field 'sha256'"):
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


# ------------------------------------------------- the checksum covers the JSON


def test_an_edited_config_is_refused_naming_the_file_and_the_fields(tmp_path) -> None:
    _, js = save(_estimator(), tmp_path / "m")
    meta = json.loads(js.read_text())
    assert meta["config"]["activation"] == "silu"
    # Same keys and shapes, another behaviour: only the checksum over the JSON can catch it.
    meta["config"]["activation"] = "relu"
    meta["config"]["hidden"] = [16, 8]  # unchanged value: not reported
    js.write_text(json.dumps(meta, indent=2, sort_keys=True))
    with pytest.raises(CheckpointError, match=r"m\.json was changed after it was saved") as err:
        load(tmp_path / "m")
    assert "changed: config.activation)" in str(err.value)
    with pytest.raises(CheckpointError, match="config.activation"):
        checkpoint.read_metadata(tmp_path / "m")
    # The class, the module and the recorded weights' hash are covered too.
    original = dict(meta, config=dict(meta["config"], activation="silu"))
    for field, value in (("class", "RatioEnsemble"), ("module", "bayesgrasp.nre.ensembles"), ("sha256", "0" * 64)):
        js.write_text(json.dumps(dict(original, **{field: value})))
        with pytest.raises(CheckpointError, match=f"changed: {field}\\)"):
            load(tmp_path / "m")
    # An added field is named as such.
    js.write_text(json.dumps(dict(original, extra=1)))
    with pytest.raises(CheckpointError, match="added: extra"):
        load(tmp_path / "m")


def test_layout_and_the_creation_time_do_not_matter(tmp_path) -> None:
    est = _estimator(seed=2)
    _, js = save(est, tmp_path / "m")
    meta = json.loads(js.read_text())
    # Another key order, no indentation, another timestamp: the same content.
    js.write_text(json.dumps(dict(reversed(list(dict(meta, created="2000-01-01T00:00:00+00:00").items())))))
    theta, x = _grasps(4, seed=1), _obs(4, seed=2)
    assert torch.equal(load(tmp_path / "m")(theta, x), est(theta, x))
    # int 1 and float 1.0 are different content
    assert checkpoint.content_checksum({"a": 1}) != checkpoint.content_checksum({"a": 1.0})
    assert checkpoint.content_checksum({"a": 1, "b": [0.1]}) == checkpoint.content_checksum({"b": [0.1], "a": 1})


def _legacy(js: Path, **changes: object) -> dict:
    """Rewrite ``js`` as the previous format wrote it (format 1: no checksum over the JSON)."""
    meta = {k: v for k, v in json.loads(js.read_text()).items() if k not in ("checksum", "checksum_parts")}
    meta.update(format_version=1, **changes)
    js.write_text(json.dumps(meta, indent=2, sort_keys=True))
    return meta


def test_format_1_is_refused_with_how_to_resave_and_upgrade_does_it(tmp_path) -> None:
    est = _estimator(seed=4)
    pt, js = save(est, tmp_path / "m")
    legacy = _legacy(js)
    with pytest.raises(CheckpointError, match=r"m\.json has format_version 1") as err:
        load(tmp_path / "m")
    assert "upgrade(" in str(err.value) and str(tmp_path / "m") in str(err.value)
    assert checkpoint.upgrade(tmp_path / "m") == js
    meta = json.loads(js.read_text())
    assert meta["format_version"] == 2 and meta["checksum"] == checkpoint.content_checksum(meta)
    assert {k: v for k, v in meta.items() if k not in ("checksum", "checksum_parts", "format_version")} == {
        k: v for k, v in legacy.items() if k != "format_version"}
    theta, x = _grasps(4, seed=1), _obs(4, seed=2)
    assert torch.equal(load(tmp_path / "m")(theta, x), est(theta, x))
    assert checkpoint.upgrade(tmp_path / "m") == js and json.loads(js.read_text()) == meta  # idempotent
    # upgrade verifies the weights and the config before vouching for them
    _legacy(js)
    torch.save(_estimator(seed=9).state_dict(), pt)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        checkpoint.upgrade(tmp_path / "m")
    assert json.loads(js.read_text())["format_version"] == 1


# ---------------------------------------------------- registry: an explicit list


def _fresh_modules() -> set[str]:
    return set(sys.modules)


def test_a_json_naming_the_cli_entry_module_imports_nothing(tmp_path) -> None:
    stem = tmp_path / "m"
    _, js = save(_estimator(), stem)
    load(stem)  # whatever load itself imports is imported now
    meta = json.loads(js.read_text())
    target = "bayesgrasp.cli.__main__"
    already = target in sys.modules
    cases = [
        # format 1, as the previous loader read it (it imported any bayesgrasp.* module named here)
        (lambda: _legacy(js, **{"class": "CliMain", "module": target}), "format_version 1"),
        # the current format, consistently checksummed
        (lambda: _rewrite(js, dict(meta, **{"class": "CliMain", "module": target})), "unknown checkpoint class 'CliMain'"),
        (lambda: _rewrite(js, dict(meta, **{"module": target})), "lists it in 'bayesgrasp.nre.estimators'"),
    ]
    for write, message in cases:
        write()
        before = _fresh_modules()
        with pytest.raises(CheckpointError, match=re.escape(message)) as err:
            load(stem)
        assert str(js) in str(err.value)
        assert _fresh_modules() - before == set()
        assert (target in sys.modules) == already


def test_a_nested_module_spec_is_held_to_the_list_too(tmp_path) -> None:
    stem = tmp_path / "ens"
    _, js = save(RatioEnsemble([_estimator(seed=s) for s in range(2)]), stem)
    load(stem)
    meta = json.loads(js.read_text())
    assert meta["config"]["members"][1]["module"] == "bayesgrasp.nre.estimators"
    meta["config"]["members"][1]["module"] = "bayesgrasp.cli.__main__"
    _rewrite(js, meta)
    before = _fresh_modules()
    with pytest.raises(CheckpointError, match="recorded with module 'bayesgrasp.cli.__main__'"):
        load(stem)
    assert _fresh_modules() - before == set()


def test_registry_lists_every_decorated_class_and_nothing_else() -> None:
    from bayesgrasp.models import registry

    src = Path(checkpoint.__file__).resolve().parents[1]
    decorated: dict[str, str] = {}
    pattern = re.compile(r"^@(?:register_checkpointable|_register)\(\"([^\"]+)\"\)\s*\nclass (\w+)", re.M)
    for path in src.rglob("*.py"):
        module = ".".join(path.relative_to(src.parent).with_suffix("").parts)
        for name, cls in pattern.findall(path.read_text()):
            decorated[name] = f"{module}:{cls}"
    assert decorated == dict(registry.CHECKPOINTABLE)
    for name in registry.CHECKPOINTABLE:
        cls = registry.import_listed(name)
        assert checkpoint.REGISTRY[name] is cls and cls._checkpoint_name == name
    with pytest.raises(KeyError):
        registry.import_listed("bayesgrasp.cli.__main__")


def test_a_listed_name_cannot_be_taken_by_another_class() -> None:
    import bayesgrasp.planning.posterior  # noqa: F401  (the listed class is registered first)

    with pytest.raises(ValueError, match="listed for bayesgrasp.planning.posterior:GraspModel"):
        register_checkpointable("GraspModel")(type("GraspModel", (nn.Module,), {}))
    assert "bayesgrasp.cli.__main__" not in {c.__module__ for c in checkpoint.REGISTRY.values()}


def test_checkpoint_imports_no_estimator_module() -> None:
    # checkpoint <-> embeddings/ensembles/estimators was an import cycle; the registry imports lazily.
    for module in (checkpoint, sys.modules["bayesgrasp.models.registry"]):
        tree = ast.parse(Path(module.__file__).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        imported |= {f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
                     for a in n.names}
        assert not {m for m in imported if re.match(r"bayesgrasp\.nre\.(embeddings|ensembles|estimators)", m)}
