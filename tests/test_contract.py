"""The world contract: dynamics against hand-computed values, action scaling, frames, observations."""

import math

import numpy as np
import pytest

from sim import contract as c
from sim.contract import FOLLOWER, LEADER


def test_dynamics_hand_computed_leader_step():
    # x += v dt cos psi with the speed and heading of step t; then v += u dt, psi += omega dt
    s = np.array([100.0, 200.0, 15.0, math.pi / 6])
    out = c.step_dynamics(s, np.array([2.0, 0.5]), LEADER)
    assert out[0] == pytest.approx(100.0 + 1.5 * math.cos(math.pi / 6), abs=1e-12)
    assert out[1] == pytest.approx(200.0 + 1.5 * 0.5, abs=1e-12)
    assert out[2] == pytest.approx(15.2, abs=1e-12)
    assert out[3] == pytest.approx(math.pi / 6 + 0.05, abs=1e-12)


def test_position_uses_speed_before_acceleration():
    out = c.step_dynamics(np.array([0.0, 0.0, 10.0, 0.0]), np.array([3.0, 0.0]), LEADER)
    assert out[0] == pytest.approx(1.0, abs=1e-12)  # 10 m/s * 0.1 s, not 10.3 m/s
    assert out[2] == pytest.approx(10.3, abs=1e-12)


@pytest.mark.parametrize("role, v, u, expected", [
    (LEADER, 19.9, 3.0, 20.0),  # 20.2 clipped to the leader's v_max
    (LEADER, 10.1, -3.0, 10.0),  # 9.8 clipped to v_min
    (LEADER, 15.0, 100.0, 15.3),  # control clipped to u_max = 3 first
    (FOLLOWER, 29.8, 6.0, 30.0),  # follower v_max is 30
    (FOLLOWER, 15.0, 100.0, 15.6),  # follower u_max is 6
    (FOLLOWER, 10.2, -6.0, 10.0),
])
def test_speed_clip(role, v, u, expected):
    out = c.step_dynamics(np.array([300.0, 300.0, v, 0.0]), np.array([u, 0.0]), role)
    assert out[2] == pytest.approx(expected, abs=1e-12)


def test_min_speed_can_be_released_for_hold():
    out = c.step_dynamics(np.array([0.0, 0.0, 10.0, 0.0]), np.array([-3.0, 0.0]), LEADER, enforce_min_speed=False)
    assert out[2] == pytest.approx(9.7, abs=1e-12)


def test_turn_rate_clip_and_heading_wrap():
    # pi - 0.01 + (pi/3) * 0.1 crosses +pi and must come back as a negative angle
    out = c.step_dynamics(np.array([300.0, 300.0, 15.0, math.pi - 0.01]), np.array([0.0, 10.0]), LEADER)
    assert out[3] == pytest.approx(-math.pi - 0.01 + math.pi / 30, abs=1e-12)
    out = c.step_dynamics(np.array([300.0, 300.0, 15.0, -math.pi + 0.01]), np.array([0.0, -10.0]), FOLLOWER)
    assert out[3] == pytest.approx(math.pi + 0.01 - math.pi / 30, abs=1e-12)


def test_wrap_angle_interval_is_half_open():
    assert c.wrap_angle(math.pi) == pytest.approx(math.pi)
    assert c.wrap_angle(-math.pi) == pytest.approx(math.pi)  # (-pi, pi]: -pi maps to +pi
    assert c.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    w = c.wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert np.allclose(np.cos(w), np.cos(np.linspace(-20, 20, 1001)))


def test_dynamics_vectorised_over_batch_matches_single():
    rng = np.random.default_rng(0)
    roles = np.array([LEADER, FOLLOWER, FOLLOWER])
    states = np.stack([rng.uniform([0, 0, 10, -3], [700, 600, 20, 3], (4, 4))] * 1, axis=0).repeat(3, 0).reshape(4, 3, 4)
    controls = rng.uniform(-8, 8, (4, 3, 2))
    batched = c.step_dynamics(states, controls, roles)
    for e in range(4):
        for k in range(3):
            assert np.array_equal(batched[e, k], c.step_dynamics(states[e, k], controls[e, k], roles[k]))


def test_action_scaling_per_role_and_inverse():
    a = np.array([[1.0, -1.0], [0.5, 0.25], [3.0, -7.0]])
    phys = c.scale_action(a, np.array([LEADER, FOLLOWER, FOLLOWER]))
    assert np.allclose(phys, [[3.0, -math.pi / 3], [3.0, math.pi / 12], [6.0, -math.pi / 3]])  # last row clipped
    back = c.unscale_action(phys, np.array([LEADER, FOLLOWER, FOLLOWER]))
    assert np.allclose(back, np.clip(a, -1, 1))
    assert c.limits_for("follower") == c.FOLLOWER_LIMITS
    with pytest.raises(ValueError, match="unknown role"):
        c.limits_for("wingman")


def test_world_ned_round_trip_and_axes():
    rng = np.random.default_rng(1)
    x, y, psi, alt = rng.uniform(0, 700, 50), rng.uniform(0, 600, 50), rng.uniform(-math.pi, math.pi, 50), rng.uniform(0, 100, 50)
    n, e, d, yaw = c.world_to_ned(x, y, psi, alt)
    x2, y2, psi2, alt2 = c.ned_to_world(n, e, d, yaw)
    assert np.allclose([x2, y2, alt2], [x, y, alt]) and np.allclose(c.wrap_angle(psi2 - psi), 0, atol=1e-12)
    # world east-facing (psi = 0) is NED yaw +90 deg; north-facing (psi = pi/2) is yaw 0
    assert c.world_to_ned(10.0, 20.0, 0.0, 5.0) == pytest.approx((20.0, 10.0, -5.0, math.pi / 2))
    assert c.world_to_ned(0.0, 0.0, math.pi / 2)[3] == pytest.approx(0.0)
    vn, ve = c.world_velocity_to_ned(12.0, math.pi / 2)
    assert (vn, ve) == pytest.approx((12.0, 0.0), abs=1e-12)
    v, h = c.ned_velocity_to_world(*c.world_velocity_to_ned(17.0, -2.0))
    assert (v, h) == pytest.approx((17.0, -2.0))
    assert c.turn_rate_from_ned(c.turn_rate_to_ned(0.3)) == pytest.approx(0.3)
    assert c.turn_rate_to_ned(0.3) < 0  # CCW in the world is counter-clockwise, NED yaw rate is clockwise


def test_setpoint_round_trip():
    vn, ve, yr = c.action_to_velocity_setpoint(15.0, 0.3, 2.0, 0.4, LEADER)
    u, om = c.velocity_setpoint_to_action(15.0, math.hypot(vn, ve), yr, LEADER)
    assert (u, om) == pytest.approx((2.0, 0.4))
    assert c.yaw_setpoint_to_turn_rate(0.0, c.world_to_ned(0, 0, 0.05)[3], LEADER) == pytest.approx(0.5)


def test_obstacle_geometry_bearing_ccw_and_mask():
    state = np.array([100.0, 100.0, 15.0, 0.0])
    obstacles = np.array([[100.0, 130.0], [160.0, 100.0]])  # 30 m to the left, 60 m ahead
    d, b = c.obstacle_geometry(state, obstacles)
    assert d == pytest.approx(30.0) and b == pytest.approx(math.pi / 2)
    d, b = c.obstacle_geometry(state, obstacles, np.array([False, True]))
    assert d == pytest.approx(60.0) and b == pytest.approx(0.0)
    d, b = c.obstacle_geometry(state, obstacles, np.array([False, False]))
    assert d == math.inf and b == 0.0
    assert c.proximity_reading(state, obstacles, np.array([False, False])) == (c.SENSOR_RANGE, 0.0)


def test_sectors_to_reading_round_trip():
    state = np.array([200.0, 200.0, 15.0, 0.4])
    for dist, bearing_deg in [(37.0, 30.0), (12.34, -45.0), (99.0, 175.0), (55.55, -90.0)]:
        ang = 0.4 + math.radians(bearing_deg)
        obstacle = np.array([[200.0 + dist * math.cos(ang), 200.0 + dist * math.sin(ang)]])
        rng, brg = c.reading_from_sectors(c.obstacle_distance_sectors(state, obstacle))
        assert rng == pytest.approx(round(dist * 100) / 100, abs=1e-9)
        assert c.wrap_angle(brg - math.radians(bearing_deg)) == pytest.approx(0.0, abs=1e-9)
    far = np.array([[200.0 + 150.0, 200.0]])
    assert c.reading_from_sectors(c.obstacle_distance_sectors(state, far)) == (c.SENSOR_RANGE, 0.0)
    # random obstacles: the sector reading is the proximity reading quantised to 1 cm and 5 degrees
    rng_ = np.random.default_rng(3)
    for _ in range(50):
        obs = rng_.uniform(100, 300, (3, 2))
        r_true, b_true = c.proximity_reading(state, obs)
        r, b = c.reading_from_sectors(c.obstacle_distance_sectors(state, obs))
        assert r == pytest.approx(r_true, abs=0.006)
        if r_true < c.SENSOR_RANGE:
            assert abs(c.wrap_angle(b - b_true)) <= math.radians(2.5) + 1e-9


def test_leader_and_follower_observations():
    lead = np.array([100.0, 120.0, 15.0, 0.3])
    z = c.leader_observation(lead, np.array([500.0, 450.0]), 39.9, 0.2, "paper")
    assert np.allclose(z, [100, 120, 15, 0.3, 500, 450, 1.0])
    z = c.leader_observation(lead, np.array([500.0, 450.0]), 40.0, 0.2, "extended")
    assert np.allclose(z, [100, 120, 15, 0.3, 500, 450, 0.0, 40.0, 0.2])
    noise = np.full(9, 0.5)
    zn = c.leader_observation(lead, np.array([500.0, 450.0]), 10.0, 0.2, "extended", noise)
    assert zn[c.FLAG_INDEX] == 1.0  # the flag carries no noise
    assert np.allclose(np.delete(zn, c.FLAG_INDEX), np.delete(np.array([100, 120, 15, 0.3, 500, 450, 1, 10, 0.2]), c.FLAG_INDEX) + 0.5)
    f = np.array([[90.0, 100.0, 20.0, -1.0], [80.0, 90.0, 12.0, 2.0]])
    zf = c.follower_observation(f, lead, np.array([100.0, 30.0]), np.array([0.0, -0.5]), "extended")
    assert zf.shape == (2, 9)
    assert np.allclose(zf[1], [80, 90, 12, 2, 100, 120, 15, 30, -0.5])
    assert c.obs_dim("paper") == 7 and c.obs_dim("extended") == 9
    assert c.obs_fields(LEADER, "paper") == c.LEADER_OBS_FIELDS
    with pytest.raises(ValueError, match="unknown observation profile"):
        c.obs_dim("full")


def test_body_to_ned_rotates_by_yaw():
    from sim.contract import body_to_ned

    n, e = body_to_ned(1.0, 0.0, np.pi / 2)  # facing east: forward is east
    assert abs(n) < 1e-12 and abs(e - 1.0) < 1e-12
    n, e = body_to_ned(0.0, 1.0, 0.0)  # facing north: right is east
    assert abs(n) < 1e-12 and abs(e - 1.0) < 1e-12
