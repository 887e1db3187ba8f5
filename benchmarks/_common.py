"""Helpers shared by the benchmark scripts (run as ``python benchmarks/<name>.py``)."""

from __future__ import annotations

import argparse
import platform
from pathlib import Path


def cpu_name() -> str:
    """The CPU's model name, for the machine line every benchmark prints."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def parse_kinds(parser: argparse.ArgumentParser, text: str, known: tuple[str, ...], option: str = "--kinds") -> list[str]:
    """A comma-separated list of calibrator kinds, each one of ``known`` (``parser.error`` otherwise)."""
    kinds = [k for k in text.split(",") if k]
    if not kinds or set(kinds) - set(known):
        parser.error(f"{option} must name some of {known}, got {text!r}")
    return kinds
