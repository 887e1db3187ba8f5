"""Arm pictures and films: frames recorded while stepping, written as an animated GIF."""

import numpy as np
import pytest

from bayesgrasp.sim import World
from bayesgrasp.sim.arm import Arm, UR5Arm
from bayesgrasp.sim.gripper import PandaHand
from bayesgrasp.viz.arm_frames import FrameRecorder, render_arm, save_gif


def test_recorder_films_a_motion_into_a_gif(tmp_path):
    from PIL import Image

    with World() as world:
        arm = Arm(world, UR5Arm(), PandaHand())
        rec = FrameRecorder(world, width=80, height=60, every=30)
        home = np.asarray(arm.spec.home)
        steps, _ = arm.follow(np.stack([home, home + 0.5]), step_hook=rec)
    assert len(rec.frames) == -(-steps // 30)
    assert rec.frames[0].shape == (60, 80, 3) and not np.array_equal(rec.frames[0], rec.frames[-1])  # it moved
    path = save_gif(rec.frames, tmp_path / "arm.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == len(rec.frames) and im.size == (80, 60)
    with pytest.raises(ValueError, match="empty"):
        save_gif([], tmp_path / "none.gif")
    with pytest.raises(ValueError, match="every"):
        FrameRecorder(world, every=0)


def test_render_arm_frames_match_the_arm():
    spec = UR5Arm()
    rgb, frames = render_arm(spec, width=64, height=48)
    assert rgb.shape == (48, 64, 3)
    assert [k for k in frames if k.startswith("joint")] == [f"joint {i}" for i in range(1, 7)]
    np.testing.assert_allclose(frames["base"], spec.T_world_base)
    # The grasp frame is the flange's, moved by the hand's TCP offset along its z.
    np.testing.assert_allclose(frames["tcp"], frames["flange"] @ PandaHand().T_flange_tcp, atol=1e-9)
