"""`safeswarm bench filter`: the safety filter's QP throughput, and what it costs the environment.

Two kinds of problems at one batch size: random ones (random unit rows, about a quarter of
them infeasible, so the fallback runs too) and the real ones that a batch of `static` worlds
poses at reset. Then the environment's step under the APF policy with the filter off and on,
in the same run, so the overhead is a ratio of two figures measured side by side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from safeswarm.bench.timing import seconds_per_call
from safeswarm.env.landing_env import LandingEnv
from safeswarm.policies.apf import apf_action
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.safety.qp import solve
from safeswarm.scenario.spec import Scenario


def random_problems(rng: np.random.Generator, n: int, m: int, speed: float = 1.0):
    """n random filter problems with m rows: (u_nom, a, b, valid, lo, hi) as float32 numpy."""
    a = rng.normal(size=(n, m, 3)).astype(np.float32)
    b = (rng.normal(size=(n, m)) * 0.5 - 0.3).astype(np.float32)
    u = rng.normal(size=(n, 3)).astype(np.float32)
    lo = np.full((n, 3), -speed, np.float32)
    valid = rng.random((n, m)) < 0.9
    return u, a, b, valid, lo, -lo


def _time(fn, args, seconds: float, thread: bool = False) -> float:
    return seconds_per_call(fn, tuple(args), seconds, thread=thread)


def bench_qp(batch: int, m: int, seconds: float, seed: int = 0) -> dict:
    args = [jnp.asarray(x) for x in random_problems(np.random.default_rng(seed), batch, m)]
    fn = jax.jit(lambda *x: solve(jnp, *x).u)
    grad = jax.jit(jax.grad(lambda u, *x: jnp.sum(solve(jnp, u, *x).u)))
    t = _time(fn, args, seconds)
    t_grad = _time(grad, args, seconds)
    return {"batch": batch, "rows": m, "forward_ms": t * 1e3, "qps": batch / t,
            "forward_backward_ms": t_grad * 1e3}


def bench_env_filter(sc: Scenario, n_worlds: int, seconds: float, cfg: SafetyConfig | None = None) -> dict:
    cfg = cfg or SafetyConfig()
    rates = {}
    for name, safety in (("off", None), ("on", cfg)):
        env = LandingEnv(sc, n_worlds, safety)
        s, obs = env.reset(jax.random.key(0))

        def step(s, obs, env=env):
            action = apf_action(obs.local, env.layout, sc.drones.radius, sc.max_speed)
            s, obs, *_ = env.step(s, action)
            return s, obs

        step = jax.jit(step)
        state = (s, obs)
        for _ in range(50):  # into the flight, where the filter has work to do
            state = step(*state)
        rates[name] = _time(step, state, seconds, thread=True)
    return {"worlds": n_worlds, "drones": sc.n_drones, "step_ms_off": rates["off"] * 1e3,
            "step_ms_on": rates["on"] * 1e3, "overhead": rates["on"] / rates["off"] - 1.0}
