"""Pedestrians: the social force model among themselves, around obstacles and pads, inside walls.

Pedestrians ignore drones (the worst case for the drones). One call advances one policy step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from safeswarm.scenario.spec import Pedestrians


@struct.dataclass
class Crowd:
    pos: Array  # (P, 2)
    vel: Array  # (P, 2)
    goal: Array  # (P, 2)
    speed: Array  # (P,) preferred speed
    timer: Array  # (P,) seconds since the goal was chosen


def _repel(gap: Array, normal: Array, strength: float, spread: float) -> Array:
    return (strength * jnp.exp(-gap / spread))[..., None] * normal


def _unit(v: Array) -> tuple[Array, Array]:
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    return v / jnp.maximum(n, 1e-9), n[..., 0]


def crowd_step(key: Array, crowd: Crowd, spec: Pedestrians, dt: float, half_size: Array,
               disc_centres: Array, disc_radii: Array, box_centres: Array, box_halves: Array) -> Crowd:
    """One step of one world's crowd. Discs are cylinders and pads (P x D), boxes axis-aligned."""
    if crowd.pos.shape[0] == 0:
        return crowd
    r, strength, spread = spec.radius, spec.repulsion_strength, spec.repulsion_range
    to_goal, _ = _unit(crowd.goal - crowd.pos)
    force = (crowd.speed[:, None] * to_goal - crowd.vel) / spec.relaxation_time
    # Other pedestrians (the diagonal is masked out).
    n_p = crowd.pos.shape[0]
    normal, dist = _unit(crowd.pos[:, None, :] - crowd.pos[None, :, :])
    push = _repel(dist - 2 * r, normal, strength, spread) * (1.0 - jnp.eye(n_p))[..., None]
    force = force + push.sum(axis=1)
    # Cylinders and pads.
    if disc_centres.shape[0]:
        normal, dist = _unit(crowd.pos[:, None, :] - disc_centres[None])
        force = force + _repel(dist - disc_radii[None] - r, normal, strength, spread).sum(axis=1)
    if box_centres.shape[0]:
        nearest = jnp.clip(crowd.pos[:, None, :], box_centres - box_halves, box_centres + box_halves)
        normal, dist = _unit(crowd.pos[:, None, :] - nearest)
        force = force + _repel(dist - r, normal, strength, spread).sum(axis=1)
    # Walls: each pushes along its inward normal.
    low_gap = crowd.pos + half_size - r
    high_gap = half_size - crowd.pos - r
    force = force + strength * (jnp.exp(-low_gap / spread) - jnp.exp(-high_gap / spread))
    vel = crowd.vel + force * dt
    vmax = 1.3 * crowd.speed[:, None]
    vel = vel * jnp.minimum(1.0, vmax / jnp.maximum(jnp.linalg.norm(vel, axis=-1, keepdims=True), 1e-9))
    pos = jnp.clip(crowd.pos + vel * dt, -half_size + r, half_size - r)
    # Its velocity is how it moved: one pressed against a wall slides along it. Kept pressing
    # into the wall, it told every drone's filter it was walking away while it slid into them.
    vel = (pos - crowd.pos) / dt
    timer = crowd.timer + dt
    reached = (jnp.linalg.norm(crowd.goal - pos, axis=-1) < spec.goal_tolerance) | (timer > spec.goal_timeout)
    fresh = jax.random.uniform(key, crowd.goal.shape, minval=-1.0, maxval=1.0) * (half_size - r - 0.2)
    goal = jnp.where(reached[:, None], fresh, crowd.goal)
    return Crowd(pos=pos, vel=vel, goal=goal, speed=crowd.speed, timer=jnp.where(reached, 0.0, timer))
