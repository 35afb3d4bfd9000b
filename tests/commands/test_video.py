"""`deformernet servo-video`: the goal drawn in red over the camera view, the grasp chosen from
the clouds by default, and a two-arm model recorded with both arms."""

import imageio.v3 as iio
import numpy as np
import pytest

from deformernet.commands.video import ServoVideoConfig, servo_video
from deformernet.sim.objects import ObjectChoice
from tests.commands._helpers import two_arm_episode_options


def red_pixels(frame: np.ndarray) -> int:
    return int(((frame[..., 0] > 200) & (frame[..., 1] < 80) & (frame[..., 2] < 80)).sum())


def test_servo_video_frames_show_the_goal_in_red(tmp_path):
    cfg = ServoVideoConfig(out=tmp_path / "ep.gif", object=ObjectChoice(target_vertices=150))
    summary = servo_video(cfg, policy=lambda c, g: np.zeros(3))
    frames = iio.imread(tmp_path / "ep.gif", index=None)
    assert frames.ndim == 4 and frames.shape[0] >= 1
    assert red_pixels(frames[0]) > 50  # goal points drawn
    assert summary["stop_reason"] == "no_progress_small_action"
    assert summary["mp_method"] == "predictor"  # the default grasp: from the clouds


def test_a_two_arm_model_is_recorded_with_both_arms(tmp_path):
    cfg = two_arm_episode_options(ServoVideoConfig, tmp_path / "two.gif")
    summary = servo_video(cfg)
    assert summary["arms"] == 2 and summary["mp_method"] == "pair-alternate"
    assert summary["steps"] >= 1
    frames = iio.imread(tmp_path / "two.gif", index=None)
    assert frames.shape[0] >= summary["steps"] + 1  # every observation
    cfg.grasp.mp_method = "keypoint"
    with pytest.raises(ValueError, match="--mp-method keypoint: chooses one point"):
        servo_video(cfg)
