"""Per-episode counters of the safety filter, kept in `WorldState.log` (B, N, SIZE).

A slack event is a step where the filter had to give up a barrier (slack above the configured
threshold). A crash is "explained" by the filter when a slack event came at most WINDOW seconds
before it: the filter saw the collision coming and could not prevent it (a pedestrian faster
than the drone, say), as opposed to a collision the filter never noticed.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

FLOWN, CHANGED, CORRECTION, EVENTS, LAST_EVENT, EXPLAINED = range(6)
SIZE = 6
WINDOW = 1.0  # s


def update(log: Array, flying: Array, changed: Array, correction: Array, event: Array, crashed: Array,
           step: Array, policy_hz: int) -> Array:
    """Add one policy step: flying (B, N) before the step, crashed (B, N) during it; step (B,)."""
    f = flying.astype(log.dtype)
    # LAST_EVENT holds the step of the latest slack event plus one: 0 is a fresh log, and an
    # event at the episode's first step still counts.
    t = step[:, None].astype(log.dtype) + 1
    last = jnp.where(flying & event, t, log[..., LAST_EVENT])
    explained = crashed & (last > 0) & (t - last <= WINDOW * policy_hz)
    return jnp.stack([
        log[..., FLOWN] + f,
        log[..., CHANGED] + f * changed,
        log[..., CORRECTION] + f * correction,
        log[..., EVENTS] + f * event,
        last,
        jnp.maximum(log[..., EXPLAINED], explained.astype(log.dtype)),
    ], -1)
