"""LandingEnv: the multi-agent landing task over a batch of worlds, pure JAX, auto-resetting.

`step` returns, per world and drone, the local observation, the paper's reward and an `active`
flag (the drone was still flying before this step: learners mask the others out); per world, the
global state for a centralised critic, `terminated` (every drone landed or crashed) and
`truncated` (time limit). With auto-reset the returned observation already belongs to the next
episode, and `info.final` holds the finished episodes' metrics.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from safeswarm.env import filter_log
from safeswarm.env.metrics import EpisodeMetrics, episode_metrics
from safeswarm.env.observation import PAD_LEAD_S, ObsLayout, global_state, local_observation, measured
from safeswarm.env.reward import RewardTerms, reward_terms
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.safety.filter import Filtered, Limits, Sensed, filter_step
from safeswarm.safety.sensing import declared, misplaced, queued_motion, sense
from safeswarm.scenario.spec import Scenario
from safeswarm.world.world import CRASHED, FLYING, LANDED, Geometry, World, WorldState, select_worlds


@struct.dataclass
class Observation:
    local: Array  # (B, N, obs_size)
    state: Array  # (B, G) global state
    active: Array  # (B, N) drone still flying


@struct.dataclass
class StepInfo:
    terms: RewardTerms  # (B, N) each reward term
    terminated: Array  # (B,)
    truncated: Array  # (B,)
    final: EpisodeMetrics  # metrics of the episode that ended in each world (valid where done)
    filtered: Filtered  # (B, N) what the safety filter did to the policy's command this step
    agent_done: Array  # (B, N) the drone landed or crashed in this step (its episode ended)
    agent_landed: Array  # (B, N) the drone landed in this step
    final_obs: Observation  # with `final_obs=True`: the observation of the state each world ended
    # in (valid where done), for bootstrapping a value at truncation, since `obs` already belongs
    # to the next episode; otherwise `obs` itself (learners need it, evaluation does not)


class FilterView(NamedTuple):
    """What each drone's safety filter plans from: its position and reference velocity, and its
    k nearest solids and drones — as sensed, with the scenario's declared noise, and as they
    will be when a command sent now takes effect, after the declared latency."""

    pos: Array  # (B, N, 3)
    u_ref: Array  # (B, N, 3)
    solids: Sensed
    drones: Sensed


class LandingEnv:
    """`safety`: the CBF filter between the policy's command and the drones, or None for none.
    Its margin is widened for the scenario's declared sensing noise (`safety.sensing.declared`)."""

    def __init__(self, scenario: Scenario, n_worlds: int, safety: SafetyConfig | None = None,
                 final_obs: bool = False):
        self.scenario = scenario
        self.final_obs = final_obs
        self.n_worlds = n_worlds
        self.n_agents = scenario.n_drones
        if safety is not None:
            safety.validate()
            safety = declared(safety, scenario.sensing)
        self.safety = safety
        self.limits = Limits.of(scenario)
        self.world = World(scenario, n_worlds, log_size=filter_log.SIZE)
        self.layout = ObsLayout(scenario.sensing.k_obstacles, scenario.sensing.k_drones)
        self.obs_size = self.layout.size
        sc = scenario
        self.state_size = (15 * sc.n_drones + 4 * sc.obstacles.cylinders + 5 * sc.obstacles.boxes
                           + 4 * sc.pedestrians.count)

    def _target(self, s: WorldState) -> Array:
        return s.pad_pos + jnp.array([0.0, 0.0, self.scenario.drones.height / 2])

    def observe(self, s: WorldState, g: Geometry, active: Array) -> Observation:
        w = self.world
        pos, vel = w.drone_pos(s), w.drone_vel(s)
        local = local_observation(self.layout, pos, vel, w.drone_quat(s), self._target(s),
                                  s.pad_vel + PAD_LEAD_S * s.pad_acc, g)
        sensing = self.scenario.sensing
        if sensing.noise > 0:
            # A stream of its own per world, so noise never correlates with the world's dynamics.
            draw = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 1), local.shape[1:]))
            noise = s.layout.noise[:, None, None] if sensing.varied_noise else sensing.noise
            local = local + noise * draw(s.key) * measured(local)
        state = global_state(pos, vel, s.pad_pos, s.pad_vel, s.status, s.layout.cyl, s.layout.box,
                             s.crowd.pos, s.crowd.vel)
        return Observation(local=local, state=state, active=active)

    @partial(jax.jit, static_argnums=0)
    def reset(self, key: Array) -> tuple[WorldState, Observation]:
        s = self.world.reset(key)
        return s, self.observe(s, self.world.geometry(s), s.status == FLYING)

    @partial(jax.jit, static_argnums=0)
    def reset_from(self, keys: Array) -> tuple[WorldState, Observation]:
        s = self.world.reset_from(keys)
        return s, self.observe(s, self.world.geometry(s), s.status == FLYING)

    def perceive(self, s: WorldState) -> tuple[Observation, FilterView]:
        """What each drone observes and what its filter plans from: for engines and ground
        stations that run the policy and the filter themselves."""
        g = self.world.geometry(s)
        return self.observe(s, g, s.status == FLYING), self.filter_view(s, g)

    def filter_view(self, s: WorldState, g: Geometry) -> FilterView:
        sc, cfg = self.scenario, self.safety or SafetyConfig()
        pos, u_ref = self.world.drone_pos(s), self.world.ref_vel(s)
        sensing = sc.sensing
        if sensing.latency and cfg.predict_latency:
            # Planned for when the command takes effect: after the queued commands have been
            # flown (each drone's own latency l: only its last l are still to be).
            if sensing.varied_latency:
                lat = s.layout.latency  # (B, N)
                pending = jnp.arange(sensing.latency)[None, :, None] >= (sensing.latency - lat)[:, None, :]
            else:
                lat, pending = jnp.full(pos.shape[:2], sensing.latency), None
            shift, u_ref = queued_motion(u_ref, s.queue, sc.dt, pending)
            g = self.world.geometry(s, shift, lat * sc.dt)
            pos = pos + shift
        solids, drones = sense(self.world, s, g, sc.sensing.k_obstacles, sc.sensing.k_drones, cfg.margin)
        if sensing.noise > 0:
            # The observation's own stream, folded differently: the filter's errors are its own.
            def draw(k):
                own, others = jax.random.split(jax.random.fold_in(k, 2))
                return (jax.random.normal(own, pos.shape[1:]),
                        jax.random.normal(others, drones.vec.shape[1:]))

            own, others = jax.vmap(draw)(s.key)
            if sensing.varied_noise:
                own, others = s.layout.noise[:, None, None] * own, s.layout.noise[:, None, None, None] * others
            else:
                own, others = sensing.noise * own, sensing.noise * others
            solids, drones = misplaced(solids, drones, own, others)
            pos = pos + own
        return FilterView(pos, u_ref, solids, drones)

    def _filter(self, s: WorldState, action: Array, alpha: Array | None) -> Filtered:
        if self.safety is None:
            zero = jnp.zeros(action.shape[:-1])
            return Filtered(u=action, changed=zero > 0, correction=zero, infeasible=zero > 0, slack=zero,
                            slack_event=zero > 0)
        sc = self.scenario
        v = self.filter_view(s, self.world.geometry(s))
        return filter_step(jnp, self.safety, self.limits, v.pos, action, v.solids, v.drones,
                           step=s.step[:, None], policy_hz=sc.policy_hz, u_ref=v.u_ref, alpha=alpha,
                           pad=s.pad_pos, pad_vel=s.pad_vel, flying=s.status == FLYING)

    def _step(self, s: WorldState, action: Array, alpha: Array | None):
        filtered = self._filter(s, action, alpha)
        s_next, g = self.world.step(s, filtered.u)
        return self.account(s, s_next, g, filtered)

    def account(self, before: WorldState, s: WorldState, g: Geometry, filtered: Filtered):
        """Reward, filter log and episode end of the step from `before` to `s` (whichever
        engine flew it)."""
        sc = self.scenario
        flying_before = before.status == FLYING
        rel_before = self.world.drone_pos(before) - self._target(before)
        pos, vel = self.world.drone_pos(s), self.world.drone_vel(s)
        target = self._target(s)
        below = (pos[..., 2] < target[..., 2]) & (s.status == FLYING)
        crashed = flying_before & (s.status == CRASHED)
        terms = reward_terms(sc.reward, pos - target, vel, g.obstacle_vec, g.obstacle_valid, below,
                             crashed, flying_before & (s.status == LANDED), flying_before,
                             rel_pad_before=rel_before, touchdown_error=s.touchdown_error)
        log = filter_log.update(s.log, flying_before, filtered.changed, filtered.correction, filtered.slack_event,
                                crashed, s.step, sc.policy_hz)
        s = s.replace(log=log)
        terminated = jnp.all(s.status != FLYING, axis=-1)
        truncated = (s.step >= sc.max_steps) & ~terminated
        return s, g, terms, terminated, truncated, filtered, flying_before & (s.status == LANDED)

    @partial(jax.jit, static_argnums=0)
    def step(self, s: WorldState, action: Array, alpha: Array | None = None
             ) -> tuple[WorldState, Observation, Array, Array, StepInfo]:
        """One policy step with auto-reset; returns (state, obs, reward, done, info).

        action (B, N, 3): velocity commands (m/s); alpha (B, N, 3): class-K gains per constraint
        kind for the safety filter (BarrierNet), or None for the configured ones.
        """
        flying_before = s.status == FLYING
        s, g, terms, terminated, truncated, filtered, landed = self._step(s, action, alpha)
        done = terminated | truncated
        final = episode_metrics(s, self.scenario.policy_hz, self.scenario.pads.radius)
        active = s.status == FLYING
        final_obs = self.observe(s, g, active) if self.final_obs else None
        s_next = self.world.reset_where(s, done)
        g = select_worlds(done, self.world.geometry(s_next), g)
        obs = self.observe(s_next, g, jnp.where(done[:, None], s_next.status == FLYING, active))
        info = StepInfo(terms=terms, terminated=terminated, truncated=truncated, final=final, filtered=filtered,
                        agent_done=flying_before & ~active, agent_landed=landed, final_obs=obs if final_obs is None else final_obs)
        return s_next, obs, terms.total(), done, info

    @partial(jax.jit, static_argnums=0)
    def step_once(self, s: WorldState, action: Array, alpha: Array | None = None
                  ) -> tuple[WorldState, Observation, Array, Array, StepInfo]:
        """One policy step without reset: a finished world stays as it ended (for evaluation)."""
        flying_before = s.status == FLYING
        s, g, terms, terminated, truncated, filtered, landed = self._step(s, action, alpha)
        final = episode_metrics(s, self.scenario.policy_hz, self.scenario.pads.radius)
        obs = self.observe(s, g, s.status == FLYING)
        info = StepInfo(terms=terms, terminated=terminated, truncated=truncated, final=final, filtered=filtered,
                        agent_done=flying_before & ~obs.active, agent_landed=landed, final_obs=obs)
        return s, obs, terms.total(), terminated | truncated, info
