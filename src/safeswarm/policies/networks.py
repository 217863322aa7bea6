"""The shared actor (each drone's local observation → bounded velocity) and the critics.

The actor's velocity is a tanh-squashed Gaussian scaled to the speed limit: a = v_max·tanh(z),
z ~ N(μ(o), σ), by default relative to the drone's pad (`velocity_command`). Rollouts keep z,
so the PPO ratio needs only the Gaussian (the tanh Jacobian is the same under old and new
parameters); `log_prob` gives the bounded action's own density.
With BarrierNet the actor also outputs logits for the safety filter's class-K gains.

Two actors (`ACTORS`): `mlp` reads the observation as one vector; `attention` reads the drone's
own state as a vector and each group of neighbours (solids, drones) as a set — each row embedded
by one shared layer, the group pooled by attention weights the drone computes from the row and
its own state — so that what it does is the same whatever order its neighbours come in, and
its parameters do not depend on how many rows a group holds.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from safeswarm.env.observation import FINE, SOLID, ObsLayout

LOG_2PI = float(np.log(2 * np.pi))
ACTION_FRAMES = ("pad", "world", "heading")
ACTORS = ("mlp", "attention")
EMBED = 64  # width of the attention actor's own-state and neighbour embeddings
ACTOR_INPUT = "normalised-obs+fine-pad-1"  # recorded with a policy; what `actor_input` computes


def actor_input(stats, local: Array, shared_rows: int | None = None) -> Array:
    """What the actor reads: the normalised observation, and the vector to the landing point on
    a fine scale, tanh(d / 0.2 m). Normalised by its spread over the whole flight (metres), a
    centimetre is a few thousandths of a unit; the close-up view makes the last centimetres as
    visible as the first metres. `shared_rows`: the attention actor's k_obstacles — each
    neighbour group's rows normalised alike (`shared_row_stats`)."""
    if shared_rows is not None:
        mean, var = shared_row_stats(jnp, stats.mean, stats.var, local.shape[-1], shared_rows)
        stats = stats.replace(mean=mean, var=var)
    return jnp.concatenate([stats(local), jnp.tanh(local[..., ObsLayout.pad] / FINE)], -1)


def actor_input_size(obs_size: int) -> int:
    return obs_size + 3


def shared_rows(actor: str, k_obstacles: int) -> int | None:
    """What `actor_input` is told for an actor of kind `actor` (`ACTORS`) on a scenario sensing
    `k_obstacles` solids: attention normalises each neighbour group's rows alike, the MLP each
    slot on its own (None)."""
    return k_obstacles if actor == "attention" else None


def groups(obs_size: int, k_obstacles: int) -> tuple[tuple[int, int], ...]:
    """(first feature, rows) of each neighbour group in a local observation: solids, drones."""
    k_drones = (obs_size - ObsLayout.own) // SOLID - k_obstacles
    return (ObsLayout.own, k_obstacles), (ObsLayout.own + SOLID * k_obstacles, k_drones)


def shared_row_stats(xp, mean, var, obs_size: int, k_obstacles: int):
    """The normaliser's mean and variance with every row of a neighbour group given the group's
    pooled statistics (the mixture of its rows'), and presence flags passed through as 0 / 1:
    normalised per slot, the nearest neighbour and the third would be scaled differently and
    the attention actor's output would depend on their order."""
    out_m, out_v = [mean[:ObsLayout.own]], [var[:ObsLayout.own]]
    for start, k in groups(obs_size, k_obstacles):
        m = mean[start:start + SOLID * k].reshape(k, SOLID)
        v = var[start:start + SOLID * k].reshape(k, SOLID)
        pm = m.mean(0)
        pv = (v + (m - pm) ** 2).mean(0)
        flag = xp.arange(SOLID) == SOLID - 1
        pm, pv = xp.where(flag, 0.0, pm), xp.where(flag, 1.0, pv)
        out_m.append(xp.tile(pm, k))
        out_v.append(xp.tile(pv, k))
    return xp.concatenate(out_m), xp.concatenate(out_v)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 0.01

    @nn.compact
    def __call__(self, x: Array) -> Array:
        # The layers see one matrix of rows: XLA:CPU lowers the backward pass of a dot over
        # (world, drone, features) to a slower loop than its rank-2 matrix kernel; an update
        # with the world critic took 1.13-1.39x as long with the axes kept (bench/mlp_layout.py).
        lead = x.shape[:-1]
        x = x.reshape((-1, x.shape[-1]))
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x))
        x = nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)
        return x.reshape(lead + (self.out,))


class NeighbourAttention(nn.Module):
    """An actor input (..., obs + 3 fine) → own embedding ⊕ one attention-pooled embedding per
    neighbour group (..., 3 · EMBED). Row j of a group: h_j = tanh(W [row_j, e_own]), weight
    softmax_j(w·h_j) over the rows present (flag 1), pooled Σ weight_j h_j (0 with none present).
    Inputs must be normalised with `shared_row_stats`."""
    k_obstacles: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        size = x.shape[-1] - 3
        own_in = jnp.concatenate([x[..., :ObsLayout.own], x[..., size:]], -1)
        lead = own_in.shape[:-1]
        e_own = nn.tanh(nn.Dense(EMBED, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(
            own_in.reshape((-1, own_in.shape[-1]))))
        parts = [e_own]
        for start, k in groups(size, self.k_obstacles):
            rows = x[..., start:start + SOLID * k].reshape((-1, k, SOLID))
            present = rows[..., -1] > 0.5
            pair = jnp.concatenate([rows, jnp.broadcast_to(e_own[:, None], (e_own.shape[0], k, EMBED))], -1)
            h = nn.tanh(nn.Dense(EMBED, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(
                pair.reshape((-1, SOLID + EMBED)))).reshape((-1, k, EMBED))
            score = nn.Dense(1, kernel_init=nn.initializers.orthogonal(0.01))(h.reshape((-1, EMBED))).reshape((-1, k))
            parts.append(attention_pool(jnp, score, present, h))
        return jnp.concatenate(parts, -1).reshape(lead + (EMBED * len(parts),))


def attention_pool(xp, score, present, h):
    """Σ_j softmax(score)_j h_j over the rows present; 0 where none is."""
    s = xp.where(present, score, -1e9)
    e = xp.exp(s - s.max(-1, keepdims=True)) * present
    w = e / xp.maximum(e.sum(-1, keepdims=True), 1e-9)
    return (w[..., None] * h).sum(-2)


class Actor(nn.Module):
    hidden: Sequence[int]
    extra: int = 0  # BarrierNet gain logits
    init_log_std: float = -0.5
    encoder: str = "mlp"
    k_obstacles: int = 0  # the attention actor's split of its input into groups

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array, Array]:
        x = NeighbourAttention(self.k_obstacles)(obs) if self.encoder == "attention" else obs
        out = MLP(self.hidden, 3 + self.extra)(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (3,))
        return out[..., :3], jnp.broadcast_to(log_std, out[..., :3].shape), out[..., 3:]


class Critic(nn.Module):
    """Values of x (..., size): (...) with `outputs` None, else (..., outputs) — one value per
    drone from one pass over a world's state."""
    hidden: Sequence[int]
    outputs: int | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        v = MLP(self.hidden, self.outputs or 1, out_scale=1.0)(x)
        return v[..., 0] if self.outputs is None else v


def gaussian_log_prob(z: Array, mean: Array, log_std: Array) -> Array:
    return jnp.sum(-0.5 * ((z - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * LOG_2PI, axis=-1)


def log_det_squash(z: Array, scale: float) -> Array:
    """log |da/dz| of a = scale·tanh(z), summed over components; stable for large |z|."""
    return jnp.sum(np.log(scale) + 2.0 * (np.log(2.0) - z - jax.nn.softplus(-2.0 * z)), axis=-1)


def log_prob(z: Array, mean: Array, log_std: Array, scale: float) -> Array:
    """Density of the bounded action a = scale·tanh(z) at that a."""
    return gaussian_log_prob(z, mean, log_std) - log_det_squash(z, scale)


def entropy(log_std: Array) -> Array:
    """Entropy of the Gaussian before squashing (the usual surrogate for a squashed policy)."""
    return jnp.sum(log_std + 0.5 * (LOG_2PI + 1.0), axis=-1)


def squashed_entropy(z: Array, mean: Array, log_std: Array) -> Array:
    """Entropy of the action tanh(z) itself, z ~ N(mean, σ), estimated at the rollout's samples
    z: the Gaussian's entropy plus E[Σ log(1 − tanh² z)], reparameterised (z = mean + σ·ε, ε
    held fixed) so that both the spread and the mean feel it. The bonus the entropy term
    pays: a bonus on the Gaussian's entropy alone grows σ without bound once tanh saturates —
    more spread, the same ±limit actions (docs/notes.md)."""
    eps = jax.lax.stop_gradient((z - mean) / jnp.exp(log_std))
    zr = mean + jnp.exp(log_std) * eps
    log_det = 2.0 * (jnp.log(2.0) - zr - jax.nn.softplus(-2.0 * zr))  # log(1 - tanh²), stable
    return entropy(log_std) + jnp.sum(log_det, -1)
