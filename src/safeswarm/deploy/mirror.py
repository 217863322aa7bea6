"""Each drone's observation and filter input built from measured poses by the simulator's code.

The station keeps a one-world copy of the flight's scenario (`scenario_for`) and overwrites its
drones and pads with what motion capture says; the observation, the k nearest solids and drones
and the filter's limits then come from the same functions training used — nothing re-derived.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from safeswarm.env.landing_env import LandingEnv
from safeswarm.evaluation.runner import episode_keys


class Mirror:
    def __init__(self, scenario, safety):
        self.env = LandingEnv(scenario, 1, safety)
        self.n = scenario.n_drones
        self.start_episode(episode_keys(0, 0, 1))

    def start_episode(self, key) -> None:
        """The layout (obstacles, the crowd's start) of the episode with `key` (1,): a rehearsal
        of the evaluator's episodes flies each in turn on one compiled program."""
        self.s, _ = self.env.reset_from(key)

    @partial(jax.jit, static_argnums=0)
    def _perceive(self, s, pos, vel, quat, pad_pos, pad_vel, pad_acc, status):
        w = self.env.world
        f = lambda x: jnp.asarray(x, jnp.float32)[None]  # noqa: E731
        zero = jnp.zeros_like(f(pos))
        sim, ref = w.with_drones(s, f(pos), f(vel), f(quat), zero, jnp.concatenate([f(pos), f(vel)], -1))
        s = s.replace(sim=sim, ref=ref, pad_pos=f(pad_pos), pad_vel=f(pad_vel), pad_acc=f(pad_acc),
                      status=jnp.asarray(status)[None])
        obs, view = self.env.perceive(s)
        first = lambda x: x[0]  # noqa: E731
        return obs.local[0], jax.tree.map(first, view.solids), jax.tree.map(first, view.drones)

    def perceive(self, pos, vel, quat, pad_pos, pad_vel, pad_acc, status):
        """Observations (N, obs) and sensed solids/drones (numpy) for drones at pos/vel/quat
        (N, 3/3/4, quat xyzw) over pads at pad_pos (N, 3, top centre) moving at pad_vel with
        pad_acc; status (N,) FLYING etc."""
        return jax.device_get(self._perceive(self.s, pos, vel, quat, pad_pos, pad_vel, pad_acc,
                                             np.asarray(status, np.int32)))
