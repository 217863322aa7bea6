"""Landing-pad motion: static, linear back-and-forth, circular; closed form in time."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

STATIC, LINEAR, CIRCULAR = 0, 1, 2
MOTION_CODES = {"static": STATIC, "linear": LINEAR, "circular": CIRCULAR}


def pad_motion(t: Array, origin: Array, kind: Array, speed: Array, amplitude: Array,
               heading: Array, phase: Array) -> tuple[Array, Array]:
    """Pad centre (..., 2) and velocity (..., 2) at time `t` (shaped like `kind`, or broadcastable).

    Linear pads move along `heading` on a triangle wave of half-length `amplitude` at constant
    `speed`; circular pads go round a circle of radius `amplitude` about `origin`.
    """
    amp = jnp.maximum(amplitude, 1e-6)
    # Linear: u advances 1 per amplitude travelled; arcsin(sin) is a unit triangle wave.
    u = speed * t / amp + phase
    s = (2.0 / jnp.pi) * jnp.arcsin(jnp.sin(0.5 * jnp.pi * u))
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    lin_pos = origin + (amp * s)[..., None] * direction
    lin_vel = (speed * jnp.sign(jnp.cos(0.5 * jnp.pi * u)))[..., None] * direction
    # Circular: angle advances speed / radius per second.
    ang = speed * t / amp + phase
    ring = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
    circ_pos = origin + amp[..., None] * ring
    circ_vel = speed[..., None] * jnp.stack([-jnp.sin(ang), jnp.cos(ang)], axis=-1)
    k = kind[..., None]
    pos = jnp.where(k == LINEAR, lin_pos, jnp.where(k == CIRCULAR, circ_pos, origin))
    vel = jnp.where(k == LINEAR, lin_vel, jnp.where(k == CIRCULAR, circ_vel, 0.0 * origin))
    return pos, vel
