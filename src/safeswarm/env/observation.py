"""Each drone's fixed-size local observation, and the global state for a centralised critic.

Local observation of drone i, in world-frame axes, physical units (normalising is the learner's
job), laid out as `ObsLayout` names it:
  vel (3) | attitude roll, pitch, yaw (3) | pad: landing point minus position (3) | pad_vel (3)
  | height above the floor (1)
  | k nearest solids (cylinders, boxes, pedestrians, other pads): closest point minus position
    (3), their velocity minus own (3), mask (1)
  | k nearest drones: relative position (3), relative velocity (3), mask (1)
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax import Array

from safeswarm.world.world import Geometry

SOLID = 7  # features per neighbouring solid or drone


@dataclass(frozen=True)
class ObsLayout:
    k_obstacles: int
    k_drones: int

    vel = slice(0, 3)
    attitude = slice(3, 6)
    pad = slice(6, 9)
    pad_vel = slice(9, 12)
    height = slice(12, 13)
    own = 13

    @property
    def obstacles(self) -> slice:
        return slice(self.own, self.own + SOLID * self.k_obstacles)

    @property
    def drones(self) -> slice:
        start = self.own + SOLID * self.k_obstacles
        return slice(start, start + SOLID * self.k_drones)

    @property
    def size(self) -> int:
        return self.own + SOLID * (self.k_obstacles + self.k_drones)


def euler_from_quat(q: Array) -> Array:
    """Roll, pitch, yaw (xyz convention) from xyzw quaternions."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], -1)


def nearest(vec: Array, features: Array, valid: Array, k: int) -> Array:
    """The k nearest of M neighbours as (..., k, 3 + F + 1) rows [vec, features, mask], nearest
    first; missing rows are 0. vec (..., M, 3), features (..., M, F), valid (..., M)."""
    m = vec.shape[-2]
    dist = jnp.where(valid, jnp.linalg.norm(vec, axis=-1), jnp.inf)
    if m < k:  # fewer neighbours than slots: pad with invalid rows
        pad = [(0, 0)] * (vec.ndim - 2) + [(0, k - m), (0, 0)]
        vec, features = jnp.pad(vec, pad), jnp.pad(features, pad)
        dist = jnp.pad(dist, pad[:-1], constant_values=jnp.inf)
    _, idx = jax.lax.top_k(-dist, k)
    take = lambda x: jnp.take_along_axis(x, idx[..., None], axis=-2)
    mask = jnp.isfinite(jnp.take_along_axis(dist, idx, axis=-1))[..., None]
    return jnp.concatenate([take(vec), take(features), mask], -1) * mask


def local_observation(layout: ObsLayout, pos: Array, vel: Array, quat: Array, target: Array,
                      pad_vel: Array, g: Geometry) -> Array:
    own = jnp.concatenate([vel, euler_from_quat(quat), target - pos, pad_vel, pos[..., 2:3]], -1)
    rel_obstacle_vel = g.obstacle_vel - vel[..., None, :]
    solids = nearest(g.obstacle_vec, rel_obstacle_vel, g.obstacle_valid, layout.k_obstacles)
    drones = nearest(g.drone_vec, g.drone_vel, g.drone_valid, layout.k_drones)
    b, n = pos.shape[:2]
    return jnp.concatenate([own, solids.reshape(b, n, -1), drones.reshape(b, n, -1)], -1)


def global_state(pos: Array, vel: Array, pad_pos: Array, pad_vel: Array, status: Array,
                 cyl: Array, box: Array, ped_pos: Array, ped_vel: Array) -> Array:
    """Everything in one world, flattened: (B, G)."""
    b = pos.shape[0]
    status_1hot = jax.nn.one_hot(status, 3)
    parts = [pos, vel, pad_pos, pad_vel, status_1hot, cyl, box, ped_pos, ped_vel]
    return jnp.concatenate([p.reshape(b, -1) for p in parts], -1)
