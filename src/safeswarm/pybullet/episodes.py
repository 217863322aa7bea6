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
from safeswarm.policies import resolve_numpy
from safeswarm.pybullet.control import SwarmControl, wrench_rows
from safeswarm.pybullet.engine import Scene, Touched, connect
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.safety.filter import Filtered, Sensed, filter_step
from safeswarm.world.world import FLYING, Contacts, select_worlds

LOCKSTEP = 32
"""Episodes a runner flies side by side by default. Each has its own PyBullet client; the JAX
parts of a step (the onboard chain at every physics step, the world's bookkeeping) run once for
all of them: alone, an episode spent most of its time in those calls, and a call for 32
episodes' drones costs little more than for one's (`safeswarm bench pybullet --lockstep 1 8 32`)."""
CHUNK = 32
"""Episodes a runner schedules together (or its lockstep width, if wider): a place whose episode
ends takes the chunk's next one, so narrower lockstep keeps its places busy. Chunks are also what
Ray workers are handed, so more chunks than workers spread the work evenly."""


class PybulletEpisodes:
    """Flies episodes of `scenario` in PyBullet, `lockstep` at a time (one PyBullet client each).

    Episodes are flown in aligned chunks — `start`, `start + chunk`, ... — each with the same
    schedule of places, so an episode's metrics depend only on its index, its seed and the
    lockstep width: any split of the chunks over processes (`parallel.RayPool`) gives exactly
    one process's metrics.
    """

    def __init__(self, scenario, policy: str, safety: SafetyConfig | None, gui: bool = False,
                 lockstep: int = LOCKSTEP):
        if lockstep < 1:
            raise SafeSwarmError(f"lockstep: must be >= 1 (got {lockstep})")
        on = scenario.aerodynamics
        if on.ground_effect or on.downwash:
            raise SafeSwarmError(f"scenario {scenario.name}: aerodynamics (ground effect, downwash) are the fast "
                                 "simulator's; the PyBullet engine does not model them (use --backend jax)")
        self.sc = scenario
        self.width = 1 if gui else lockstep  # the viewer shows one client
        self.chunk = max(CHUNK, self.width)
        self.env = LandingEnv(scenario, self.width, safety)
        self.world = self.env.world
        self.policy_name = policy
        self.policy = None if policy is None else resolve_numpy(policy, self.env)  # None: physics only
        self.control = SwarmControl(list(self.world.models) * self.width, scenario.drones.dynamics,
                                    scenario.physics_hz)
        self.clients = [connect(gui)] + [connect(False) for _ in range(self.width - 1)]

    @property
    def warm_up_episodes(self) -> int:
        """Episodes whose flight compiles every path a run takes: the first start, and where a
        chunk holds more episodes than places, a refill."""
        return self.width + 1 if self.width < self.chunk else 1

    # -- the JAX world's parts of a step (every place at once) ---------------------------------
    @partial(jax.jit, static_argnums=0)
    def _perceive(self, s):
        w = self.world
        obs, view = self.env.perceive(s)
        # The drones' true positions fourth, the filter's (as sensed, latency ahead) last.
        return (obs.local, view.solids, view.drones, w.drone_pos(s), view.u_ref, s.pad_pos, s.pad_vel, s.crowd.pos,
                s.crowd.vel, s.status, s.step, view.pos)

    @partial(jax.jit, static_argnums=0)
    def _start(self, s, keys, starting):
        """Fresh episodes from `keys` in the places `starting` (E,); the others as they are."""
        fresh, _ = self.env.reset_from(keys)
        s = fresh if s is None else select_worlds(starting, fresh, s)
        return s, self.world.masses(s), self._perceive(s)

    @partial(jax.jit, static_argnums=0)
    def _begin(self, s, u):
        return self.world.command(s, u.astype(jnp.float32))

    @partial(jax.jit, static_argnums=0)
    def _finish(self, before, s, active, pos, quat, vel, ang_vel_world, ref, touched, changed, correction,
                slack_event):
        """The step's bookkeeping, and every episode's metrics as they stand after it (an
        episode's own are kept from the step it ends; episodes already over step on unused)."""
        w = self.world
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        quat = f32(quat)
        ang_vel = Rotation.from_quat(quat).inv().apply(f32(ang_vel_world))  # crazyflow keeps body rates
        sim, ref = w.with_drones(s, f32(pos), f32(vel), quat, ang_vel, f32(ref))
        s, g = w.settle(s, sim, ref, Contacts(*(jnp.asarray(t) for t in touched)))
        zero = jnp.zeros_like(correction)
        filtered = Filtered(u=zero, changed=jnp.asarray(changed), correction=f32(correction),
                            infeasible=zero > 0, slack=zero, slack_event=jnp.asarray(slack_event))
        s, g, _, terminated, truncated, _, _ = self.env.account(before, s, g, filtered)
        metrics = episode_metrics(s, self.sc.policy_hz, self.sc.pads.radius)
        return s, (terminated | truncated) & active, metrics, w.drone_vel(s), self._perceive(s)

    def _filter(self, u, alpha, solids, drones, pos, u_ref, pad, pad_vel, step):
        shape = u.shape[:-1]
        if self.env.safety is None:  # the env's: its margin widened for the declared sensing
            return u, np.zeros(shape, bool), np.zeros(shape), np.zeros(shape, bool)
        np_sensed = lambda x: Sensed(*(np.asarray(v) for v in x))  # noqa: E731
        f = filter_step(np, self.env.safety, self.env.limits, np.asarray(pos), u.astype(np.float32),
                        np_sensed(solids), np_sensed(drones), step=np.asarray(step)[:, None],
                        policy_hz=self.sc.policy_hz, u_ref=np.asarray(u_ref), alpha=alpha, pad=np.asarray(pad),
                        pad_vel=np.asarray(pad_vel))
        return f.u, f.changed, f.correction, f.slack_event

    # -- episodes ----------------------------------------------------------------------------
    def episode(self, index: int, seed: int, trace: list | None = None) -> EpisodeMetrics:
        """Episode `index` of evaluation seed `seed`, flown on its own."""
        return self.episodes(index, 1, seed, None if trace is None else [trace])[0]

    def episodes(self, start: int, count: int, seed: int, traces: list[list] | None = None) -> list[EpisodeMetrics]:
        """Episodes start .. start+count−1 of evaluation seed `seed`, `lockstep` side by side,
        each place taking the next episode when its own ends; their metrics. With `traces` (one
        list per episode), each step's (drone positions, status, pad positions, pedestrian
        positions) is appended while the episode lasts."""
        sc, w, E, n = self.sc, self.world, self.width, self.world.n
        keys = episode_keys(seed, start, count)
        upcoming = iter(range(count))  # offsets of the episodes not yet started
        place = np.full(E, -1)  # the offset of the episode each place flies; -1: none
        final: dict[int, EpisodeMetrics] = {}
        scenes: list[Scene | None] = [None] * E
        rngs: list = [None] * E
        state = np.zeros((E * n, 13))  # every drone's PyBullet state: the onboard chain's one input
        rotor_pos = self.control.rotor_pos.reshape(E, n, 4, 3).tolist()
        sub_dt = 1.0 / sc.physics_hz
        s = cs = None

        def start_next(places):
            """The next episodes in `places`: the JAX world reset there, a fresh PyBullet scene,
            the onboard chain at rest at the start poses."""
            nonlocal s, cs
            for e in places:
                place[e] = next(upcoming, -1)
            starting = np.zeros(E, bool)
            starting[[e for e in places if place[e] >= 0]] = True
            if not starting.any():
                return None
            s, masses, perceived = self._start(s, keys[np.maximum(place, 0)], jnp.asarray(starting))
            perceived, masses = jax.device_get((perceived, masses))
            _, _, _, pos, _, pad_pos, _, crowd_pos, _, status, _, _ = perceived
            layouts = jax.tree.map(np.asarray, s.layout)
            for e in np.flatnonzero(starting):
                scenes[e] = Scene(self.clients[e], sc, w.models, jax.tree.map(lambda x, e=e: x[e], layouts), pad_pos[e],
                                  crowd_pos[e], pos[e], masses[e])
                scenes[e].state(state[e * n:(e + 1) * n])
                rngs[e] = np.random.default_rng([seed, start + int(place[e])])
                if traces is not None:
                    traces[place[e]].append((pos[e], status[e], pad_pos[e], crowd_pos[e]))
            fresh = self.control.initial(pos.reshape(E * n, 3), masses.reshape(E * n))
            mask = jnp.asarray(np.repeat(starting, n))[:, None]
            cs = fresh if cs is None else jax.tree.map(lambda a, b: jnp.where(mask, a, b), fresh, cs)
            return perceived

        perceived = start_next(range(E))
        for _ in range(count * sc.max_steps):  # each episode ends by its time limit
            active = place >= 0
            if not active.any():
                break
            obs, solids, drones, _, u_ref, pad_pos, pad_vel, crowd_pos, crowd_vel, status, step, sensed_pos = perceived
            # Pads may move in one episode and stand in the next: decided at every step.
            moving = bool(np.any(pad_vel)) or crowd_pos.shape[1] > 0
            u, alpha = self.policy(rngs, np.asarray(obs))
            u = np.broadcast_to(np.asarray(u, np.float64), obs.shape[:-1] + (3,))
            u, changed, correction, slack_event = self._filter(u, alpha, solids, drones, sensed_pos, u_ref, pad_pos,
                                                               pad_vel, step)
            flying = (np.asarray(status) == FLYING) & active[:, None]
            if sc.sensing.latency:
                cmd, s1 = self._begin(s, np.asarray(u))
                cmd = np.asarray(cmd)
            else:  # `World.command` without a queue, here instead of a call into JAX
                cmd, s1 = np.where(flying[..., None], np.clip(u, -sc.max_speed, sc.max_speed), 0.0), s
            cmd = cmd.reshape(E * n, 3)
            touched = [Touched.none(n) for _ in range(E)]
            live = np.flatnonzero(active).tolist()
            flying_idx = [np.flatnonzero(flying[e]).tolist() for e in range(E)]
            for k in range(sc.substeps):
                for e in live:
                    if moving and k:  # pads and pedestrians along their motion within the step
                        scenes[e].place(pad_pos[e] + k * sub_dt * pad_vel[e], crowd_pos[e] + k * sub_dt * crowd_vel[e])
                    scenes[e].state(state[e * n:(e + 1) * n])
                # Places without an episode keep their last state: their physics no longer steps.
                cs, packed = self.control.step(cs, state[:, :3], state[:, 3:7], state[:, 7:10], state[:, 10:], cmd)
                wrench = wrench_rows(packed)
                where = state[:, :3].tolist()
                for e in live:
                    part = slice(e * n, (e + 1) * n)
                    scenes[e].fly(flying_idx[e], rotor_pos[e], wrench[part], where[part], touched[e])
            for e in live:
                scenes[e].state(state[e * n:(e + 1) * n])
            pos, quat, vel, ang = (state[:, a:b].reshape(E, n, b - a) for a, b in ((0, 3), (3, 7), (7, 10), (10, 13)))
            touched_kinds = tuple(np.stack(k) for k in zip(*touched))
            s, done, metrics, frozen_vel, perceived = self._finish(
                s, s1, jnp.asarray(active), pos, quat, vel, ang, cs.ref.reshape(E, n, 6), touched_kinds, changed,
                correction, slack_event)
            done, metrics, frozen_vel, perceived = jax.device_get((done, metrics, frozen_vel, perceived))
            new_status = perceived[9]
            for e in live:
                if traces is not None:
                    traces[place[e]].append((perceived[3][e], new_status[e], perceived[5][e], perceived[7][e]))
                if done[e]:
                    final[int(place[e])] = jax.tree.map(lambda x, e=e: np.asarray(x[e]), metrics)
                    continue
                scenes[e].hold(new_status[e] != FLYING, perceived[3][e], frozen_vel[e])
                if moving:
                    scenes[e].place(perceived[5][e], perceived[7][e])
            ended = np.flatnonzero(done).tolist()
            if ended:
                perceived = start_next(ended) or perceived
        return [final[i] for i in range(count)]

    def run(self, start: int, count: int, seed: int, progress=None) -> dict[str, np.ndarray]:
        """Metrics of episodes start .. start+count−1, as `evaluation.runner.run_episodes` gives them."""
        rows = []
        for g in range(start, start + count, self.chunk):
            group = self.episodes(g, min(self.chunk, start + count - g), seed)
            rows += group
            if progress is not None:
                progress(len(group))
        return {f: np.stack([getattr(r, f) for r in rows]) for f in EpisodeMetrics.__dataclass_fields__}

    def close(self):
        import pybullet as p

        for c in self.clients:
            if p.isConnected(c):
                p.disconnect(c)


def record_pybullet(runner: PybulletEpisodes, episodes: int, seed: int, meta: dict | None = None):
    """Episodes 0 .. episodes−1 of `seed` flown in PyBullet, as an `evaluation.record.Recording`."""
    from safeswarm.evaluation.record import Recording, recording_meta

    sc = runner.sc
    traces: list[list] = [[] for _ in range(episodes)]
    metrics: list = []
    layouts: list = []
    for g in range(0, episodes, runner.chunk):
        count = min(runner.chunk, episodes - g)
        metrics += runner.episodes(g, count, seed, traces[g:g + count])
    for g in range(0, episodes, runner.width):  # the layouts, as the world draws them from the episodes' keys
        s, _ = runner.env.reset_from(episode_keys(seed, g, runner.width))
        layouts += list(zip(np.asarray(s.layout.cyl), np.asarray(s.layout.box)))[:episodes - g]
    frames = max(len(t) for t in traces)

    def stack(i):  # episodes shorter than the longest repeat their last frame
        return np.stack([np.stack([t[min(k, len(t) - 1)][i] for k in range(frames)]) for t in traces])

    return Recording(drone_pos=stack(0), status=stack(1), pad_pos=stack(2), ped_pos=stack(3),
                     cyl=np.stack([c for c, _ in layouts]), box=np.stack([b for _, b in layouts]),
                     steps=np.array([len(t) - 1 for t in traces]),
                     touchdown_error=np.stack([np.where(m.landed, m.error, np.nan) for m in metrics]),
                     meta=recording_meta(sc, seed, {"backend": "pybullet", **(meta or {})}))
