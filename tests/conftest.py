"""Shared test configuration.

Tests run single-threaded per process (the CI machine has 2 cores); each test
builds its own generators from explicit seeds.
"""

import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_generation_config() -> dict:
    """The smallest dataset-engine configuration (two blocks, a 64 x 48 camera, 64 points); read-only."""
    return {
        "name": "tiny",
        "scene": {"kind": "packed", "objects": "blocks", "n_objects": 2},
        "camera": {"preset": "benchmark", "scale": 0.1},
        "point_cloud": {"n_points": 64},
        "proposal": {"type": "mixture", "components": [{"type": "uniform"}, {"type": "surface"}]},
    }
