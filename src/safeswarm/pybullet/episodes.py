"""Whole episodes flown in PyBullet, with the JAX world keeping the book.

Each policy step: the JAX world (one world, jitted) gives each drone its observation and what
its filter senses; the policy runs in numpy and the safety filter is its numpy twin; the JAX
world applies the action latency; PyBullet flies the physics steps under crazyflow's onboard
chain, moving pads and pedestrians along; then the JAX world takes the drones' new states and
PyBullet's contacts and applies the task's rules (landing, crashes, pinning, metrics) exactly as
for its own engine. An episode index and seed give the same episode as `safeswarm eval`'s.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.spatial.transform import Rotation

from safeswarm.env.landing_env import LandingEnv
from safeswarm.env.metrics import EpisodeMetrics, episode_metrics
from safeswarm.errors import SafeSwarmError
from safeswarm.evaluation.runner import episode_keys
from safeswarm.pybullet.control import SwarmControl, Wrench
from safeswarm.pybullet.engine import Scene, Touched, connect
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.safety.filter import Filtered, Sensed, filter_velocity
from safeswarm.world.world import FLYING, Contacts


def engine_policy(name: str, env: LandingEnv):
    """A policy for one world as numpy: act(step_key, obs (N, obs)) -> (velocity (N, 3), gain logits or None).
    Learned policies run their arrays in numpy; the built-in APF is the JAX baseline's own code."""
    sc = env.scenario
    if name == "apf":
        from safeswarm.policies.apf import apf_action

        fn = jax.jit(lambda obs: apf_action(obs, env.layout, sc.drones.radius, sc.max_speed))
        return lambda rng, obs: (np.asarray(fn(obs)), None)
    if name == "hover":
        return lambda rng, obs: (np.zeros(obs.shape[:-1] + (3,)), None)
    if name == "random":
        return lambda rng, obs: (rng.uniform(-sc.max_speed, sc.max_speed, obs.shape[:-1] + (3,)), None)
    from pathlib import Path

    from safeswarm.policies.pretrained import PREFIX, policy_folder

    if name.startswith(PREFIX) or "/" in name or Path(name).is_dir():
        from safeswarm.policies.learned import numpy_policy

        act = numpy_policy(policy_folder(name), env)
        return lambda rng, obs: act(obs)
    raise SafeSwarmError(f"--policy {name!r}: unknown policy; known: apf, random, hover, pretrained:NAME, or a run folder")


class PybulletEpisodes:
    """Flies episodes of `scenario` in PyBullet, one at a time, in one PyBullet client."""

    def __init__(self, scenario, policy: str, safety: SafetyConfig | None, gui: bool = False):
        self.sc = scenario
        self.env = LandingEnv(scenario, 1, safety)
        self.world = self.env.world
        self.safety = safety
        self.policy_name = policy
        self.policy = engine_policy(policy, self.env)
        self.control = SwarmControl(self.world.models, scenario.drones.dynamics, scenario.physics_hz)
        self.client = connect(gui)

    # -- the JAX world's parts of a step (one world) -----------------------------------------
    @partial(jax.jit, static_argnums=0)
    def _perceive(self, s):
        w = self.world
        obs, solids, drones = self.env.perceive(s)
        first = lambda x: x[0]  # noqa: E731
        return (obs.local[0], jax.tree.map(first, solids), jax.tree.map(first, drones), w.drone_pos(s)[0],
                w.ref_vel(s)[0], s.pad_pos[0], s.pad_vel[0], s.crowd.pos[0], s.crowd.vel[0], s.status[0])

    @partial(jax.jit, static_argnums=0)
    def _begin(self, s, u):
        cmd, s = self.world.command(s, u[None].astype(jnp.float32))
        return cmd[0], s

    @partial(jax.jit, static_argnums=0)
    def _finish(self, before, s, pos, quat, vel, ang_vel_world, ref, touched, changed, correction, slack_event):
        w = self.world
        f32 = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
        quat = f32(quat)
        ang_vel = Rotation.from_quat(quat).inv().apply(f32(ang_vel_world))  # crazyflow keeps body rates
        sims, refs = w.with_drones(s, f32(pos), f32(vel), quat, ang_vel, f32(ref))
        s, g = w.settle(s, sims, refs, Contacts(*(jnp.asarray(t)[None] for t in touched)))
        zero = jnp.zeros_like(correction)[None]
        filtered = Filtered(u=zero, changed=jnp.asarray(changed)[None], correction=f32(correction),
                            infeasible=zero > 0, slack=zero, slack_event=jnp.asarray(slack_event)[None])
        s, g, _, terminated, truncated, _, _ = self.env.account(before, s, g, filtered)
        return s, (terminated | truncated)[0], w.drone_vel(s)[0], self._perceive(s)

    def _filter(self, u, alpha, solids, drones, pos, u_ref, pad):
        n = u.shape[0]
        if self.safety is None:
            return u, np.zeros(n, bool), np.zeros(n), np.zeros(n, bool)
        np_sensed = lambda x: Sensed(*(np.asarray(v) for v in x))  # noqa: E731
        if alpha is not None:
            from safeswarm.safety.barriers import alpha_from_logits

            alpha = alpha_from_logits(np, self.safety, alpha)
        f = filter_velocity(np, self.safety, self.env.limits, np.asarray(pos), u.astype(np.float32),
                            np_sensed(solids), np_sensed(drones), u_ref=np.asarray(u_ref), alpha=alpha,
                            pad=np.asarray(pad))
        return f.u, f.changed, f.correction, f.slack_event

    # -- episodes ----------------------------------------------------------------------------
    def episode(self, index: int, seed: int, trace: list | None = None) -> EpisodeMetrics:
        """Episode `index` of evaluation seed `seed`; its metrics (one world). With `trace`, each
        step's (drone positions, status, pad positions, pedestrian positions) is appended."""
        sc, w = self.sc, self.world
        s, _ = self.env.reset_from(episode_keys(seed, index, 1))
        rng = np.random.default_rng([seed, index])
        perceived = jax.device_get(self._perceive(s))
        _, _, _, pos, _, pad_pos, _, crowd_pos, _, status = perceived
        masses = np.asarray(w.masses(s))[0]
        scene = Scene(self.client, sc, w.models, jax.tree.map(lambda x: np.asarray(x)[0], s.layout),
                      np.asarray(pad_pos), np.asarray(crowd_pos), np.asarray(pos), masses)
        cs = self.control.initial(np.asarray(pos), masses)
        rotor_pos = self.control.rotor_pos
        sub_dt = 1.0 / sc.physics_hz
        if trace is not None:
            trace.append((np.asarray(pos), np.asarray(status), np.asarray(pad_pos), np.asarray(crowd_pos)))
        for _ in range(sc.max_steps):
            obs, solids, drones, pos, u_ref, pad_pos, pad_vel, crowd_pos, crowd_vel, status = perceived
            u, alpha = self.policy(rng, np.asarray(obs))
            u, changed, correction, slack_event = self._filter(u, alpha, solids, drones, pos, u_ref, pad_pos)
            flying = np.asarray(status) == FLYING
            if sc.sensing.action_latency:
                cmd, s1 = self._begin(s, np.asarray(u))
                cmd = np.asarray(cmd)
            else:  # `World.command` without a queue, here instead of a call into JAX
                cmd, s1 = np.where(flying[:, None], np.clip(u, -sc.max_speed, sc.max_speed), 0.0), s
            touched = Touched.none(w.n)
            moving = bool(np.any(pad_vel)) or len(crowd_pos) > 0
            for k in range(sc.substeps):
                if moving and k:  # pads and pedestrians along their motion within the step
                    scene.place(pad_pos + k * sub_dt * pad_vel, crowd_pos + k * sub_dt * crowd_vel)
                state = scene.state()
                cs, wrench = self.control.step(cs, *state, cmd)
                touched = touched | scene.fly(flying, rotor_pos, Wrench.unpack(wrench), state[0])
            state = scene.state()
            s, done, frozen_vel, perceived = self._finish(
                s, s1, *state, cs.ref, tuple(touched), changed, correction, slack_event)
            done, frozen_vel, perceived = jax.device_get((done, frozen_vel, perceived))
            new_status = perceived[9]
            scene.hold(new_status != FLYING, perceived[3], frozen_vel)
            if moving:
                scene.place(perceived[5], perceived[7])
            if trace is not None:
                trace.append((perceived[3], new_status, perceived[5], perceived[7]))
            if bool(done):
                break
        return jax.tree.map(lambda x: np.asarray(x)[0], episode_metrics(s, sc.policy_hz, sc.pads.radius))

    def run(self, start: int, count: int, seed: int, progress=None) -> dict[str, np.ndarray]:
        """Metrics of episodes start .. start+count−1, as `evaluation.runner.run_episodes` gives them."""
        rows = []
        for i in range(start, start + count):
            rows.append(self.episode(i, seed))
            if progress is not None:
                progress(1)
        return {f: np.stack([getattr(r, f) for r in rows]) for f in EpisodeMetrics.__dataclass_fields__}

    def close(self):
        import pybullet as p

        if p.isConnected(self.client):
            p.disconnect(self.client)


def record_pybullet(runner: PybulletEpisodes, episodes: int, seed: int, meta: dict | None = None):
    """Episodes 0 .. episodes−1 of `seed` flown in PyBullet, as an `evaluation.record.Recording`."""
    from safeswarm.evaluation.record import Recording, recording_meta

    sc = runner.sc
    traces, metrics, layouts = [], [], []
    for e in range(episodes):
        trace: list = []
        metrics.append(runner.episode(e, seed, trace))
        traces.append(trace)
        s, _ = runner.env.reset_from(episode_keys(seed, e, 1))
        layouts.append((np.asarray(s.layout.cyl)[0], np.asarray(s.layout.box)[0]))
    frames = max(len(t) for t in traces)

    def stack(i):  # episodes shorter than the longest repeat their last frame
        return np.stack([np.stack([t[min(k, len(t) - 1)][i] for k in range(frames)]) for t in traces])

    return Recording(drone_pos=stack(0), status=stack(1), pad_pos=stack(2), ped_pos=stack(3),
                     cyl=np.stack([c for c, _ in layouts]), box=np.stack([b for _, b in layouts]),
                     steps=np.array([len(t) - 1 for t in traces]),
                     touchdown_error=np.stack([np.where(m.landed, m.error, np.nan) for m in metrics]),
                     meta=recording_meta(sc, seed, {"backend": "pybullet", **(meta or {})}))
