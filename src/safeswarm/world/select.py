"""Per-world selection over a batched pytree: episode resets and layout redraws both use it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array


def select_worlds(done: Array, new, old):
    """Per world, `new` where done (B,) else `old`, over any pytree whose leaves lead with B.

    Leaves without the batch axis (counters, PRNG keys) keep their old value.
    """
    b = done.shape[0]

    def pick(n, o):
        if not hasattr(n, "ndim") or n.ndim == 0 or n.shape[0] != b:
            return o
        if jax.dtypes.issubdtype(n.dtype, jax.dtypes.prng_key):
            return o
        return jnp.where(done.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)

    return jax.tree.map(pick, new, old)
