"""Landing-pad motion: static, linear back-and-forth (sinusoidal), circular; closed form in time."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

STATIC, LINEAR, CIRCULAR = 0, 1, 2
MOTION_CODES = {"static": STATIC, "linear": LINEAR, "circular": CIRCULAR}


def pad_motion(t: Array, origin: Array, kind: Array, speed: Array, amplitude: Array,
               heading: Array, phase: Array) -> tuple[Array, Array, Array]:
    """Pad centre, velocity and acceleration (..., 2 each) at time `t` (shaped like `kind`, or
    broadcastable).

    Linear pads swing back and forth along `heading`, `amplitude` either side of `origin`, as a
    sinusoid whose top speed is `speed`: a platform slows down before it turns. (It was a
    triangle wave at constant speed; its instant reversals doubled a tracking drone's speed
    relative to its pad for a step, and a touchdown then was a crash.) Circular pads go round a
    circle of radius `amplitude` about `origin` at `speed`.
    """
    amp = jnp.maximum(amplitude, 1e-6)
    u = speed * t / amp + phase
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    lin_pos = origin + (amp * jnp.sin(u))[..., None] * direction
    lin_vel = (speed * jnp.cos(u))[..., None] * direction
    # Circular: angle advances speed / radius per second.
    ang = speed * t / amp + phase
    ring = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
    circ_pos = origin + amp[..., None] * ring
    circ_vel = speed[..., None] * jnp.stack([-jnp.sin(ang), jnp.cos(ang)], axis=-1)
    # Both are sinusoids of phase rate speed / amplitude: the acceleration is -(rate^2) times
    # the offset from the origin.
    rate2 = (speed / amp)[..., None] ** 2
    k = kind[..., None]
    pos = jnp.where(k == LINEAR, lin_pos, jnp.where(k == CIRCULAR, circ_pos, origin))
    vel = jnp.where(k == LINEAR, lin_vel, jnp.where(k == CIRCULAR, circ_vel, 0.0 * origin))
    acc = jnp.where((k == LINEAR) | (k == CIRCULAR), -rate2 * (pos - origin), 0.0 * origin)
    return pos, vel, acc
