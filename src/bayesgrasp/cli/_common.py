"""Checks shared by the subcommands: output paths refused before any work starts.

Each subcommand calls one of these on its ``--out`` first thing in its
``func``, so a path that cannot be written (an existing file where a folder is
wanted, a folder where a file is wanted, a file on the way to either) is
reported as one ``error:`` line by :func:`bayesgrasp.cli.main` before models
load or scenes simulate, instead of a traceback after the work is done.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["OutputPathError", "output_dir", "output_file", "output_stem"]


class OutputPathError(ValueError):
    """An output path that cannot be used; the message names the option and the path."""


def _check_parents(path: Path, what: str) -> None:
    # The nearest ancestor that exists must be a folder (mkdir(parents=True) can make the rest).
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(f"{what} {path}: {parent} is an existing file, not a folder")
            return


def output_dir(path: str | os.PathLike[str], what: str = "--out") -> Path:
    """``path`` as a folder to write into (created later by the caller if missing).

    Args:
        path: the folder.
        what: the option's name, for the message (e.g. ``"--out"``).

    Raises:
        OutputPathError: ``path`` is an existing file, or a file lies on the way to it.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{what} {path} is an existing file, not a folder: give a folder (created if missing)")
    _check_parents(path, what)
    return path


def output_file(path: str | os.PathLike[str], what: str = "--out") -> Path:
    """``path`` as a file to (over)write.

    Raises:
        OutputPathError: ``path`` is an existing folder, or a file lies where its folder should be.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{what} {path} is an existing folder, not a file: give a file name")
    _check_parents(path, what)
    return path


def output_stem(path: str | os.PathLike[str], what: str = "--out") -> Path:
    """``path`` as a checkpoint stem (``STEM.pt``, ``STEM.json``, ... are written beside it).

    Raises:
        OutputPathError: a file lies where the stem's folder should be, or ``STEM.pt`` / ``STEM.json``
            is an existing folder.
    """
    path = Path(path)
    _check_parents(path, what)
    for suffix in (".pt", ".json"):
        target = Path(str(path) + suffix)
        if target.is_dir():
            raise OutputPathError(f"{what} {path}: {target} is an existing folder, not a file")
    return path


def json_object(text: str | None, flag: str) -> dict[str, Any]:
    """The JSON object given to ``flag`` ({} for None); ValueError naming the flag otherwise."""
    if text is None or text == "":
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{flag} must be a JSON object, got {text!r}: {err}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{flag} must be a JSON object, got {text!r}")
    return value


class StageBars:
    """One tqdm bar per stage of a study, one open at a time (stages run in order).

    Call it as a study's ``progress(stage, n, total)`` callback; ``unit(stage)`` names the bar's
    unit.  Use it as a context manager so the last bar is closed.
    """

    def __init__(self, unit: Any) -> None:
        self._unit = unit
        self._bars: dict[str, Any] = {}

    def __call__(self, stage: str, n: int, total: int) -> None:
        from tqdm import tqdm

        if stage not in self._bars:
            self.close()
            self._bars[stage] = tqdm(total=total, desc=stage, unit=self._unit(stage), leave=True)
        self._bars[stage].update(n)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()

    def __enter__(self) -> StageBars:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
