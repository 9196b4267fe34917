"""The formation teacher: a hand-written controller that flies the safe world from the actors' own observations,
so that the AC-MASAC actors can be taught it (policies.distill) before, or instead of, learning from reward alone.

It reads only what the learned actors read (the extended profile's z_L and z_F of every vehicle: own state, goal,
leader, teammates, nearest sensed obstacle), never the world's state, so whatever it does a student network can
in principle do too. Every rule and constant is here, with its reason (docs/safety.md, section 4):

- Leader: heads for the goal; an obstacle sensed ahead within LEADER_AVOID_RANGE bends the heading along its
  tangent, on the side the obstacle is not, and slightly away. It flies at CRUISE once every follower is within
  GATHER_RANGE, at the 10 m/s floor while any is further, so a scattered swarm gathers before it travels.
- Followers: slots on an arc behind the leader (radius SLOT_RANGE, SLOT_SPREAD apart), handed out by the order of
  the followers' bearings from the leader's tail, so that the order of the slots is the order the followers are
  already in and no two paths to them cross. Each follower flies the leader's velocity plus a pull towards its
  slot (POSITION_GAIN), plus two pushes from every teammate and from the leader:
  - a close push, growing linearly inside REPULSION_RANGE;
  - a closest-point-of-approach push: at the two vehicles' present velocities, if their closest approach within
    CPA_HORIZON_S is nearer than CPA_RANGE, push away from where that closest approach would be, harder the
    nearer and the sooner it is. Distance alone warns too late: pairs rejoining the formation close at 20 to
    40 m/s from 35 to 60 m (docs/safety.md), under two seconds from contact;
  and a push from the nearest sensed obstacle inside OBSTACLE_RANGE.
- Both roles turn the wanted velocity into [u, omega]: turn rate HEADING_GAIN times the heading error, speed the
  wanted velocity's magnitude (the floor when the wanted heading is more than 90 degrees off: a tighter turn),
  reached with time constant SPEED_TAU, all clipped to the role's limits (sim.contract).

Measured (world5, 100 validation episodes of seed 1, `python -m policies.distill --teacher-only`): see
docs/safety.md, section 4. It is a teacher, not the shipped controller: the toolkit flies learned policies."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.contract import FOLLOWER_LIMITS, LEADER_LIMITS, RoleLimits, wrap_angle


@dataclass(frozen=True)
class TeacherParams:
    """The teacher's constants (metres, seconds, m/s); the module docstring says what each does."""

    cruise: float = 16.0  # leader speed with the formation gathered (followers reach 30 m/s: they catch up)
    gather_range: float = 42.0  # every follower within this of the leader = gathered (FKR counts 50 m)
    leader_avoid_range: float = 75.0  # leader starts bending round an obstacle centre this near
    leader_clear_range: float = 55.0  # ... and bends fully this near (the collision radius is 20 m)
    slot_range: float = 24.0  # slot arc radius: inside the +100 band (40 m), neighbours 15 m apart at 36 degrees
    slot_spread_deg: float = 36.0
    position_gain: float = 0.4  # 1/s, pull towards the slot per metre of offset
    repulsion_range: float = 22.0
    repulsion_speed: float = 20.0  # m/s of push at contact
    cpa_range: float = 15.0
    cpa_horizon_s: float = 3.0
    cpa_speed: float = 30.0  # m/s of push for a closest approach at 0 m, now
    cpa_watch_range: float = 80.0  # pairs further apart than this are ignored
    obstacle_range: float = 55.0
    obstacle_speed: float = 30.0  # m/s of push per unit of closeness (closeness = (range - d) / 25 m, at most 2)
    heading_gain: float = 2.5  # 1/s
    speed_tau: float = 0.4  # s


def steer(x: np.ndarray, y: np.ndarray, v: np.ndarray, psi: np.ndarray, vx: np.ndarray, vy: np.ndarray,
          lim: RoleLimits, params: TeacherParams) -> np.ndarray:
    """Physical [u, omega] (..., 2) that turn a unicycle (x, y, v, psi) onto the wanted velocity (vx, vy)."""
    err = wrap_angle(np.arctan2(vy, vx) - psi)
    speed = np.where(np.abs(err) > np.pi / 2, lim.v_min, np.clip(np.hypot(vx, vy), lim.v_min, lim.v_max))  # far off: tight
    omega = np.clip(params.heading_gain * err, -lim.omega_max, lim.omega_max)
    u = np.clip((np.clip(speed, lim.v_min, lim.v_max) - v) / params.speed_tau, -lim.u_max, lim.u_max)
    return np.stack([u, omega], axis=-1)


class FormationTeacher:
    """The teacher as an evaluator policy (the calls swarm-eval makes: `profile`, `act_batch`)."""

    profile = "extended"
    name = "teacher"

    def __init__(self, params: TeacherParams = TeacherParams()) -> None:
        self.params = params

    def act_batch(self, z_leader: np.ndarray, z_followers: np.ndarray, follower_mask: np.ndarray,
                  leader_view_mask: np.ndarray | None = None, follower_view_mask: np.ndarray | None = None,
                  follower_leader_valid: np.ndarray | None = None) -> np.ndarray:
        """Physical actions (E, 1 + F, 2) from z_L (E, D), z_F (E, F, D), mask (E, F); every vehicle sees every
        teammate (the views of lost updates are not modelled: the teacher is flown without packet loss)."""
        if any(m is not None for m in (leader_view_mask, follower_view_mask, follower_leader_valid)):
            raise ValueError("the formation teacher flies with whole views only (no --p-drop)")
        zl = np.asarray(z_leader, np.float64)
        zf = np.asarray(z_followers, np.float64)
        fm = np.asarray(follower_mask, bool)
        E, F, _ = zf.shape
        out = np.zeros((E, 1 + F, 2))
        out[:, 0] = self._leader(zl, zf, fm)
        out[:, 1:] = self._followers(zl, zf, fm) * fm[..., None]
        return out

    def _leader(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> np.ndarray:
        p = self.params
        lx, ly, lv, lpsi, gx, gy = (zl[:, k] for k in range(6))
        spread = np.where(fm, np.hypot(zf[..., 0] - lx[:, None], zf[..., 1] - ly[:, None]), 0.0).max(axis=1)
        floor = LEADER_LIMITS.v_min
        speed = floor + (p.cruise - floor) * np.clip((p.gather_range + 8.0 - spread) / 8.0, 0.0, 1.0)
        gd = np.maximum(np.hypot(gx - lx, gy - ly), 1e-6)
        vx, vy = (gx - lx) / gd, (gy - ly) / gd
        rng, brg = zl[:, 7], zl[:, 8]
        ox, oy = np.cos(lpsi + brg), np.sin(lpsi + brg)  # unit vector to the obstacle
        bend = np.clip((p.leader_avoid_range - rng) / (p.leader_avoid_range - p.leader_clear_range), 0.0, 3.0)
        bend = bend * (rng < p.leader_avoid_range) * (np.cos(brg) > -0.2)  # only obstacles not behind
        left = brg >= 0  # obstacle on our left: pass it on its right, tangent clockwise
        tx, ty = np.where(left, oy, -oy), np.where(left, -ox, ox)
        vx, vy = vx + bend * (tx - 0.5 * ox), vy + bend * (ty - 0.5 * oy)
        norm = np.maximum(np.hypot(vx, vy), 1e-6)
        return steer(lx, ly, lv, lpsi, vx / norm * speed, vy / norm * speed, LEADER_LIMITS, p)

    def _followers(self, zl: np.ndarray, zf: np.ndarray, fm: np.ndarray) -> np.ndarray:
        p = self.params
        E, F, _ = zf.shape
        lx, ly, lv, lpsi = (zl[:, k] for k in range(4))
        fx, fy, fv, fpsi = (zf[..., k] for k in range(4))
        # slots: rank by bearing from the leader's tail, centred on the tail
        tail = wrap_angle(np.arctan2(fy - ly[:, None], fx - lx[:, None]) - lpsi[:, None] - np.pi)
        order = np.argsort(np.where(fm, tail, np.inf), axis=1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.broadcast_to(np.arange(F), (E, F)), axis=1)
        n = fm.sum(axis=1, keepdims=True)
        angle = lpsi[:, None] + np.pi + (rank - (n - 1) / 2.0) * np.radians(p.slot_spread_deg)
        sx, sy = lx[:, None] + p.slot_range * np.cos(angle), ly[:, None] + p.slot_range * np.sin(angle)
        vx = (lv * np.cos(lpsi))[:, None] + p.position_gain * (sx - fx)
        vy = (lv * np.sin(lpsi))[:, None] + p.position_gain * (sy - fy)
        # pushes from every other vehicle (leader first)
        px, py = np.concatenate([lx[:, None], fx], 1), np.concatenate([ly[:, None], fy], 1)
        pv, ppsi = np.concatenate([lv[:, None], fv], 1), np.concatenate([lpsi[:, None], fpsi], 1)
        others = np.concatenate([np.ones((E, 1), bool), fm], 1)[:, None, :] & ~np.eye(F, 1 + F, k=1, dtype=bool)[None]
        dx, dy = fx[:, :, None] - px[:, None], fy[:, :, None] - py[:, None]  # (E, F, 1 + F): from them to us
        d = np.hypot(dx, dy)
        close = np.where(others & (d < p.repulsion_range), (p.repulsion_range - d) / p.repulsion_range, 0.0)
        close = close / np.maximum(d, 1e-3)
        vx, vy = vx + p.repulsion_speed * (close * dx).sum(-1), vy + p.repulsion_speed * (close * dy).sum(-1)
        wx = (fv * np.cos(fpsi))[:, :, None] - (pv * np.cos(ppsi))[:, None]
        wy = (fv * np.sin(fpsi))[:, :, None] - (pv * np.sin(ppsi))[:, None]
        t_cpa = np.clip(-(dx * wx + dy * wy) / (wx * wx + wy * wy + 1e-6), 0.0, p.cpa_horizon_s)
        cx, cy = dx + wx * t_cpa, dy + wy * t_cpa  # offset at the closest approach
        dc = np.hypot(cx, cy)
        urgent = others & (dc < p.cpa_range) & (d < p.cpa_watch_range)
        push = np.where(urgent, (p.cpa_range - dc) / p.cpa_range * (1.0 - t_cpa / p.cpa_horizon_s), 0.0) / np.maximum(dc, 1e-3)
        vx, vy = vx + p.cpa_speed * (push * cx).sum(-1), vy + p.cpa_speed * (push * cy).sum(-1)
        # the obstacle each follower senses
        rng, brg = zf[..., 7], zf[..., 8]
        near = np.clip((p.obstacle_range - rng) / 25.0, 0.0, 2.0) * (rng < p.obstacle_range)
        vx, vy = vx - p.obstacle_speed * near * np.cos(fpsi + brg), vy - p.obstacle_speed * near * np.sin(fpsi + brg)
        return steer(fx, fy, fv, fpsi, vx, vy, FOLLOWER_LIMITS, p)
