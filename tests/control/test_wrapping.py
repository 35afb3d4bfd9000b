"""The wrap controller's pieces on synthetic clouds: the free-edge grasps, the goal angles read
from the inferred goal, and the waypoints' geometry."""

import math

import numpy as np
import pytest

from deformernet.control.wrapping import (
    WrapConfig,
    free_edge_grasps,
    goal_angles,
    wrap_waypoints,
)
from deformernet.sim import wrapping_scene as ws


def flat_sheet(yaw_deg: float = 0.0, n: int = 1500, seed: int = 0) -> np.ndarray:
    """Points on the sheet's top face as it lies in the scene (x in +-3 cm, y from -7 to +3 cm,
    z 3 mm), turned about the vessel's centre by `yaw_deg`."""
    rng = np.random.default_rng(seed)
    p = np.column_stack(
        [rng.uniform(-0.03, 0.03, n), rng.uniform(-0.07, 0.03, n), np.full(n, 0.003)]
    )
    t = math.radians(yaw_deg)
    rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    return p @ rot.T


@pytest.mark.parametrize("yaw", [0.0, 4.0, -4.0])
def test_the_grasps_are_on_the_free_edge_inset_from_its_ends(yaw):
    cloud = flat_sheet(yaw)
    t = math.radians(yaw)
    vessel = ws.Vessel(center=(0, 0, 0.015), axis=(math.cos(t), math.sin(t), 0), radius=0.01)
    g = free_edge_grasps(cloud, vessel)
    # in the sheet's own frame: on the free (-y) end, 1 cm inside each side, arm 0's lower in x
    local = g @ np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    assert np.all(local[:, 1] < -0.07 + 0.005), local
    np.testing.assert_allclose(np.sort(local[:, 0]), [-0.02, 0.02], atol=0.006)
    assert local[0, 0] < local[1, 0]


def test_goal_angles_follow_the_arclength_to_the_free_edge():
    cloud = flat_sheet()
    g = free_edge_grasps(cloud, ws.VESSEL)
    ang = goal_angles(ws.VESSEL, cloud, g)
    # the free edge is 7 cm out from below the axis; the goal keeps arclength on the sheet's
    # middle layer (r + 2 mm offset; a top-face cloud has no depth): about 7 / 1.2 rad
    s = -g[:, 1]
    expect = np.minimum(s / (ws.VESSEL.radius + ws.WRAP_OFFSET), ws.MAX_WRAP_ANGLE)
    assert np.all(ang > math.pi) and np.all(ang < 2.5 * math.pi)
    np.testing.assert_allclose(ang, expect, atol=math.radians(25))


def test_waypoints_run_on_circles_round_the_axis_and_stay_above_the_table():
    cfg = WrapConfig()
    g = np.array([[-0.02, -0.07, 0.003], [0.02, -0.07, 0.003]])
    ang = np.radians([300.0, 300.0])
    wp = wrap_waypoints(ws.VESSEL, g, ang, cfg)
    assert wp.shape == (len(cfg.fractions), 2, 3)
    c = np.asarray(ws.VESSEL.center)
    for k, (f, stand) in enumerate(zip(cfg.fractions, cfg.standoff_mm, strict=True)):
        rel = wp[k] - c
        np.testing.assert_allclose(wp[k, :, 0], g[:, 0])  # each keeps its place along the axis
        high = wp[k, :, 2] > cfg.min_height_mm / 1e3 + 1e-9
        r = np.hypot(rel[:, 1], rel[:, 2])
        np.testing.assert_allclose(r[high], ws.VESSEL.radius + stand / 1e3, atol=1e-9)
        t = np.arctan2(-rel[:, 1], -rel[:, 2]) % (2 * math.pi)  # from below, towards -y
        np.testing.assert_allclose(t[high], (f * ang[high]) % (2 * math.pi), atol=1e-6)
    assert wp[..., 2].min() >= cfg.min_height_mm / 1e3 - 1e-12
    assert wp[-1, 0, 1] > c[1]  # the last waypoint is past the top, on the far (+y) side


def test_bad_waypoint_options_are_refused_in_one_line():
    with pytest.raises(ValueError, match="--wrap.standoff-mm: one per --wrap.fractions"):
        WrapConfig(fractions=(0.5, 1.0), standoff_mm=(10.0,)).validate()
    with pytest.raises(ValueError, match="--wrap.fractions: must increase"):
        WrapConfig(fractions=(0.5, 0.4), standoff_mm=(10.0, 9.0)).validate()
    with pytest.raises(ValueError, match="cloud: expected at least 8 points"):
        free_edge_grasps(np.zeros((3, 3)), ws.VESSEL)
