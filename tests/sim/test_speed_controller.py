"""The closed-form PSM kinematics and controller against the generic DH path they replace
(`tests.sim.dh_reference`)."""

import numpy as np
import pytest

from deformernet.sim.robot import PSM, ResolvedRateController
from tests.sim.dh_reference import dh_kinematics


def dh(fn, *args):  # type: ignore[no-untyped-def]
    """`fn(*args)` on the generic DH path (a controller method looks its kinematics up then)."""
    with dh_kinematics():
        return fn(*args)


@pytest.fixture
def pair():
    fast = PSM()
    return fast, ResolvedRateController(fast)


def test_closed_form_tip_and_jacobian_match_the_dh_products(pair):
    fast, _ = pair
    rng = np.random.default_rng(0)
    for i in range(300):
        q = rng.uniform(fast.lower, fast.upper)
        if i % 2:
            q[3:] = 0.0  # the wrist at home, as the controller uses it
        np.testing.assert_allclose(fast.tip_position(q), fast.forward(q)[:3, 3], atol=1e-14)
        np.testing.assert_allclose(
            fast.position_jacobian(q), fast.position_jacobian_dh(q), atol=1e-13
        )


def test_controller_step_matches_the_generic_solve(pair):
    fast, cf = pair
    rng = np.random.default_rng(1)
    for i in range(300):
        q = rng.uniform(fast.lower, fast.upper)
        q[3:] = 0.0
        if i % 5 == 0:  # a joint at its limit: the fast path hands over to the generic re-solve
            j = int(rng.integers(3))
            q[j] = fast.upper[j] if i % 2 else fast.lower[j]
        target = fast.tip_position(q) + rng.normal(0.0, 0.05, 3)
        np.testing.assert_allclose(
            cf.step(q, target, 0.005), dh(cf.step, q, target, 0.005), atol=1e-12
        )
        np.testing.assert_allclose(
            cf.joint_velocity(q, target), dh(cf.joint_velocity, q, target), atol=1e-9
        )


def test_fast_controller_reaches_target_within_tolerance_and_limits(pair):
    fast, cf = pair
    q0 = np.array(fast.config.home)
    target = fast.tip_position(q0) + np.array([0.03, 0.03, -0.028])
    ends = []

    def reach(psm, ctrl):  # type: ignore[no-untyped-def]
        q, prev, n = q0.copy(), q0.copy(), 0
        while n < 2000 and not np.all(np.abs(psm.tip_position(q) - target) <= 0.003):
            q = ctrl.step(q, target, 0.005)
            n += 1
            assert np.all(q >= psm.lower) and np.all(q <= psm.upper)
            assert np.all(np.abs(q - prev) <= psm.vel_max * 0.005 + 1e-12)
            prev = q.copy()
        assert n < 2000
        ends.append((n, q))

    reach(fast, cf)
    dh(reach, fast, cf)
    assert ends[0][0] == ends[1][0]  # the same number of control periods
    np.testing.assert_allclose(ends[0][1], ends[1][1], atol=1e-10)
    # The path is a straight line: every tip lies on the segment start -> target.
    q = q0.copy()
    start = fast.tip_position(q0)
    axis = (target - start) / np.linalg.norm(target - start)
    for _ in range(ends[0][0]):
        q = cf.step(q, target, 0.005)
        off = fast.tip_position(q) - start
        assert np.linalg.norm(off - axis * (off @ axis)) < 2e-4


def test_fast_controller_saturates_at_the_insertion_limit(pair):
    fast, cf = pair
    q = np.array(fast.config.home)
    target = fast.rcm_position() + np.array([0.0, 0.0, -1.0])
    for _ in range(3000):
        q = cf.step(q, target, 0.005)
    assert q[2] == pytest.approx(fast.upper[2])
    assert np.all(q >= fast.lower) and np.all(q <= fast.upper)


def test_joint_checks_still_reject_bad_input(pair):
    fast = pair[0]
    with pytest.raises(ValueError, match="6 values"):
        fast.tip_position(np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        fast.tip_position(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="NaN"):
        fast.tip_position(np.array([0, 0, np.inf, 0, 0, 0]))
    # Other dtypes and sequences go through the full check and still work.
    q = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(fast.tip_position(q), fast.tip_position(np.array(q, np.float32)))
