"""MAPPO / IPPO compiled end to end: one jitted program runs a rollout over the batched
environment (with the safety filter inside it) and the PPO update on it.

Every drone is an agent with the shared actor on its local observation. MAPPO's critic sees the
world's global state and which agent it is valuing; IPPO's sees the agent's own observation.
Log-probabilities are those of the nominal action (what the policy chose); the filter sits in
the environment and its correction is penalised in the reward.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax import Array

from safeswarm.env.landing_env import LandingEnv, Observation
from safeswarm.env.observation import in_frame, velocity_command
from safeswarm.policies.networks import (
    Actor,
    Critic,
    actor_input,
    actor_input_size,
    entropy,
    gaussian_log_prob,
    shared_rows,
    squashed_entropy,
)
from safeswarm.policies.normalize import RunningStats
from safeswarm.safety.barriers import N_GAINS, alpha_from_logits
from safeswarm.train.config import TrainConfig
from safeswarm.train.gae import gae

METRICS = ("reward", "value_loss", "policy_loss", "entropy", "episodes", "success_rate", "collision_rate",
           "intervention_rate", "drone_landing_rate", "precision_cm",
           "time_s")


@struct.dataclass
class Params:
    actor: dict
    critic: dict


@struct.dataclass
class Learner:
    params: Params
    opt_state: optax.OptState
    obs_stats: RunningStats
    critic_stats: RunningStats
    value_stats: RunningStats  # of the returns: the critic predicts them standardised


@struct.dataclass
class RunnerState:
    learner: Learner
    env_state: object
    obs: Observation
    key: Array
    update: Array  # () updates done
    noise: Array | None = None  # (B, N, 3) each drone's exploration noise, with correlated noise only


class MAPPO:
    """`env` holds the worlds of one device; with `devices` > 1 every device steps its own
    `env.n_worlds` worlds and the gradients, normalisers and metrics are averaged across them."""

    def __init__(self, env: LandingEnv, cfg: TrainConfig, devices: int = 1):
        self.devices = devices
        if not env.final_obs:
            raise ValueError("MAPPO needs LandingEnv(..., final_obs=True) to bootstrap truncated episodes")
        self.env, self.cfg = env, cfg.validate()
        self.n = env.n_agents
        k = env.scenario.sensing.k_obstacles
        self.actor = Actor(cfg.hidden, extra=N_GAINS if cfg.barriernet else 0, init_log_std=cfg.init_log_std,
                           encoder=cfg.actor, k_obstacles=k)
        self.shared_rows = shared_rows(cfg.actor, k)
        self.per_world = cfg.critic == "world"
        self.critic = Critic(cfg.hidden, outputs=self.n if self.per_world else None)
        self.specific = cfg.critic == "specific"
        self.critic_size = (env.obs_size if cfg.algo == "ippo" else
                            env.state_size if self.per_world else
                            env.state_size + env.obs_size if self.specific else env.state_size + self.n)
        # Actor and critic clip their gradients each on its own: under one global norm, the
        # critic's large early errors (landing bonus, crash penalty) shrank the actor's steps too.
        own = lambda: optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=1e-5))
        self.tx = optax.multi_transform({"actor": own(), "critic": own()}, Params(actor="actor", critic="critic"))
        self.scale = env.scenario.max_speed

    # -- pieces -------------------------------------------------------------------------------
    def critic_input(self, obs: Observation) -> Array:
        if self.cfg.algo == "ippo":
            return obs.local
        if self.per_world:
            return obs.state
        b = obs.state.shape[0]
        own = obs.local if self.specific else jnp.broadcast_to(jnp.eye(self.n), (b, self.n, self.n))
        return jnp.concatenate([jnp.broadcast_to(obs.state[:, None], (b, self.n, obs.state.shape[-1])), own], -1)

    def actor_obs(self, local: Array) -> Array:
        """What the actor reads of the local observations (and its normaliser learns from)."""
        return in_frame(jnp, local, self.cfg.frame)

    def act(self, params: Params, stats: RunningStats, local: Array, key: Array | None, noise: Array | None = None):
        """(z, action, gains) for local observations; key None: the mean action (deterministic);
        `noise`: the standard normal draw to use instead of one from `key`."""
        mean, log_std, logits = self.actor.apply(params.actor, actor_input(stats, self.actor_obs(local), self.shared_rows))
        if noise is None and key is not None:
            noise = jax.random.normal(key, mean.shape)
        z = mean if noise is None else mean + jnp.exp(log_std) * noise
        gains = alpha_from_logits(jnp, self.env.safety, logits) if self.cfg.barriernet else None
        action = velocity_command(jnp, self.scale * jnp.tanh(z), local, self.cfg.frame, self.scale)
        return z, action, gains, mean, log_std

    def value(self, learner: "Learner", obs: Observation) -> Array:
        """The value in reward units: the critic predicts returns standardised by the running
        statistics of the returns (value normalisation, as MAPPO does), so its targets stay
        near unit scale whatever the landing bonus and crash penalty are."""
        v = self.critic.apply(learner.params.critic, learner.critic_stats(self.critic_input(obs)))
        return v * jnp.sqrt(learner.value_stats.var[0] + 1e-8) + learner.value_stats.mean[0]

    # -- init ---------------------------------------------------------------------------------
    def _init(self, key: Array, local: bool = False) -> RunnerState:
        k_env, k_a, k_c, k_off, key = jax.random.split(key, 5)
        env_state, obs = self.env.reset(self._local_key(k_env) if local else k_env)
        # Worlds reset together would stay in step for ever (most episodes run to the time
        # limit), and every update would see one phase of flight only — take-off, approach or
        # hover — in turn. Each world's first episode starts its clock at a random time
        # instead (it is truncated early, and bootstrapped); after that they stay spread out.
        offset = jax.random.randint(self._local_key(k_off) if local else k_off, env_state.step.shape, 0,
                                    self.env.scenario.max_steps)
        env_state = env_state.replace(step=offset.astype(env_state.step.dtype))
        params = Params(actor=self.actor.init(k_a, jnp.zeros((1, actor_input_size(self.env.obs_size)))),
                        critic=self.critic.init(k_c, jnp.zeros((1, self.critic_size))))
        learner = Learner(params=params, opt_state=self.tx.init(params),
                          obs_stats=RunningStats.create(self.env.obs_size),
                          critic_stats=RunningStats.create(self.critic_size), value_stats=RunningStats.create(1))
        noise = None
        if self.cfg.noise_correlation > 0:
            noise = jax.random.normal(jax.random.fold_in(self._local_key(k_off) if local else k_off, 1),
                                      env_state.status.shape + (3,))
        return RunnerState(learner=learner, env_state=env_state, obs=obs, key=key, update=jnp.array(0), noise=noise)

    # -- one iteration ------------------------------------------------------------------------
    # -- across devices -----------------------------------------------------------------------
    def _total(self, x):
        return jax.lax.psum(x, "d") if self.devices > 1 else x

    def _mean(self, x):
        return jax.lax.pmean(x, "d") if self.devices > 1 else x

    def _local_key(self, key: Array) -> Array:
        return jax.random.fold_in(key, jax.lax.axis_index("d")) if self.devices > 1 else key

    def _specs(self, tree, batched_size: int):
        """Partition specs: the environments and observations split along the world axis, the
        learner, key and counters replicated; metrics (a dict of scalars) replicated."""
        from jax.sharding import PartitionSpec as P

        def by_shape(x):
            return P("d") if getattr(x, "ndim", 0) >= 1 and x.shape[0] == batched_size else P()

        if isinstance(tree, RunnerState):
            rep = lambda t: jax.tree.map(lambda _: P(), t)
            return RunnerState(learner=rep(tree.learner), env_state=jax.tree.map(by_shape, tree.env_state),
                               obs=jax.tree.map(lambda _: P("d"), tree.obs), key=P(), update=P(),
                               noise=None if tree.noise is None else P("d"))
        if isinstance(tree, tuple):
            return tuple(self._specs(t, batched_size) for t in tree)
        return jax.tree.map(lambda _: P(), tree)  # a key, or the metrics

    def _sharded(self, fn, args_like, out_like):
        """fn run on every device over its part of the world axis (shard_map)."""
        from jax.sharding import Mesh

        mesh = Mesh(jax.devices()[: self.devices], ("d",))
        big = self.env.n_worlds * self.devices
        return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=(self._specs(args_like, big),),
                                     out_specs=self._specs(out_like, big), check_vma=False))

    def init(self, key: Array) -> RunnerState:
        if self.devices == 1:
            return self._init(key)
        shapes = jax.eval_shape(self._init, key)
        # Global shapes: the world axis of every device side by side.
        wide = lambda x: jax.ShapeDtypeStruct((x.shape[0] * self.devices,) + x.shape[1:], x.dtype)
        env_wide = lambda x: wide(x) if x.ndim and x.shape[0] == self.env.n_worlds else x
        glob = shapes.replace(env_state=jax.tree.map(env_wide, shapes.env_state), obs=jax.tree.map(wide, shapes.obs))
        fn = self._sharded(lambda k: self._init(k, local=True), key, glob)
        return fn(key)

    @partial(jax.jit, static_argnums=0)
    def _iterate_one(self, rs: RunnerState, lr_scale: Array) -> tuple[RunnerState, dict]:
        return self._iterate(rs, lr_scale)

    def iterate(self, rs: RunnerState, lr_scale: float = 1.0) -> tuple[RunnerState, dict]:
        """One rollout and update; `lr_scale` multiplies the learning rate (an argument, not a
        constant of the program, so a schedule does not recompile it)."""
        scale = jnp.asarray(lr_scale, jnp.float32)
        if self.devices == 1:
            return self._iterate_one(rs, scale)
        if not hasattr(self, "_iterate_many"):
            out = jax.eval_shape(self._iterate_one_shape, rs)
            self._iterate_many = self._sharded(lambda a: self._iterate(*a), (rs, scale), out)
        return self._iterate_many((rs, scale))

    def _iterate_one_shape(self, rs):
        # Shapes of one iteration's output in the global view: the same as its input for the
        # state, scalars for the metrics.
        return rs, {k: jax.ShapeDtypeStruct((), jnp.float32) for k in METRICS}

    def rollout(self, lr: "Learner", env_state, obs: Observation, key: Array, noise: Array | None = None):
        """`cfg.rollout` steps of every world under the current policy, through the filter:
        ((env_state, obs, noise) after them, the trajectory). Pure; `_iterate` runs it, and
        `bench train` times it alone. `noise`: with `cfg.noise_correlation` > 0, each drone's
        exploration noise before the first step, and after the last in the result (None
        without; the trajectory's "noise" records it after each step)."""
        cfg, env = self.cfg, self.env
        rho = cfg.noise_correlation

        def step(carry, key):
            s, obs = carry[:2]
            if rho > 0:
                # Exploration noise correlated in time (an AR(1) process of unit variance): a
                # velocity command's deviation then lasts about 1 / (1 - rho) steps, long enough
                # for a drone whose reference slews at 2 m/s^2 to move aside at all; white noise
                # averages out within a few steps. A new episode starts from a fresh draw.
                key, k_fresh = jax.random.split(key)
                eps = rho * carry[2] + jnp.sqrt(1 - rho ** 2) * jax.random.normal(key, carry[2].shape)
                z, action, gains, mean, log_std = self.act(lr.params, lr.obs_stats, obs.local, None, eps)
            else:
                z, action, gains, mean, log_std = self.act(lr.params, lr.obs_stats, obs.local, key)
            v = self.value(lr, obs)
            s, nxt, reward, done, info = env.step(s, action, gains)
            reward = reward - cfg.correction_penalty * info.filtered.correction ** 2
            v_final = self.value(lr, info.final_obs)
            out = dict(local=self.actor_obs(obs.local), critic_in=self.critic_input(obs), active=obs.active, z=z,
                       logp=gaussian_log_prob(z, mean, log_std), value=v, reward=reward,
                       terminal=info.agent_done, done=done, truncated=info.truncated, final_value=v_final,
                       success=info.final.success, collided=jnp.any(info.final.collisions, -1),
                       touched=info.final.landed, error=jnp.where(info.final.landed, info.final.error, 0.0),
                       time=jnp.where(info.final.landed, info.final.time, 0.0),
                       intervened=info.filtered.changed & obs.active, landed=info.agent_landed)
            if rho > 0:
                eps = jnp.where(done[:, None, None], jax.random.normal(k_fresh, eps.shape), eps)
                out["noise"] = eps
                return (s, nxt, eps), out
            return (s, nxt), out

        carry = (env_state, obs) if rho == 0 else (env_state, obs, noise)
        (env_state, obs, *rest), traj = jax.lax.scan(step, carry, jax.random.split(key, cfg.rollout))
        return (env_state, obs, rest[0] if rest else None), traj

    def _iterate(self, rs: RunnerState, lr_scale: Array | float = 1.0) -> tuple[RunnerState, dict]:
        key, k_roll, k_upd = jax.random.split(rs.key, 3)
        k_roll, k_upd = self._local_key(k_roll), self._local_key(k_upd)
        (env_state, obs, noise), traj = self.rollout(rs.learner, rs.env_state, rs.obs, k_roll, rs.noise)
        traj.pop("noise", None)  # a record for inspection; the learner does not read it
        learner, metrics = self.learn(rs.learner, traj, obs, k_upd, lr_scale)
        return RunnerState(learner=learner, env_state=env_state, obs=obs, key=key, update=rs.update + 1,
                           noise=noise), metrics

    def learn(self, lr: "Learner", traj: dict, obs: Observation, k_upd: Array,
              lr_scale: Array | float = 1.0) -> tuple["Learner", dict]:
        """The PPO update on one rollout's trajectory (`obs`: the observation after it, for
        the bootstrap): GAE, the normalisers, `epochs` passes of minibatch steps, and the
        rollout's metrics. Pure; `bench train` times it alone."""
        cfg = self.cfg
        last_value = self.value(lr, obs)
        done = traj["done"][..., None]
        cut_off = traj["truncated"][..., None] & ~traj["terminal"]
        if cfg.time_limit == "end":  # the time limit ends the episode: nothing to bootstrap
            cut_off = jnp.zeros_like(cut_off)
        adv, ret = gae(traj["reward"], traj["value"], last_value, traj["terminal"], cut_off,
                       done, traj["final_value"], cfg.gamma, cfg.gae_lambda)
        mask = traj["active"]

        # Normalisers move with the data, once per rollout, before the update that uses them.
        obs_stats = lr.obs_stats.update(traj["local"], mask, self._total)
        critic_stats = lr.critic_stats.update(traj["critic_in"], mask.any(-1) if self.per_world else mask, self._total)
        value_stats = lr.value_stats.update(ret[..., None], mask, self._total)

        # A sample is one drone's step, or with the per-world critic one world's step with all
        # its drones (the critic's input is the world's, not a drone's).
        lead = 2 if self.per_world else 3  # (rollout, world) or (rollout, world, drone)
        flat = lambda x: x.reshape((-1,) + x.shape[lead:])  # noqa: E731
        batch = {k: flat(traj[k]) for k in ("local", "critic_in", "z", "logp", "value")}
        batch.update(adv=flat(adv), ret=flat(ret), mask=flat(mask).astype(jnp.float32))
        m = batch["mask"]
        count = jnp.maximum(self._total(m.sum()), 1)
        a_mean = self._total(jnp.sum(batch["adv"] * m)) / count
        a_std = jnp.sqrt(self._total(jnp.sum(((batch["adv"] - a_mean) ** 2) * m)) / count)
        batch["adv"] = (batch["adv"] - a_mean) / (a_std + 1e-8)

        def loss_fn(params, mb):
            mean, log_std, _ = self.actor.apply(params.actor, actor_input(obs_stats, mb["local"], self.shared_rows))
            logp = gaussian_log_prob(mb["z"], mean, log_std)
            ratio = jnp.exp(logp - mb["logp"])
            surr = jnp.minimum(ratio * mb["adv"], jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * mb["adv"])
            v = self.critic.apply(params.critic, critic_stats(mb["critic_in"]))
            target = (mb["ret"] - value_stats.mean[0]) / jnp.sqrt(value_stats.var[0] + 1e-8)
            w = mb["mask"]
            n = jnp.maximum(w.sum(), 1.0)
            pg = -jnp.sum(surr * w) / n
            vf = jnp.sum(((v - target) ** 2) * w) / n
            ent = jnp.sum(entropy(log_std) * w) / n  # reported: the Gaussian's, as ever
            bonus = jnp.sum(squashed_entropy(mb["z"], mean, log_std) * w) / n if cfg.entropy else 0.0
            return pg + cfg.value_coef * vf - cfg.entropy * bonus, (pg, vf, ent)

        size = batch["mask"].shape[0]
        mb_size = size // cfg.minibatches

        def epoch(carry, key):
            params, opt_state = carry
            perm = jax.random.permutation(key, size)[: mb_size * cfg.minibatches].reshape(cfg.minibatches, mb_size)

            def minibatch(carry, idx):
                params, opt_state = carry
                mb = jax.tree.map(lambda x: x[idx], batch)
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
                grads = self._mean(grads)
                updates, opt_state = self.tx.update(grads, opt_state, params)
                updates = jax.tree.map(lambda u: u * lr_scale, updates)  # Adam: the same as a smaller lr
                return (optax.apply_updates(params, updates), opt_state), aux

            return jax.lax.scan(minibatch, (params, opt_state), perm)

        (params, opt_state), aux = jax.lax.scan(epoch, (lr.params, lr.opt_state), jax.random.split(k_upd, cfg.epochs))
        pg, vf, ent = (self._mean(x.mean()) for x in aux)

        t = self._total
        ended = traj["done"]
        n_ended = jnp.maximum(t(ended.sum()), 1)
        ep_success = jnp.all(traj["success"], -1)
        ep_collided = jnp.any(traj["collided"], -1)
        flown = jnp.maximum(t(mask.sum()), 1)
        touched = t(jnp.sum(traj["touched"] * ended[..., None]))
        touched = jnp.where(touched > 0, touched, jnp.nan)  # no landing: the means below are NaN
        metrics = {
            "reward": t(jnp.sum(traj["reward"] * mask)) / flown,
            "value_loss": vf, "policy_loss": pg, "entropy": ent,
            "episodes": t(ended.sum()).astype(jnp.float32),
            "success_rate": t(jnp.sum(ep_success * ended)) / n_ended,
            "collision_rate": t(jnp.sum(ep_collided * ended)) / n_ended,
            "intervention_rate": t(jnp.sum(traj["intervened"])) / flown,
            # Of the drones whose flight ended in this rollout, the share that landed.
            "drone_landing_rate": t(jnp.sum(traj["landed"])) / jnp.maximum(t(jnp.sum(traj["terminal"])), 1),
            # Mean touchdown error of the drones that landed in the episodes ended here; NaN if none.
            "precision_cm": 100 * t(jnp.sum(traj["error"] * ended[..., None])) / touched,
            "time_s": t(jnp.sum(traj["time"] * ended[..., None])) / touched,
        }
        metrics = {k: metrics[k].astype(jnp.float32) for k in METRICS}
        return Learner(params=params, opt_state=opt_state, obs_stats=obs_stats, critic_stats=critic_stats,
                       value_stats=value_stats), metrics
