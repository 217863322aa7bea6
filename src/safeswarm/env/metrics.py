"""Per-episode metrics from a finished world state: the paper's success, precision, landing time
and collisions."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from safeswarm.env import filter_log as fl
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
    flown: Array  # (B, N) policy steps the drone flew
    filter_changed: Array  # (B, N) of those, steps where the safety filter changed the command
    filter_correction: Array  # (B, N) summed size of its corrections (m/s)
    slack_events: Array  # (B, N) steps where it had to give up a barrier
    crash_explained: Array  # (B, N) the drone crashed within filter_log.WINDOW of a slack event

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
        flown=s.log[..., fl.FLOWN], filter_changed=s.log[..., fl.CHANGED],
        filter_correction=s.log[..., fl.CORRECTION], slack_events=s.log[..., fl.EVENTS],
        crash_explained=s.log[..., fl.EXPLAINED] > 0,
    )
