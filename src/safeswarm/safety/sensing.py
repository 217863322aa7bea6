"""What the filter of each drone in the JAX world senses: its k nearest solids and drones.

The same k nearest as the drone's observation (`env.observation.nearest`), from the same
geometry, plus two facts the observation does not carry: whether a solid is a pedestrian (its
class-K gain differs) and whether a neighbouring drone still flies (then it shares the work).
"""

from __future__ import annotations

import jax.numpy as jnp

from safeswarm.env.observation import nearest
from safeswarm.safety.barriers import PEDESTRIAN, STATIC
from safeswarm.safety.filter import Sensed
from safeswarm.world.world import FLYING, Geometry, World, WorldState


def sense(world: World, s: WorldState, g: Geometry, k_obstacles: int, k_drones: int) -> tuple[Sensed, Sensed]:
    b, n, m = g.obstacle_valid.shape
    kind = jnp.where(world.solid_is_pedestrian, PEDESTRIAN, STATIC).astype(jnp.float32)
    feats = jnp.concatenate([g.obstacle_vel, jnp.broadcast_to(kind[:, None], (b, n, m, 1))], -1)
    rows = nearest(g.obstacle_vec, feats, g.obstacle_valid, k_obstacles)
    solids = Sensed(vec=rows[..., :3], vel=rows[..., 3:6], tag=rows[..., 6].astype(jnp.int32), mask=rows[..., 7] > 0)

    vel = world.drone_vel(s)
    other_vel = g.drone_vel + vel[:, :, None]
    flying = jnp.broadcast_to((s.status == FLYING)[:, None, :, None], (b, n, n, 1)).astype(jnp.float32)
    rows = nearest(g.drone_vec, jnp.concatenate([other_vel, flying], -1), g.drone_valid, k_drones)
    drones = Sensed(vec=rows[..., :3], vel=rows[..., 3:6], tag=rows[..., 6] > 0, mask=rows[..., 7] > 0)
    return solids, drones
