"""Shared test configuration.

Tests run single-threaded per process (the CI machine has 2 cores); each test
builds its own generators from explicit seeds.
"""

import os

import torch

os.environ.setdefault("MPLBACKEND", "Agg")
torch.set_num_threads(1)
