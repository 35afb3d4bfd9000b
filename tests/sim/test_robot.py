import numpy as np
import pytest

from deformernet.sim.robot import PSM, ResolvedRateController


@pytest.fixture
def psm():
    return PSM()


def test_jacobian_matches_finite_differences(psm):
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(psm.lower * 0.8, psm.upper * 0.8)
        q[2] = rng.uniform(0.05, 0.2)
        jac = psm.position_jacobian(q)
        num = np.zeros((3, 6))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            num[:, i] = (psm.tip_position(q + e) - psm.tip_position(q - e)) / 2e-6
        np.testing.assert_allclose(jac, num, atol=1e-7)


def test_forward_kinematics_geometry(psm):
    """Insertion moves the tip along the shaft, through the remote centre of motion."""
    q = np.array(psm.config.home)
    rcm = psm.rcm_position()
    p1 = psm.tip_position(q)
    q2 = q.copy()
    q2[2] += 0.05
    p2 = psm.tip_position(q2)
    assert np.linalg.norm(p2 - p1) == pytest.approx(0.05, abs=1e-9)
    # The shaft (frame of joint 4) passes through the RCM for any yaw/pitch.
    for yaw, pitch in [(0.3, -0.2), (-0.8, 0.5)]:
        q3 = q.copy()
        q3[:2] = yaw, pitch
        shaft = psm.link_frames(q3)[3]
        axis, origin = shaft[:3, 2], shaft[:3, 3]
        offset = rcm - origin
        dist = np.linalg.norm(offset - axis * (offset @ axis))
        assert dist < 1e-9


def test_controller_reaches_5cm_target_within_limits(psm):
    ctrl = ResolvedRateController(psm)
    q = np.array(psm.config.home)
    start = psm.tip_position(q)
    target = start + np.array([0.03, 0.03, -0.028])  # ~5 cm
    assert np.linalg.norm(target - start) == pytest.approx(0.05, abs=1e-3)
    dt = 0.005
    prev = q.copy()
    for _ in range(2000):
        q = ctrl.step(q, target, dt)
        assert np.all(q >= psm.lower - 1e-12) and np.all(q <= psm.upper + 1e-12)
        assert np.all(np.abs(q - prev) <= psm.vel_max * dt + 1e-12)
        prev = q.copy()
        if np.all(np.abs(psm.tip_position(q) - target) <= 0.003):
            break
    assert np.all(np.abs(psm.tip_position(q) - target) <= 0.003)


def test_controller_respects_joint_limits_when_target_unreachable(psm):
    ctrl = ResolvedRateController(psm)
    q = np.array(psm.config.home)
    target = psm.rcm_position() + np.array([0.0, 0.0, -1.0])  # beyond full insertion
    for _ in range(3000):
        q = ctrl.step(q, target, 0.005)
    assert q[2] == pytest.approx(psm.upper[2])
    assert np.all(q >= psm.lower) and np.all(q <= psm.upper)


def test_bad_joint_vector(psm):
    with pytest.raises(ValueError, match="6 values"):
        psm.tip_position(np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        psm.tip_position(np.array([0, 0, np.nan, 0, 0, 0]))
