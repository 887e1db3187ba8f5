"""Shared by the perception tests: VGN's circle of camera views around the workspace."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.geometry.transforms import look_at


def _vgn_views(n: int = 6, radius: float = 0.6, polar_deg: float = 30.0) -> np.ndarray:
    """``(n, 4, 4)`` T_world_camera: VGN's circle of views aimed at (0.15, 0.15, 0)."""
    target = np.array([0.15, 0.15, 0.0])
    polar = np.deg2rad(polar_deg)
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = target + radius * np.array([np.sin(polar) * np.cos(a), np.sin(polar) * np.sin(a), np.cos(polar)])
        out.append(look_at(eye, target))
    return np.stack(out)


@pytest.fixture(scope="session")
def vgn_views():
    """``vgn_views(n=6, radius=0.6, polar_deg=30.0) -> (n, 4, 4)`` camera poses on VGN's circle."""
    return _vgn_views
