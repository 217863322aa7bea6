"""Per-episode metrics from a finished world state, by ARCHITECTURE.md's definitions."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from safeswarm.world.world import KINDS, LANDED, WorldState


@struct.dataclass
class EpisodeMetrics:
    landed: Array  # (B, N) touched down on the own pad
    success: Array  # (B, N) landed, within the pad radius, no collision, in time
    error: Array  # (B, N) horizontal touchdown error (m), NaN if not landed
    time: Array  # (B, N) touchdown time (s), NaN if not landed
    collisions: Array  # (B, N, K) one flag per kind in KINDS order
    min_separation: Array  # (B, N) smallest clearance while flying (m)
    layout_ok: Array  # (B,) the random layout placed everything
    steps: Array  # (B,) policy steps the episode ran

    @property
    def episode_success(self) -> Array:
        return jnp.all(self.success, axis=-1)


def episode_metrics(s: WorldState, policy_hz: int, pad_radius: float) -> EpisodeMetrics:
    landed = s.status == LANDED
    kinds = jnp.stack([(s.events & bit) > 0 for bit in KINDS.values()], -1)
    clean = ~jnp.any(kinds, -1)
    success = landed & clean & (s.touchdown_error <= pad_radius)
    return EpisodeMetrics(
        landed=landed, success=success,
        error=jnp.where(landed, s.touchdown_error, jnp.nan),
        time=jnp.where(landed, s.touchdown_step / policy_hz, jnp.nan),
        collisions=kinds, min_separation=s.min_separation, layout_ok=s.layout.ok, steps=s.step,
    )
