"""In-graph observation normalisation: raw SI z vectors -> well-scaled network inputs.

The exported ONNX graph contains this transform, so a vehicle feeds raw observations. The AC-MASAC paper's
encoders read the 7 raw components; ours read the same information re-expressed: heading as
(cos, sin) so it has no jump at +-pi, and the goal / leader / obstacle relative to the vehicle in
its own heading frame, because that is what steering needs. A few derived inputs, no new ones."""

from __future__ import annotations

import torch

from sim.contract import AIRSPACE_X, AIRSPACE_Y, SENSOR_RANGE, obs_dim


def _heading_frame(dx: torch.Tensor, dy: torch.Tensor, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    c, s = torch.cos(psi), torch.sin(psi)
    return dx * c + dy * s, -dx * s + dy * c  # (forward, left)


def _common(z: torch.Tensor) -> list[torch.Tensor]:
    return [z[..., 0] / (AIRSPACE_X / 2) - 1.0, z[..., 1] / (AIRSPACE_Y / 2) - 1.0, torch.cos(z[..., 3]), torch.sin(z[..., 3])]


def _extended(z: torch.Tensor) -> list[torch.Tensor]:
    if z.shape[-1] <= 7:
        return []
    rng, brg = z[..., 7], z[..., 8]
    closeness = 1.0 - rng / SENSOR_RANGE  # 0 when nothing is seen, 1 at the sensor
    return [closeness * torch.cos(brg), closeness * torch.sin(brg), closeness]


def leader_features(z: torch.Tensor) -> torch.Tensor:
    """z_L -> [x, y, cos psi, sin psi, v, goal direction fwd, left, goal distance, flag, (obstacle fwd, left, closeness)]."""
    fwd, left = _heading_frame(z[..., 4] - z[..., 0], z[..., 5] - z[..., 1], z[..., 3])
    dist = torch.sqrt(fwd * fwd + left * left) + 1e-6
    parts = _common(z) + [(z[..., 2] - 15.0) / 5.0, fwd / dist, left / dist, torch.tanh(dist / 300.0), z[..., 6]] + _extended(z)
    return torch.stack(parts, dim=-1)


def follower_features(z: torch.Tensor) -> torch.Tensor:
    """z_F -> [x, y, cos psi, sin psi, v, leader fwd, leader left, dv, (obstacle fwd, left, closeness)]."""
    fwd, left = _heading_frame(z[..., 4] - z[..., 0], z[..., 5] - z[..., 1], z[..., 3])
    parts = _common(z) + [(z[..., 2] - 20.0) / 10.0, torch.tanh(fwd / 60.0), torch.tanh(left / 60.0),
                          (z[..., 6] - z[..., 2]) / 10.0] + _extended(z)
    return torch.stack(parts, dim=-1)


def leader_feature_dim(profile: str) -> int:
    return 9 + (3 if obs_dim(profile) > 7 else 0)


def follower_feature_dim(profile: str) -> int:
    return 8 + (3 if obs_dim(profile) > 7 else 0)


# Pairwise geometry for attention (a decision beyond the paper): what vehicle j looks like from
# vehicle i, in i's heading frame. The paper's entity tokens carry only absolute positions, from
# which a teammate 5 m away is a difference of 0.01 in normalised x; steering clear of it needs
# the offset itself. RELATIVE_RANGE sets where a neighbour starts to count as close.
RELATIVE_RANGE = 30.0  # m
RELATIVE_DIM = 11
# The pair's closest point of approach if both flew straight on: a pair 50 m apart closing at 40 m/s is on a
# collision course that distance alone shows only under a second before contact. With these four the distilled
# student copies the teacher's closest-approach push (policies.teacher; docs/safety.md, section 4: validation SR
# 0.93-0.96 against 0.79-0.83 without them, same run otherwise). Checkpoints made with the first 7 do not load.
CPA_RANGE = 20.0  # m, a closest approach nearer than this counts
CPA_HORIZON = 4.0  # s, how far ahead it counts


def relative_features(z_query: torch.Tensor, z_keys: torch.Tensor) -> torch.Tensor:
    """(..., Nq, D) and (..., Nk, D) raw z vectors (either role: [x, y, v, psi] lead both) ->
    (..., Nq, Nk, 11): key offset (fwd, left) squashed, closeness max(0, 1 - d / RELATIVE_RANGE),
    closeness times the unit offset (the repulsion direction), relative velocity (fwd, left), and of the
    closest point of approach on straight courses: its urgency, its time, and the urgency times its direction."""
    q, k = z_query.unsqueeze(-2), z_keys.unsqueeze(-3)
    psi = q[..., 3]
    fwd, left = _heading_frame(k[..., 0] - q[..., 0], k[..., 1] - q[..., 1], psi)
    d = torch.sqrt(fwd * fwd + left * left + 1e-6)
    close = torch.relu(1.0 - d / RELATIVE_RANGE)
    vx = k[..., 2] * torch.cos(k[..., 3]) - q[..., 2] * torch.cos(psi)
    vy = k[..., 2] * torch.sin(k[..., 3]) - q[..., 2] * torch.sin(psi)
    vf, vl = _heading_frame(vx, vy, psi)
    t_cpa = torch.clamp(-(fwd * vf + left * vl) / (vf * vf + vl * vl + 1e-3), 0.0, CPA_HORIZON)
    f_cpa, l_cpa = fwd + vf * t_cpa, left + vl * t_cpa
    d_cpa = torch.sqrt(f_cpa * f_cpa + l_cpa * l_cpa + 1e-6)
    urgency = torch.relu(1.0 - d_cpa / CPA_RANGE) * (1.0 - t_cpa / CPA_HORIZON)
    parts = [torch.tanh(fwd / 20.0), torch.tanh(left / 20.0), close, close * fwd / d, close * left / d, vf / 20.0, vl / 20.0,
             urgency, t_cpa / CPA_HORIZON, urgency * f_cpa / (d_cpa + 1.0), urgency * l_cpa / (d_cpa + 1.0)]
    return torch.stack(parts, dim=-1)
