"""`safeswarm bench env`: drone control-steps per second of the full environment beside
crazyflow alone stepping the same drones at the same rates, in the same run."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp

from safeswarm.bench.timing import seconds_per_call
from safeswarm.env.landing_env import LandingEnv
from safeswarm.scenario.spec import Scenario
from safeswarm.world.drones import make_sim


def _rate(step, state, n_drones: int, n_worlds: int, seconds: float) -> float:
    per_call = seconds_per_call(lambda st: (step(st),), (state,), seconds, thread=True, sync_every=5)
    return n_worlds * n_drones / per_call


def with_drones(sc: Scenario, n: int) -> Scenario:
    models = sc.drones.models if len(sc.drones.models) == 1 else (sc.drones.models * n)[:n]
    return replace(sc, drones=replace(sc.drones, count=n, models=models, starts=()),
                   pads=replace(sc.pads, positions=()))


def bench_env(sc: Scenario, n_worlds: int, n_drones: int, seconds: float = 3.0) -> dict:
    sc = with_drones(sc, n_drones)
    env = LandingEnv(sc, n_worlds)
    s, _ = env.reset(jax.random.key(0))
    action = jnp.zeros((n_worlds, n_drones, 3))
    env_rate = _rate(lambda st: env.step(st, action)[0], s, n_drones, n_worlds, seconds)

    sim = make_sim(sc.drones.model_of(0), sc.drones.dynamics, n_worlds, n_drones, sc.physics_hz)
    cmd = jnp.zeros((n_worlds, n_drones, 16)).at[..., 2].set(1.0).at[..., 12].set(1.0)
    sim.state_control(cmd)
    raw = sim._step
    raw_rate = _rate(lambda d: raw(d, n_steps=sc.substeps), sim.data, n_drones, n_worlds, seconds)
    return {"worlds": n_worlds, "drones": n_drones, "env_steps_per_s": env_rate,
            "crazyflow_steps_per_s": raw_rate, "ratio": env_rate / raw_rate}
