"""plan() with generator=0 on a fixed cloud plans what the member-by-member code planned (issue 16).

The "before" values were recorded with the code of commit 7e81daa (the ensemble
evaluated member by member), run from a git worktree of that commit with
PYTHONPATH pointing at it; the batched ensemble must reproduce them up to float
round-off: the same best grasp (pose within 1e-4) and the same rank order of the
ten optimised starts.  They were planned with plan()'s settings of that time, the
rejection prior sampler and 50 optimiser steps, which the test passes explicitly (the
defaults are the envelope sampler and 25 steps since; docs/BENCHMARKS.md section 12).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.models import load_default_grasp_model, load_grasp_model
from bayesgrasp.planning import plan

#: dof -> (best h, start_index of the ranked starts, ranked values) from commit 7e81daa.
BEFORE = {
    4: ([0.14107725440825347, 0.1659880044760641, 0.1733428940176214, -0.001988801591659712, -0.999998022332159],
        [0, 2, 4, 1, 5, 7, 8, 9, 3, 6],
        [3.094796, 3.092893, 3.092799, 3.074759, 3.069279, 3.051178, 2.980518, 2.9646, 2.941968, 2.902969]),
    6: ([0.112594100314736, 0.1072018362385177, 0.13783333443057363, -0.3866042352936775, -0.7510687497107796, -0.5293832439525652, -0.07865290511567938],
        [6, 0, 4, 8, 5, 1, 3, 9, 7, 2],
        [5.224605, 5.002497, 4.939909, 4.931399, 4.712732, 4.687463, 4.439838, 4.155377, 4.139722, 4.116036]),
}


def recorded_model(dof: int):
    """The model the values were recorded with: the defaults of that time are ``grasp6_r0`` and ``grasp4_r0`` now."""
    return load_grasp_model(6, "grasp6_r0") if dof == 6 else load_grasp_model(4, "grasp4_r0")


def cloud() -> np.ndarray:
    """A box of 4 x 6 x 8 cm on the table, seen from above and one side: (2200, 3) workspace points."""
    rng = np.random.default_rng(16)
    table = np.column_stack([rng.uniform(0.02, 0.28, 1200), rng.uniform(0.02, 0.28, 1200), np.full(1200, 0.05)])
    top = np.column_stack([rng.uniform(0.13, 0.17, 500), rng.uniform(0.11, 0.17, 500), np.full(500, 0.13)])
    side = np.column_stack([rng.uniform(0.13, 0.17, 500), np.full(500, 0.11), rng.uniform(0.05, 0.13, 500)])
    return np.concatenate([table, top, side]) + rng.normal(0, 0.001, (2200, 3))


@pytest.mark.parametrize("dof", [4, 6])
def test_plan_matches_the_member_by_member_code(dof: int) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as recorded
    try:
        result = plan(cloud(), recorded_model(dof), generator=0, prior_sampler="rejection", steps=50)
    finally:
        torch.set_num_threads(threads)
    h, start_index, values = BEFORE[dof]
    assert float(np.abs(result.best.h.numpy() - np.array(h)).max()) < 1e-4
    assert result.map_result.start_index.tolist() == start_index
    assert abs(float(result.map_result.values[0]) - values[0]) < 1e-3


@pytest.mark.parametrize("dof", [4, 6])
def test_shipped_posterior_evaluates_an_empty_batch(dof: int) -> None:
    from bayesgrasp.planning.posterior import GraspPosterior

    post = GraspPosterior.from_model(load_default_grasp_model(dof), cloud(), rng=0)
    empty = torch.zeros(0, 5 if dof == 4 else 7, dtype=torch.float64)
    assert post.log_prob(empty).shape == (0,)
    assert post.log_ratio(empty).shape == (0,)
    h = post.posterior.sample_prior(3, generator=0)
    assert post.log_prob(h).shape == (3,) and bool(torch.isfinite(post.log_prob(h)).all())
