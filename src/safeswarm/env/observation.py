"""Each drone's fixed-size local observation, and the global state for a centralised critic.

Local observation of drone i, in world-frame axes, physical units (normalising is the learner's
job), laid out as `ObsLayout` names it:
  vel (3) | attitude roll, pitch, yaw (3) | pad: landing point minus position (3)
  | pad_vel: the pad's velocity read PAD_LEAD_S ahead (3)
  | height above the floor (1)
  | k nearest solids (cylinders, boxes, pedestrians, other pads): closest point minus position
    (3), their velocity minus own (3), mask (1)
  | k nearest drones: relative position (3), relative velocity (3), mask (1)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jax import Array

from safeswarm.world.geometry import nearest
from safeswarm.world.world import Geometry

SOLID = 7  # features per neighbouring solid or drone
FINE = 0.2  # m: the scale of the actor's close-up view of its pad
PAD_LEAD_S = 0.08
"""s: how far ahead a pad's velocity is read (its velocity plus its acceleration times this).
The actor's command is its pad's velocity plus its own correction (the pad frame), and a drone
follows a velocity command about 60 ms late (`python bench/velocity_lag.py`), held over a policy
period (20 ms late on average): read now, a turning pad's velocity is the one the drone would
have needed 80 ms ago. Read ahead, the drone keeps pace with the pad's turn instead of chasing it."""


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


def local_observation(layout: ObsLayout, pos: Array, vel: Array, quat: Array, target: Array,
                      pad_vel: Array, g: Geometry) -> Array:
    own = jnp.concatenate([vel, euler_from_quat(quat), target - pos, pad_vel, pos[..., 2:3]], -1)
    rel_obstacle_vel = g.obstacle_vel - vel[..., None, :]
    solids = nearest(g.obstacle_vec, rel_obstacle_vel, g.obstacle_valid, layout.k_obstacles)
    drones = nearest(g.drone_vec, g.drone_vel, g.drone_valid, layout.k_drones)
    b, n = pos.shape[:2]
    return jnp.concatenate([own, solids.reshape(b, n, -1), drones.reshape(b, n, -1)], -1)


def measured(local: Array) -> Array:
    """Where sensing noise belongs in a local observation (..., size): 1 on what a sensor measures
    — the drone's own state, each present neighbour's position and velocity —, 0 on the presence
    flags and on the empty rows of neighbours that are not there (no sensor reports those)."""
    rows = local[..., ObsLayout.own:].reshape(local.shape[:-1] + (-1, SOLID))
    present = rows[..., -1:]
    on_rows = jnp.concatenate([jnp.broadcast_to(present, rows[..., :-1].shape), jnp.zeros_like(present)], -1)
    return jnp.concatenate([jnp.ones_like(local[..., :ObsLayout.own]), on_rows.reshape(local.shape[:-1] + (-1,))], -1)


def global_state(pos: Array, vel: Array, pad_pos: Array, pad_vel: Array, status: Array,
                 cyl: Array, box: Array, ped_pos: Array, ped_vel: Array) -> Array:
    """Everything in one world, flattened: (B, G)."""
    b = pos.shape[0]
    status_1hot = jax.nn.one_hot(status, 3)
    parts = [pos, vel, pad_pos, pad_vel, status_1hot, cyl, box, ped_pos, ped_vel]
    return jnp.concatenate([p.reshape(b, -1) for p in parts], -1)


FRAMES = {"world": (0.0, 0.0), "pad": (1.0, 0.0), "heading": (1.0, 1.0)}
"""An actor's frame as (pad, heading): pad — its own velocity, and its command, relative to its
pad's; heading — every horizontal vector turned so that +x points at its pad (`in_frame`)."""


def frame_of(name: str) -> tuple[float, float]:
    return FRAMES[name]


@functools.lru_cache(maxsize=8)
def _turn_pairs(size: int):
    """(partner index, sign) per feature of a local observation of `size`, for turning each
    horizontal (x, y) pair in place; features not in a pair are their own partner, sign 0."""
    import numpy as np

    first = [ObsLayout.vel.start, ObsLayout.attitude.start, ObsLayout.pad.start, ObsLayout.pad_vel.start]
    for slot in range((size - ObsLayout.own) // SOLID):  # each neighbour's relative position and velocity
        first += [ObsLayout.own + SOLID * slot, ObsLayout.own + SOLID * slot + 3]
    partner, sign = np.arange(size), np.zeros(size, np.float32)
    for i in first:
        partner[i], partner[i + 1] = i + 1, i
        sign[i], sign[i + 1] = 1.0, -1.0
    return partner, sign


def _no_turn(heading) -> bool:
    """A learner's fixed frame without heading: nothing to turn, so no turning work is traced
    (a turn by zero is exact, but changes the compiled program and with it training's figures
    in their last digits)."""
    return isinstance(heading, float) and heading == 0.0


def _heading(xp, local, on):
    """cos and sin of the angle from +x to the drone's pad (horizontal), or (1, 0) where `on` is
    0 or the drone is straight above its pad."""
    d = local[..., ObsLayout.pad.start:ObsLayout.pad.start + 2]
    r = xp.sqrt(xp.sum(d * d, axis=-1, keepdims=True))
    safe = r > 1e-6
    c = xp.where(safe, d[..., :1] / xp.where(safe, r, 1.0), 1.0)
    s = xp.where(safe, d[..., 1:] / xp.where(safe, r, 1.0), 0.0)
    return 1.0 + on * (c - 1.0), on * s


def in_frame(xp, local, frame):
    """The local observation as the actor reads it (numpy or JAX, `xp`), in `frame` = (pad,
    heading) (`FRAMES`): with pad, the drone's own velocity relative to its pad's — everything
    else in it already is relative (the pad's and the neighbours' positions and velocities) or
    the same in either frame; with heading, every horizontal pair (velocities, positions of pad
    and neighbours, roll and pitch as a tilt) turned into the frame whose +x points at the pad,
    as goal-aligned crowd-navigation policies read the scene (Chen et al., CADRL, 2017): one way
    round an obstacle on the path is then one pattern, whatever the path's direction.
    With `velocity_command`, an actor in the pad's frame flies a moving pad as a static one."""
    pad, heading = frame[0], frame[1]
    own = local[..., ObsLayout.vel] - pad * local[..., ObsLayout.pad_vel]
    x = xp.concatenate([own, local[..., ObsLayout.vel.stop:]], -1)
    if _no_turn(heading):
        return x
    partner, sign = _turn_pairs(x.shape[-1])
    c, s = _heading(xp, local, heading)
    return xp.where(xp.asarray(sign != 0), c, 1.0) * x + s * xp.asarray(sign) * x[..., partner]


def velocity_command(xp, velocity, local, frame, scale: float):
    """The velocity a drone is sent for the actor's bounded output `velocity` and the raw local
    observation: the output turned back from the heading frame (with heading), plus the pad's
    velocity (with pad), within the speed limit per axis."""
    pad, heading = frame[0], frame[1]
    if _no_turn(heading):
        return xp.clip(velocity + pad * local[..., ObsLayout.pad_vel], -scale, scale)
    c, s = _heading(xp, local, heading)
    vx, vy = velocity[..., :1], velocity[..., 1:2]
    world = xp.concatenate([c * vx - s * vy, s * vx + c * vy, velocity[..., 2:]], -1)
    return xp.clip(world + pad * local[..., ObsLayout.pad_vel], -scale, scale)
