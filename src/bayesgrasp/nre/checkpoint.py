"""Checkpoints: a state dict plus a JSON description that rebuilds the module.

``save(module, path, config)`` writes two files:

- ``<path>.pt``: the module's ``state_dict()`` only (tensors, no pickled code),
  read back with ``torch.load(weights_only=True)``;
- ``<path>.json``: ``{"format_version": 1, "class": <registered name>,
  "module": <defining module>, "config": <constructor config>, "bayesgrasp_version": ..., "sha256": <hash of
  the .pt>, "created": <UTC ISO time>}``.

``load(path)`` looks the class name up in :data:`REGISTRY` (an allow-list: a
checkpoint cannot name arbitrary code), rebuilds the module from its config,
verifies the checksum and loads the weights strictly.

A registered class either has a classmethod ``from_config(config)`` (and,
ideally, a method ``get_config()``, used when ``save`` is not given a config)
or is rebuilt as ``cls(**config)``.  Nested modules are stored as
``{"class": name, "config": {...}}`` via :func:`module_to_config` /
:func:`module_from_config`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

FORMAT_VERSION = 1

REGISTRY: dict[str, type[nn.Module]] = {}
"""Registered name -> class.  Only these classes can be rebuilt by :func:`load`."""

_M = TypeVar("_M", bound=type[nn.Module])


class CheckpointError(ValueError):
    """A checkpoint is unreadable, tampered with, or does not match its config."""


def register_checkpointable(name: str) -> Callable[[_M], _M]:
    """Class decorator: allow ``load`` to rebuild this class under ``name``.

    Raises:
        ValueError: ``name`` is empty or already taken by another class.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")

    def decorate(cls: _M) -> _M:
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
            raise TypeError(f"register_checkpointable({name!r}) needs an nn.Module subclass")
        other = REGISTRY.get(name)
        # Re-registering the same qualified class (module reload) is harmless.
        if other is not None and (other.__module__, other.__qualname__) != (
            cls.__module__,
            cls.__qualname__,
        ):
            raise ValueError(
                f"checkpoint name {name!r} is already registered to "
                f"{other.__module__}.{other.__qualname__}"
            )
        REGISTRY[name] = cls
        cls._checkpoint_name = name  # type: ignore[attr-defined]
        return cls

    return decorate


def _ensure_registered(name: str, module: str | None = None) -> None:
    # Importing a module runs its decorators; done lazily to avoid import cycles.
    from bayesgrasp.nre import embeddings, ensembles, estimators  # noqa: F401

    # A class registered elsewhere in bayesgrasp (e.g. perception's occupancy
    # network) is found through the module recorded at save time.  Only
    # bayesgrasp's own modules are imported; the registry stays the allow-list.
    if name not in REGISTRY and isinstance(module, str) and module.startswith("bayesgrasp."):
        try:
            importlib.import_module(module)
        except ImportError:
            pass


def registered_name(module: nn.Module) -> str:
    """The registry name of ``module``'s class.

    Raises:
        TypeError: the class (exactly, not a subclass) is not registered.
    """
    name = getattr(type(module), "_checkpoint_name", None)
    if name is None or REGISTRY.get(name) is not type(module):
        raise TypeError(
            f"{type(module).__name__} is not a registered checkpointable class; "
            "decorate it with @register_checkpointable(name)"
        )
    return name


def module_to_config(module: nn.Module) -> dict[str, Any]:
    """``{"class": name, "config": module.get_config()}`` for a nested module.

    Raises:
        TypeError: the class is unregistered or has no ``get_config``.
    """
    name = registered_name(module)
    get_config = getattr(module, "get_config", None)
    if get_config is None:
        raise TypeError(f"{type(module).__name__} has no get_config(); pass config explicitly")
    return {"class": name, "module": type(module).__module__, "config": get_config()}


def _build(name: str, config: dict[str, Any], module: str | None = None) -> nn.Module:
    _ensure_registered(name, module)
    cls = REGISTRY.get(name)
    if cls is None:
        raise CheckpointError(
            f"unknown checkpoint class {name!r}; registered: {sorted(REGISTRY)}"
        )
    if not isinstance(config, dict):
        raise CheckpointError(f"config for {name!r} must be a dict, got {type(config).__name__}")
    from_config = getattr(cls, "from_config", None)
    try:
        return from_config(config) if from_config is not None else cls(**config)
    except (TypeError, ValueError, KeyError) as err:
        raise CheckpointError(f"cannot rebuild {name!r} from config {config!r}: {err}") from err


def module_from_config(spec: dict[str, Any]) -> nn.Module:
    """Inverse of :func:`module_to_config`."""
    if not isinstance(spec, dict) or "class" not in spec or "config" not in spec:
        raise CheckpointError(f"module spec must be {{'class': ..., 'config': ...}}, got {spec!r}")
    return _build(spec["class"], spec["config"], spec.get("module"))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write(path: str | os.PathLike[str], write: Callable[[Any], None], binary: bool = True) -> None:
    """Write ``path`` via a temporary file in the same folder, then rename.

    A crash mid-write leaves the previous file intact, never a truncated one.
    ``write`` receives the open temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    p = Path(path)
    # Accept the stem or either file name.
    if p.suffix in (".pt", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".pt"), p.with_name(p.name + ".json")


def _check_keys(module: nn.Module, state: dict[str, torch.Tensor], what: str) -> None:
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{what}: state dict does not match the module built from its config "
            f"(missing keys {missing}, unexpected keys {unexpected})"
        )
    for key, value in expected.items():
        if tuple(state[key].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{what}: {key} has shape {tuple(state[key].shape)}, "
                f"the config builds {tuple(value.shape)}"
            )


def save(
    module: nn.Module,
    path: str | os.PathLike[str],
    config: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write ``<path>.pt`` (state dict) and ``<path>.json`` (how to rebuild it).

    Args:
        module: an instance of a registered class.
        path: file stem; a trailing ``.pt`` / ``.json`` is dropped.
        config: constructor config (JSON-serialisable); default
            ``module.get_config()``.  It is checked at save time by rebuilding
            the module and comparing state-dict keys and shapes, so a bad
            config fails here rather than at load.

    Returns:
        (pt_path, json_path).

    Raises:
        TypeError: unregistered class, or config not JSON-serialisable.
        CheckpointError: the config does not rebuild a matching module.
    """
    name = registered_name(module)
    if config is None:
        get_config = getattr(module, "get_config", None)
        if get_config is None:
            raise TypeError(f"{type(module).__name__} has no get_config(); pass config")
        config = get_config()
    if not isinstance(config, dict):
        raise TypeError(f"config must be a dict, got {type(config).__name__}")
    try:
        config_text = json.dumps(config)
    except (TypeError, ValueError) as err:
        raise TypeError(f"config must be JSON-serialisable: {err}") from err
    config = json.loads(config_text)  # exactly what load will see
    state = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
    _check_keys(_build(name, config, type(module).__module__), state, f"save({name!r})")

    pt_path, json_path = _paths(path)
    atomic_write(pt_path, lambda f: torch.save(state, f))
    meta = {
        "format_version": FORMAT_VERSION,
        "class": name,
        "module": type(module).__module__,
        "config": config,
        "bayesgrasp_version": _version(),
        "sha256": _sha256(pt_path),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    atomic_write(json_path, lambda f: f.write(json.dumps(meta, indent=2, sort_keys=True)), binary=False)
    return pt_path, json_path


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``<path>.json`` after checking its format version and fields."""
    _, json_path = _paths(path)
    if not json_path.exists():
        raise FileNotFoundError(f"no checkpoint metadata at {json_path}")
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{json_path} is not valid JSON: {err}") from err
    if not isinstance(meta, dict):
        raise CheckpointError(f"{json_path} must hold a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{json_path} has format_version {version!r}; this bayesgrasp "
            f"({_version()}) reads format_version {FORMAT_VERSION} only"
        )
    for key in ("class", "config", "sha256"):
        if key not in meta:
            raise CheckpointError(f"{json_path} lacks the field {key!r}")
    return meta


def load(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild a module saved by :func:`save` and load its weights.

    Raises:
        FileNotFoundError: either file is missing.
        CheckpointError: unknown format_version or class, checksum mismatch,
            missing/unexpected keys or shapes.
    """
    pt_path, json_path = _paths(path)
    meta = read_metadata(path)
    if not pt_path.exists():
        raise FileNotFoundError(f"no checkpoint weights at {pt_path}")
    digest = _sha256(pt_path)
    if digest != meta["sha256"]:
        raise CheckpointError(
            f"checksum mismatch for {pt_path}: file sha256 {digest}, "
            f"{json_path.name} records {meta['sha256']} (file corrupted or replaced)"
        )
    module = _build(meta["class"], meta["config"], meta.get("module"))
    state = torch.load(pt_path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict):
        raise CheckpointError(f"{pt_path} does not hold a state dict")
    _check_keys(module, state, str(pt_path))
    float_dtypes = {v.dtype for v in state.values() if v.is_floating_point()}
    if len(float_dtypes) == 1:
        # Keep a float64 model float64 (load_state_dict would cast to float32).
        module = module.to(float_dtypes.pop())
    module.load_state_dict(state, strict=True)
    return module


def _version() -> str:
    from bayesgrasp import __version__

    return __version__
