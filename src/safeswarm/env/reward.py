"""The paper's reward (eq. 1-6), term by term, plus the landing bonus."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from safeswarm.scenario.spec import Reward


@struct.dataclass
class RewardTerms:
    encourage: Array  # lambda / (|P_pad|^2 + eps)
    penalty: Array  # collision penalty, at the step of the collision
    edge: Array  # while below the landing height
    velocity: Array  # gamma * |v|^2 * (alpha + beta)
    landing: Array  # bonus at touchdown

    def total(self) -> Array:
        return self.encourage + self.penalty + self.edge + self.velocity + self.landing


def reward_terms(spec: Reward, rel_pad: Array, vel: Array, obstacle_vec: Array, obstacle_valid: Array,
                 below: Array, crashed_now: Array, landed_now: Array, flying_before: Array) -> RewardTerms:
    """Per-drone terms (..., N). `rel_pad` is position minus landing point; `obstacle_vec` the
    vectors to the closest point of each solid (..., N, M, 3). Drones that were no longer flying
    at the start of the step get nothing."""
    d2 = jnp.sum(rel_pad * rel_pad, -1)
    encourage = spec.lam / (d2 + spec.eps)
    inv = jnp.where(obstacle_valid, 1.0 / (jnp.sum(obstacle_vec * obstacle_vec, -1) + spec.eps), 0.0)
    alpha = jnp.max(inv, axis=-1, initial=0.0)
    beta = 1.0 / (d2 + spec.eps)
    velocity = spec.gamma * jnp.sum(vel * vel, -1) * (alpha + beta)
    f = flying_before.astype(d2.dtype)
    return RewardTerms(
        encourage=encourage * f,
        penalty=spec.collision_penalty * crashed_now * f,
        edge=spec.edge_penalty * below * f,
        velocity=velocity * f,
        landing=spec.landing_bonus * landed_now * f,
    )
