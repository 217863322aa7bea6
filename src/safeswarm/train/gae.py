"""Generalised advantage estimation per agent, with episodes that end three ways.

Per step t and agent: `terminal` — the drone landed or crashed (nothing follows, next value 0);
`truncated` — its world hit the time limit while it still flew (bootstrap from the value of the
state it was cut off in, `final_value`); `done` — its world's episode ended (the next step
belongs to a new episode, so the recursion stops there). Otherwise the next value is the
agent's own at t+1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array


def gae(reward: Array, value: Array, last_value: Array, terminal: Array, truncated: Array, done: Array,
        final_value: Array, gamma: float, lam: float) -> tuple[Array, Array]:
    """All (T, ...) but last_value (...): advantages and returns, each (T, ...)."""
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    next_value = jnp.where(done, jnp.where(truncated, final_value, 0.0), next_value)
    next_value = jnp.where(terminal, 0.0, next_value)
    carry_on = ~(terminal | done)

    def back(adv, x):
        r, v, nv, c = x
        delta = r + gamma * nv - v
        adv = delta + gamma * lam * c * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (reward, value, next_value, carry_on), reverse=True)
    return adv, adv + value
