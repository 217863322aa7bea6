"""Run whole episodes of a policy in the batched environment and collect their metrics."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from safeswarm.env.landing_env import LandingEnv
from safeswarm.env.metrics import EpisodeMetrics, episode_metrics
from safeswarm.policies import Policy

EVAL_STREAM = 0x5AFE  # folded into the seed so evaluation never reuses a training episode


def episode_keys(seed: int, start: int, count: int) -> jax.Array:
    base = jax.random.fold_in(jax.random.key(seed), EVAL_STREAM)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + count))


def worlds_per_device(worlds: int, devices: int) -> int:
    """Worlds each of `devices` devices holds so that together they hold at least `worlds`."""
    return -(-worlds // devices)


def _rollout(env: LandingEnv, act, keys: jax.Array) -> EpisodeMetrics:
    """Whole episodes from `keys`, `act(key, obs)` choosing every action."""
    s, obs = env.reset_from(keys)
    act_key = jax.random.fold_in(keys[0], 1)

    def cond(carry):
        s, _, done, t, _ = carry
        return (t < env.scenario.max_steps) & ~jnp.all(done)

    def body(carry):
        s, obs, done, t, _ = carry
        action = act(jax.random.fold_in(act_key, t), obs.local)
        s, obs, _, step_done, info = env.step_once(s, action)
        return s, obs, done | step_done, t + 1, info.final

    first = episode_metrics(s, env.scenario.policy_hz, env.scenario.pads.radius)
    carry = (s, obs, jnp.zeros(env.n_worlds, bool), jnp.array(0), first)
    return jax.lax.while_loop(cond, body, carry)[4]


@partial(jax.jit, static_argnums=(0, 1))
def _run_batch(env: LandingEnv, policy: Policy, keys: jax.Array) -> EpisodeMetrics:
    return _rollout(env, policy, keys)


@partial(jax.jit, static_argnums=(0, 1))
def _run_batch_with(env: LandingEnv, policy, params, keys: jax.Array) -> EpisodeMetrics:
    return _rollout(env, lambda key, obs: policy(params, key, obs), keys)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _run_batch_sharded(env: LandingEnv, policy: Policy, devices: int, keys: jax.Array) -> EpisodeMetrics:
    """Each of `devices` XLA devices runs its own `env.n_worlds` of the keys to their end."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(jax.devices()[:devices], ("d",))
    return jax.shard_map(lambda k: _rollout(env, policy, k), mesh=mesh, in_specs=P("d"), out_specs=P("d"),
                         check_vma=False)(keys)


def run_episodes(env: LandingEnv, policy: Policy, episodes: int, seed: int,
                 progress: bool = True, params=None, devices: int = 1) -> dict[str, np.ndarray]:
    """Metrics of `episodes` episodes as numpy arrays with a leading episode axis. With
    `params`, the policy is `policy(params, key, obs)` and `params` a traced argument: a
    learner's changing parameters do not recompile the episodes. With `devices` > 1, `env`
    holds one device's worlds and every device flies its own share (both cores of a CPU, as
    host devices: `runtime.configure_jax`); an episode still depends only on its key."""
    if devices > 1 and params is not None:
        raise ValueError("run_episodes: params and devices > 1 together are not supported")
    if devices > len(jax.devices()):
        from safeswarm.errors import SafeSwarmError

        raise SafeSwarmError(f"devices: {devices} asked, JAX has {len(jax.devices())} "
                             "(the CLI's --devices sets them up before JAX starts)")
    if devices > 1:
        run = lambda e, p, k: _run_batch_sharded(e, p, devices, k)  # noqa: E731
    else:
        run = _run_batch if params is None else lambda e, p, k: _run_batch_with(e, p, params, k)  # noqa: E731
    batch = env.n_worlds * devices
    chunks = []
    with tqdm(total=episodes, unit="ep", disable=not progress, desc="episodes", leave=False) as bar:
        for start in range(0, episodes, batch):
            keys = episode_keys(seed, start, batch)
            m = jax.device_get(run(env, policy, keys))
            take = min(batch, episodes - start)
            chunks.append(jax.tree.map(lambda x: np.asarray(x)[:take], m))
            bar.update(take)
    return {f: np.concatenate([getattr(c, f) for c in chunks]) for f in EpisodeMetrics.__dataclass_fields__}
