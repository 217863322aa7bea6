"""Aerodynamics that matter at landing: ground effect and drone-on-drone downwash.

Both as gym-pybullet-drones models them for the Crazyflie 2.x (its `cf2x.urdf` coefficients and
`BaseAviary._groundEffect` / `_downwash`), as world-frame forces on each drone's centre of mass
that the physics adds to its own (crazyflow's disturbance force):

- ground effect (after Shi et al., "Neural Lander", 2019): each rotor's thrust T grows by
  T·C·(r / 4h)² at height h above the surface beneath, h clipped below at H_CLIP (where the
  factor reaches 1 + 4/15), along the drone's thrust axis while it is upright. Here the four
  rotors are taken at the centre of mass's height (the Crazyflie's rotors are in its plane), and
  the surface beneath is the floor or the top of a pad the drone is over (gym-pybullet-drones has
  only the floor);
- downwash (fitted at the Dynamic Systems Lab): a drone Δz below another and Δxy to the side is
  pushed down by α·exp(−½(Δxy/β)²), α = D1·(r / 4Δz)², β = D2·Δz + D3. The fit has no bound as
  Δz → 0 (two drones at one height would push each other with kilonewtons); the push is capped
  here at the upper drone's own thrust, the momentum its rotors give the air.
"""

from __future__ import annotations

import math

GROUND_EFFECT_COEFF = 11.36859
PROP_RADIUS = 2.31348e-2  # m
H_CLIP = 0.25 * PROP_RADIUS * math.sqrt(15 * GROUND_EFFECT_COEFF / 4)
"""m: gym-pybullet-drones' clip, 0.25·r·√(15·ω_max²·k_f·C / T_max), with T_max = 4·k_f·ω_max²."""
DOWNWASH_COEFFS = (2267.18, 0.16, -0.11)
DOWNWASH_RANGE = 10.0  # m: drones further apart sideways do not feel each other (as the model has it)


def ground_effect_factor(xp, height):
    """The thrust's factor at `height` m above the surface beneath."""
    h = xp.maximum(height, H_CLIP)
    return 1.0 + GROUND_EFFECT_COEFF * (PROP_RADIUS / (4.0 * h)) ** 2


def thrust_axis(xp, quat):
    """The body z axis in the world frame, from xyzw quaternions (..., 4) → (..., 3)."""
    x, y, z, w = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return xp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)


def ground_effect_force(xp, thrust, quat, height):
    """Extra thrust (..., 3) of drones with total rotor thrust `thrust` (...) N and attitude `quat`
    at `height` above the surface beneath: none while tipped past level (as gym-pybullet-drones:
    |roll| and |pitch| below 90 degrees, the thrust axis pointing up)."""
    axis = thrust_axis(xp, quat)
    extra = thrust * (ground_effect_factor(xp, height) - 1.0) * (axis[..., 2] > 0)
    return extra[..., None] * axis


def surface_below(xp, pos, pad_pos, pad_radius: float):
    """Height (B, N) of each drone above what is beneath it: the highest pad top (pads (B, P, 3),
    their tops at z) whose disc it is over, else the floor."""
    d = pos[:, :, None, :2] - pad_pos[:, None, :, :2]
    over = xp.sum(d * d, -1) <= pad_radius ** 2
    top = xp.max(xp.where(over, pad_pos[:, None, :, 2], 0.0), -1)
    return pos[..., 2] - xp.maximum(top, 0.0)


def downwash_force(xp, pos, thrust, flying):
    """Downward push (B, N, 3) on each drone from the drones above it (`pos` (B, N, 3), rotor
    thrust (B, N) N, `flying` (B, N): only flying drones blow), each pair's push capped at the
    upper drone's thrust."""
    d1, d2, d3 = DOWNWASH_COEFFS
    dz = pos[:, None, :, 2] - pos[:, :, None, 2]  # [b, i, j]: how far drone j is above drone i
    dxy = xp.sqrt(xp.sum((pos[:, None, :, :2] - pos[:, :, None, :2]) ** 2, -1))
    above = (dz > 0) & (dxy < DOWNWASH_RANGE) & flying[:, None, :]
    dz_safe = xp.where(above, dz, 1.0)
    beta = d2 * dz_safe + d3
    beta = xp.where(xp.abs(beta) < 1e-6, 1e-6, beta)  # the fit's width passes through 0 at Δz ≈ 0.69 m
    alpha = d1 * (PROP_RADIUS / (4.0 * dz_safe)) ** 2
    push = xp.minimum(alpha * xp.exp(-0.5 * (dxy / beta) ** 2), thrust[:, None, :])
    down = xp.sum(xp.where(above, push, 0.0), -1)
    return xp.stack([xp.zeros_like(down), xp.zeros_like(down), -down], -1)
