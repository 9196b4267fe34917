"""The setpoint converter against the contract and the emulator's decoder: velocity + yaw rate and acceleration +
yaw rate carry the policy's [u, omega] through a real SET_POSITION_TARGET_LOCAL_NED; broken actions are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.contract import DT, FOLLOWER, LEADER, action_to_velocity_setpoint, limits_for, step_dynamics
from sim.emulator.mavlink import mavlink
from sim.emulator.setpoints import decode_setpoint, on_arrival, setpoint_control
from swarm_bridge.setpoints import (MASK_ACCEL_YAW_RATE, MASK_VELOCITY_YAW_RATE, ActionRefused, accel_yaw_rate,
                                    altitude_hold_vd, check_action, to_setpoint, velocity_yaw_rate)

CASES = [(LEADER, 15.0, 0.3, 2.0, 0.5), (LEADER, 10.0, -2.9, -3.0, -1.0), (FOLLOWER, 25.0, 2.0, 6.0, 1.04),
         (FOLLOWER, 29.5, -1.0, 5.0, -0.2), (LEADER, 19.9, math.pi, 3.0, 0.0)]


def as_message(sp, z=0.0):
    """Encode and decode the setpoint as real MAVLink 2 bytes."""
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    msg = mav.set_position_target_local_ned_encode(0, 1, 1, sp.frame, sp.type_mask, 0, 0, z, sp.vn, sp.ve, sp.vd, sp.an,
                                                   sp.ae, sp.ad, 0, sp.yaw_rate)
    return mav.decode(bytearray(msg.pack(mav)))


@pytest.mark.parametrize("role,v,psi,u,omega", CASES)
def test_velocity_yaw_rate_is_the_contracts_setpoint(role, v, psi, u, omega):
    sp = velocity_yaw_rate(v, psi, u, omega, role, altitude=20.0, target_altitude=20.0)
    assert sp.type_mask == MASK_VELOCITY_YAW_RATE == 1479 and sp.frame == 1
    assert (sp.vn, sp.ve, sp.yaw_rate) == pytest.approx(action_to_velocity_setpoint(v, psi, u, omega, role))
    assert sp.vd == 0.0  # at the held altitude: no climb
    # the emulator decodes the bytes back to the same speed and turn rate, and its first step is the contract's
    m = as_message(sp)
    dec = decode_setpoint(m, yaw_ned_now=math.pi / 2 - psi, altitude_now=20.0)
    on_arrival(dec, v, role)
    u_fly, om_fly = setpoint_control(dec, v, psi, role, DT)
    lim = limits_for(role)
    want = step_dynamics(np.array([0.0, 0.0, v, psi]), np.array([u, omega]), np.array(role))
    got = step_dynamics(np.array([0.0, 0.0, v, psi]), np.array([u_fly, om_fly]), np.array(role))
    assert got[2:] == pytest.approx(want[2:], abs=1e-4)
    assert abs(om_fly) <= lim.omega_max


@pytest.mark.parametrize("role,v,psi,u,omega", CASES)
def test_accel_yaw_rate_flies_u_along_and_omega(role, v, psi, u, omega):
    sp = accel_yaw_rate(v, psi, u, omega, role)
    assert sp.type_mask == MASK_ACCEL_YAW_RATE == 1087
    dec = decode_setpoint(as_message(sp), yaw_ned_now=math.pi / 2 - psi, altitude_now=20.0)
    u_fly, om_fly = setpoint_control(dec, v, psi, role, DT)
    lim = limits_for(role)
    # along-track acceleration: u, trimmed so one step stays inside the role's speed range
    u_expect = min(max(u, (lim.v_min - v) / DT), (lim.v_max - v) / DT)
    assert u_fly == pytest.approx(u_expect, abs=1e-4)
    assert om_fly == pytest.approx(omega, abs=1e-6)
    # the lateral component is the centripetal v * omega
    lateral = sp.an * math.cos(psi) - sp.ae * math.sin(psi)  # NED (n, e) onto the world left normal (-sin, cos)
    assert lateral == pytest.approx(v * omega, abs=1e-4)


def test_altitude_is_held_by_vz():
    assert altitude_hold_vd(19.0, 20.0) < 0 < altitude_hold_vd(21.0, 20.0)  # NED: climb is negative down-speed
    assert abs(altitude_hold_vd(0.0, 100.0)) <= 1.0
    sp = velocity_yaw_rate(12.0, 0.0, 0.0, 0.0, LEADER, altitude=18.0, target_altitude=20.0)
    dec = decode_setpoint(as_message(sp), 0.0, 18.0)
    assert dec.climb_rate is not None and dec.climb_rate > 0


@pytest.mark.parametrize("u,omega", [(math.nan, 0.0), (0.0, math.inf), (3.2, 0.0), (0.0, -1.2)])
def test_broken_actions_are_refused(u, omega):
    with pytest.raises(ActionRefused):
        check_action(u, omega, LEADER)
    for kind in ("velocity", "acceleration"):
        with pytest.raises(ActionRefused):
            to_setpoint(kind, 15.0, 0.0, u, omega, LEADER, 20.0, 20.0)


def test_float32_edge_of_the_range_is_accepted_and_unknown_kind_rejected():
    u32 = float(np.float32(3.0) * np.float32(1.0000001))
    check_action(u32, float(np.float32(math.pi / 3)), LEADER)
    check_action(6.0, 0.0, FOLLOWER)
    with pytest.raises(ActionRefused):
        check_action(6.0, 0.0, LEADER)  # a follower's acceleration is out of a leader's range
    with pytest.raises(ValueError, match="unknown setpoint kind"):
        to_setpoint("position", 15.0, 0.0, 0.0, 0.0, LEADER, 20.0, 20.0)


def test_lag_compensation_lands_a_first_order_loop_on_the_target_in_one_period():
    from swarm_bridge.setpoints import lag_compensated

    tau, v0, target = 0.4, (12.0, 3.0), (14.0, 5.5)
    vn, ve = lag_compensated(target, v0, tau, v_max=30.0)
    k = 1.0 - math.exp(-DT / tau)  # the exact first-order step over one period
    assert (v0[0] + (vn - v0[0]) * k, v0[1] + (ve - v0[1]) * k) == pytest.approx(target, abs=1e-9)
    assert math.hypot(*lag_compensated((29.0, 0.0), (20.0, 0.0), tau, v_max=30.0)) == pytest.approx(30.0)
    # 0 (the default) and an unknown velocity leave the contract's setpoint as it was
    plain = velocity_yaw_rate(15.0, 0.3, 2.0, 0.5, LEADER, 20.0, 20.0)
    assert velocity_yaw_rate(15.0, 0.3, 2.0, 0.5, LEADER, 20.0, 20.0, tracking_tau=0.0, velocity_ne=v0) == plain
    assert velocity_yaw_rate(15.0, 0.3, 2.0, 0.5, LEADER, 20.0, 20.0, tracking_tau=tau,
                             velocity_ne=(math.nan, math.nan)) == plain
