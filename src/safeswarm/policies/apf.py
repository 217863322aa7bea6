"""The classical baseline: PID toward the pad plus an artificial potential field (MARLander's).

It reads only each drone's local observation, like the learned policy, so it is a drop-in
decentralised controller. Attraction: proportional toward the pad with the pad's velocity fed
forward, descending along a glide slope so that the last metres are vertical and slow.
Repulsion: the classic (1/d - 1/d0)/d^2 field from the nearest solids and drones, with a small
swirl (a 90-degree turn of the horizontal push) so that head-on meetings do not stall.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jax import Array

from safeswarm.env.observation import SOLID, ObsLayout


@dataclass(frozen=True)
class APFGains:
    kp: float = 1.0  # 1/s, horizontal attraction
    kz: float = 1.2  # 1/s, vertical
    cruise_speed: float = 0.8  # m/s
    descent_speed: float = 0.3  # m/s, below the touchdown limit
    glide_slope: float = 0.6  # height above the pad per metre of horizontal distance
    k_rep: float = 0.04
    influence: float = 0.8  # m, d0 for solids
    drone_influence: float = 0.5  # m, d0 for drones
    swirl: float = 0.5
    max_push: float = 0.8  # m/s, so that repulsion never throws a drone across the arena


def _push(vec: Array, mask: Array, clearance: Array, d0: float, k: float) -> Array:
    d = jnp.maximum(clearance, 0.02)
    mag = jnp.where((d < d0) & (mask > 0), k * (1.0 / d - 1.0 / d0) / (d * d), 0.0)
    away = -vec / jnp.maximum(jnp.linalg.norm(vec, axis=-1, keepdims=True), 1e-6)
    return jnp.sum(mag[..., None] * away, axis=-2)


def apf_action(obs: Array, layout: ObsLayout, drone_radius: float, max_speed: float,
               gains: APFGains = APFGains()) -> Array:
    """Velocity commands (..., 3) from local observations (..., obs_size)."""
    pad, pad_vel = obs[..., layout.pad], obs[..., layout.pad_vel]
    h = jnp.linalg.norm(pad[..., :2], axis=-1, keepdims=True)
    v_xy = gains.kp * pad[..., :2]
    speed = jnp.linalg.norm(v_xy, axis=-1, keepdims=True)
    v_xy = v_xy * jnp.minimum(1.0, gains.cruise_speed / jnp.maximum(speed, 1e-6)) + pad_vel[..., :2]
    height = -pad[..., 2:3]  # above the landing point
    desired = gains.glide_slope * jnp.maximum(h - 0.03, 0.0)
    v_z = jnp.clip(gains.kz * (desired - height), -gains.descent_speed, gains.cruise_speed)
    v = jnp.concatenate([v_xy, v_z], -1)

    solids = obs[..., layout.obstacles].reshape(obs.shape[:-1] + (layout.k_obstacles, SOLID))
    vec, mask = solids[..., :3], solids[..., 6]
    push = _push(vec, mask, jnp.linalg.norm(vec, axis=-1) - drone_radius, gains.influence, gains.k_rep)
    drones = obs[..., layout.drones].reshape(obs.shape[:-1] + (layout.k_drones, SOLID))
    dvec, dmask = drones[..., :3], drones[..., 6]
    push = push + _push(dvec, dmask, jnp.linalg.norm(dvec, axis=-1) - 2 * drone_radius,
                        gains.drone_influence, gains.k_rep)
    size = jnp.linalg.norm(push, axis=-1, keepdims=True)
    push = push * jnp.minimum(1.0, gains.max_push / jnp.maximum(size, 1e-6))
    swirl = gains.swirl * jnp.stack([-push[..., 1], push[..., 0], jnp.zeros_like(push[..., 0])], -1)
    return jnp.clip(v + push + swirl, -max_speed, max_speed)
