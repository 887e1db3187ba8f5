"""Checkpoints: a state dict plus a JSON description that rebuilds the module.

``save(module, path, config)`` writes two files:

- ``<path>.pt``: the module's ``state_dict()`` only (tensors, no pickled code),
  read back with ``torch.load(weights_only=True)``;
- ``<path>.json``: ``{"format_version": 2, "class": <registered name>,
  "module": <defining module>, "config": <constructor config>,
  "bayesgrasp_version": ..., "sha256": <hash of the .pt>, "created": <UTC ISO
  time>, "checksum": ..., "checksum_parts": {...}}``.

``checksum`` (:func:`content_checksum`) is the sha256 of a canonical
serialisation (sorted keys, no whitespace) of the JSON minus the fields
:data:`UNCHECKED_FIELDS` (``checksum`` itself, ``checksum_parts`` and the
``created`` timestamp, which has no effect on the module).  It therefore
covers the class, its module, the whole config (for a
:class:`~bayesgrasp.planning.posterior.GraspModel`, the planning parameters
``max_opening``, ``fingertip_offset``, the prior box... too), the format and
bayesgrasp versions and ``sha256``, the weights' hash.  ``checksum_parts``
records a short digest per top-level field (per key of ``config``), only so
that a refusal can say which fields were edited.

``load(path)`` verifies the JSON against its ``checksum`` and the ``.pt``
against its ``sha256`` (a changed file of either kind is refused with a
:class:`CheckpointError` naming the file and what differs); the shipped
models in ``bayesgrasp/models/`` are in addition checked against the
checksums pinned in :mod:`bayesgrasp.models`.  It then looks the class up in
the explicit list :data:`bayesgrasp.models.registry.CHECKPOINTABLE` (an
allow-list: a checkpoint cannot name arbitrary code, and the JSON's
``module`` must be the one listed for its class, or the file is refused
before anything is imported), rebuilds the module from its config and loads
the weights strictly.

Older checkpoints (``format_version`` 1, whose checksum covered the weights
only) are refused, with a message saying how to re-save them:
:func:`upgrade` rewrites such a JSON in the current format once its weights
are verified and its config rebuilds a matching module.  Format 1 never
protected the config, so check it before upgrading.

A registered class either has a classmethod ``from_config(config)`` (and,
ideally, a method ``get_config()``, used when ``save`` is not given a config)
or is rebuilt as ``cls(**config)``.  Nested modules are stored as
``{"class": name, "module": ..., "config": {...}}`` via
:func:`module_to_config` / :func:`module_from_config`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from bayesgrasp.models import registry as _registry

FORMAT_VERSION = 2
"""The format :func:`save` writes and :func:`load` reads."""

UNCHECKED_FIELDS: frozenset[str] = frozenset({"checksum", "checksum_parts", "created"})
"""JSON fields that :func:`content_checksum` leaves out: the checksum's own
fields and the creation time (no effect on the module)."""

REGISTRY: dict[str, type[nn.Module]] = {}
"""Registered name -> class, filled by :func:`register_checkpointable` as modules
are imported.  :func:`load` rebuilds only these classes, and imports a module
only from the explicit list :data:`bayesgrasp.models.registry.CHECKPOINTABLE`."""

_M = TypeVar("_M", bound=type[nn.Module])


class CheckpointError(ValueError):
    """A checkpoint is unreadable, tampered with, or does not match its config."""


def register_checkpointable(name: str) -> Callable[[_M], _M]:
    """Class decorator: allow ``load`` to rebuild this class under ``name``.

    A name in :data:`bayesgrasp.models.registry.CHECKPOINTABLE` can only be taken
    by the class listed there; a class of another name is loadable only in a
    process that has already imported (and so registered) it.

    Raises:
        ValueError: ``name`` is empty, already taken by another class, or
            listed for another class.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")

    def decorate(cls: _M) -> _M:
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
            raise TypeError(f"register_checkpointable({name!r}) needs an nn.Module subclass")
        listed = _registry.listed_location(name)
        if listed is not None and listed != (cls.__module__, cls.__qualname__):
            raise ValueError(
                f"checkpoint name {name!r} is listed for {listed[0]}:{listed[1]} in "
                f"bayesgrasp.models.registry, not {cls.__module__}:{cls.__qualname__}"
            )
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


def _resolve_class(name: Any, module: Any = None) -> type[nn.Module]:
    """The registered class for checkpoint name ``name`` whose JSON records ``module``.

    Only the module that :data:`bayesgrasp.models.registry.CHECKPOINTABLE` lists
    for ``name`` is ever imported, and only after ``module`` (if given) was
    checked to be that module; an unlisted name must already be registered.

    Raises:
        CheckpointError: unknown class, a module other than the class's own,
            or a listed module that does not register the listed class.
    """
    if not isinstance(name, str):
        raise CheckpointError(f"checkpoint class must be a string, got {name!r}")
    if module is not None and not isinstance(module, str):
        raise CheckpointError(f"checkpoint module must be a string, got {module!r}")
    listed = _registry.listed_location(name)
    cls = REGISTRY.get(name)
    if listed is not None:
        if module is not None and module != listed[0]:
            raise CheckpointError(
                f"checkpoint class {name!r} is recorded with module {module!r}, but "
                f"bayesgrasp.models.registry lists it in {listed[0]!r}; refused (nothing imported)"
            )
        if cls is None:
            try:
                _registry.import_listed(name)
            except (ImportError, AttributeError) as err:
                raise CheckpointError(f"cannot import the checkpoint class {name!r} listed as "
                                      f"{listed[0]}:{listed[1]}: {err}") from err
            cls = REGISTRY.get(name)
        if cls is None or (cls.__module__, cls.__qualname__) != listed:
            raise CheckpointError(f"{listed[0]}:{listed[1]} is not registered as checkpoint class {name!r}")
        return cls
    if cls is None:
        loadable = sorted(set(_registry.CHECKPOINTABLE) | set(REGISTRY))
        where = f" (module {module!r})" if module is not None else ""
        raise CheckpointError(
            f"unknown checkpoint class {name!r}{where}: not in bayesgrasp.models.registry nor registered "
            f"in this process; refused (nothing imported). Loadable: {loadable}"
        )
    if module is not None and module != cls.__module__:
        raise CheckpointError(
            f"checkpoint class {name!r} is recorded with module {module!r}, but it is registered "
            f"from {cls.__module__!r}; refused (nothing imported)"
        )
    return cls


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
    cls = _resolve_class(name, module)
    if not isinstance(config, dict):
        raise CheckpointError(f"config for {name!r} must be a dict, got {type(config).__name__}")
    from_config = getattr(cls, "from_config", None)
    try:
        return from_config(config) if from_config is not None else cls(**config)
    except CheckpointError:
        raise  # a nested module's refusal, already explicit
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


def _canonical(value: Any) -> bytes:
    """The canonical JSON bytes of ``value``: sorted keys, no whitespace, ASCII."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def content_checksum(meta: dict[str, Any]) -> str:
    """sha256 (hex) of the canonical serialisation of ``meta`` minus :data:`UNCHECKED_FIELDS`.

    ``meta`` is a checkpoint's parsed JSON; its ``sha256`` field (the weights'
    hash) is part of what is hashed, so the checksum covers the weights too.
    Key order and whitespace do not matter; any change of a value does (an
    int ``1`` and a float ``1.0`` differ).
    """
    return hashlib.sha256(_canonical({k: v for k, v in meta.items() if k not in UNCHECKED_FIELDS})).hexdigest()


def _checksum_parts(meta: dict[str, Any]) -> dict[str, str]:
    """Short digests of each checked field (each key of ``config``): what a refusal names."""
    parts: dict[str, str] = {}
    for key, value in meta.items():
        if key in UNCHECKED_FIELDS:
            continue
        if key == "config" and isinstance(value, dict):
            for sub, sub_value in value.items():
                parts[f"config.{sub}"] = hashlib.sha256(_canonical(sub_value)).hexdigest()[:16]
        else:
            parts[key] = hashlib.sha256(_canonical(value)).hexdigest()[:16]
    return parts


def _changed_fields(meta: dict[str, Any]) -> str:
    """``'changed: a, b; added: c; removed: d'`` against the JSON's ``checksum_parts``."""
    recorded = meta.get("checksum_parts")
    if not isinstance(recorded, dict):
        return "which fields changed is unknown (no checksum_parts)"
    now = _checksum_parts(meta)
    groups = (
        ("changed", sorted(k for k in now.keys() & recorded.keys() if now[k] != recorded[k])),
        ("added", sorted(now.keys() - recorded.keys())),
        ("removed", sorted(recorded.keys() - now.keys())),
    )
    text = "; ".join(f"{label}: {', '.join(keys)}" for label, keys in groups if keys)
    return text or "the fields match their recorded digests, so checksum or checksum_parts was edited"


def _with_checksum(meta: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in meta.items() if k not in ("checksum", "checksum_parts")}
    out["checksum_parts"] = _checksum_parts(out)
    out["checksum"] = content_checksum(out)
    return out


def _write_json(json_path: Path, meta: dict[str, Any]) -> None:
    atomic_write(json_path, lambda f: f.write(json.dumps(meta, indent=2, sort_keys=True) + "\n"), binary=False)


def save(
    module: nn.Module,
    path: str | os.PathLike[str],
    config: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write ``<path>.pt`` (state dict) and ``<path>.json`` (how to rebuild it, checksummed).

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
    _write_json(json_path, _with_checksum(meta))
    return pt_path, json_path


def _read_json(json_path: Path) -> dict[str, Any]:
    if not json_path.exists():
        raise FileNotFoundError(f"no checkpoint metadata at {json_path}")
    try:
        meta = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{json_path} is not valid JSON: {err}") from err
    if not isinstance(meta, dict):
        raise CheckpointError(f"{json_path} must hold a JSON object")
    return meta


def _upgrade_hint(json_path: Path) -> str:
    stem = str(json_path.with_suffix(""))
    return (
        f"re-save it in the current format with "
        f"`python -c \"from bayesgrasp.models.checkpoint import upgrade; upgrade({stem!r})\"` "
        "after checking its config (format 1 did not checksum the config), "
        "or load it with the bayesgrasp that wrote it and save it again"
    )


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``<path>.json`` after checking its format version, fields and checksum.

    Raises:
        FileNotFoundError: no such JSON.
        CheckpointError: not a JSON object; ``format_version`` other than
            :data:`FORMAT_VERSION` (format 1: with how to re-save it); a
            required field missing; or the content does not match its
            ``checksum`` (the message names the fields that changed).
    """
    _, json_path = _paths(path)
    meta = _read_json(json_path)
    version = meta.get("format_version")
    if version == 1:
        raise CheckpointError(
            f"{json_path} has format_version 1 (written by an older bayesgrasp: its checksum covers "
            f"the weights only, not the class and config in this JSON), which this bayesgrasp "
            f"({_version()}) refuses; {_upgrade_hint(json_path)}"
        )
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{json_path} has format_version {version!r}; this bayesgrasp "
            f"({_version()}) reads format_version {FORMAT_VERSION} only"
        )
    for key in ("class", "module", "config", "sha256", "checksum"):
        if key not in meta:
            raise CheckpointError(f"{json_path} lacks the field {key!r}")
    digest = content_checksum(meta)
    if digest != meta["checksum"]:
        raise CheckpointError(
            f"{json_path} was changed after it was saved: its content has checksum {digest}, the file "
            f"records {meta['checksum']} ({_changed_fields(meta)}); a checkpoint's class, config and "
            "weights' hash cannot be edited: save the module again to record a new configuration"
        )
    return meta


def _check_shipped_pin(json_path: Path, meta: dict[str, Any]) -> None:
    """A shipped model's JSON (in ``bayesgrasp/models``) must carry the checksum pinned there."""
    from bayesgrasp.models import pinned_checksum

    pin = pinned_checksum(json_path)
    if pin is not None and meta["checksum"] != pin:
        raise CheckpointError(
            f"{json_path} records checksum {meta['checksum']}, bayesgrasp pins {pin} for this shipped "
            "model (file replaced; update the pin in bayesgrasp/models/__init__.py if on purpose)"
        )


def _verify_weights(pt_path: Path, json_path: Path, meta: dict[str, Any]) -> None:
    if not pt_path.exists():
        raise FileNotFoundError(f"no checkpoint weights at {pt_path}")
    digest = _sha256(pt_path)
    if digest != meta["sha256"]:
        raise CheckpointError(
            f"checksum mismatch for {pt_path}: file sha256 {digest}, "
            f"{json_path.name} records {meta['sha256']} (file corrupted or replaced)"
        )


def _build_checked(meta: dict[str, Any], json_path: Path) -> nn.Module:
    try:
        return _build(meta["class"], meta["config"], meta["module"])
    except CheckpointError as err:
        raise CheckpointError(f"{json_path}: {err}") from err


def _read_state(pt_path: Path, map_location: str | torch.device) -> dict[str, torch.Tensor]:
    state = torch.load(pt_path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict):
        raise CheckpointError(f"{pt_path} does not hold a state dict")
    return state


def _build_for_state(meta: dict[str, Any], json_path: Path, pt_path: Path, state: dict[str, torch.Tensor]) -> nn.Module:
    """The module of ``meta``, built only once its config is known to match the weights ``state``.

    A probe is built first on the meta device (no memory), stopped as soon as it
    registers more parameters than the weights could fill, and compared with
    ``state``; so a config with absurd sizes (a hand-edited JSON whose checksum
    was recomputed: ``hidden`` 10**9, ``n_blocks`` 10**6) is refused at once
    instead of exhausting memory or running for minutes.
    """
    limit = 2 * len(state) + 16
    count = 0

    def count_parameters(module: nn.Module, name: str, param: object) -> None:
        nonlocal count
        count += 1
        if count > limit:
            raise CheckpointError(f"its config builds more than {limit} parameters, but {pt_path.name} holds "
                                  f"{len(state)} tensors: config and weights do not match")

    handle = nn.modules.module.register_module_parameter_registration_hook(count_parameters)
    try:
        with torch.device("meta"):
            probe: nn.Module | None = _build_checked(meta, json_path)
    except (RuntimeError, NotImplementedError):
        probe = None  # a class that cannot be built on the meta device: checked after the real build
    finally:
        handle.remove()
    if probe is not None:
        _check_keys(probe, state, str(pt_path))
    try:
        module = _build_checked(meta, json_path)
    except (RuntimeError, MemoryError) as err:
        raise CheckpointError(f"{json_path}: cannot build the module its config describes "
                              f"({type(err).__name__}: {err})") from err
    _check_keys(module, state, str(pt_path))
    return module


def load(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild a module saved by :func:`save` and load its weights.

    The JSON is verified against its own ``checksum`` (and, for a shipped
    model, against the checksum pinned in :mod:`bayesgrasp.models`) and the
    weights against the ``sha256`` it records, before any module is imported
    or built.

    Raises:
        FileNotFoundError: either file is missing.
        CheckpointError: unknown or older format_version (see :func:`upgrade`),
            edited JSON, checksum mismatch of the weights, a class or module
            not in :data:`bayesgrasp.models.registry.CHECKPOINTABLE` (nor
            registered), missing/unexpected keys or shapes.
    """
    pt_path, json_path = _paths(path)
    meta = read_metadata(path)
    _check_shipped_pin(json_path, meta)
    _verify_weights(pt_path, json_path, meta)
    state = _read_state(pt_path, map_location)
    module = _build_for_state(meta, json_path, pt_path, state)
    float_dtypes = {v.dtype for v in state.values() if v.is_floating_point()}
    if len(float_dtypes) == 1:
        # Keep a float64 model float64 (load_state_dict would cast to float32).
        module = module.to(float_dtypes.pop())
    module.load_state_dict(state, strict=True)
    return module


def upgrade(path: str | os.PathLike[str]) -> Path:
    """Rewrite a format-1 checkpoint's JSON in the current format (checksummed); the ``.pt`` is untouched.

    Format 1 recorded the weights' sha256 only, so nothing vouches for its
    class and config: check them before upgrading.  The upgrade verifies the
    weights against the recorded sha256 and that the config rebuilds (from a
    class in :data:`bayesgrasp.models.registry.CHECKPOINTABLE`) a module with the
    state dict's keys and shapes, then keeps every field (``created`` and
    ``bayesgrasp_version`` too) and adds ``checksum`` / ``checksum_parts``.
    A JSON already in the current format is verified and left as it is.

    Returns:
        The JSON's path.

    Raises:
        FileNotFoundError: either file is missing.
        CheckpointError: an unknown format_version, a missing field, weights
            that do not match, or a config that does not rebuild them.
    """
    pt_path, json_path = _paths(path)
    meta = _read_json(json_path)
    if meta.get("format_version") == FORMAT_VERSION:
        read_metadata(path)
        return json_path
    if meta.get("format_version") != 1:
        raise CheckpointError(f"{json_path} has format_version {meta.get('format_version')!r}; "
                              f"upgrade reads format_version 1 only")
    for key in ("class", "module", "config", "sha256"):
        if key not in meta:
            raise CheckpointError(f"{json_path} lacks the field {key!r}")
    _verify_weights(pt_path, json_path, meta)
    _build_for_state(meta, json_path, pt_path, _read_state(pt_path, "cpu"))
    _write_json(json_path, _with_checksum(dict(meta, format_version=FORMAT_VERSION)))
    return json_path


def _version() -> str:
    from bayesgrasp import __version__

    return __version__
