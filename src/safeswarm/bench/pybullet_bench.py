"""`safeswarm bench pybullet`: drone control-steps per second of the PyBullet backend (1 and N
drones, episodes one at a time and in lockstep, 1 and W Ray workers) beside the fast simulator
evaluating the same scenario, same run.

A drone control-step is one drone advanced by one policy step (1/policy_hz, with
physics_hz/policy_hz physics steps inside), counted for every drone of the swarm at every step
of an episode as gym-pybullet-drones counts its control steps. APF policy through the safety
filter; compilation and Ray start-up are excluded (warm-up before the clock starts).
"""

from __future__ import annotations

import time

from safeswarm.bench.env_bench import with_drones
from safeswarm.safety.barriers import SafetyConfig


def _steps(metrics, n: int) -> int:
    return int(metrics["steps"].sum()) * n


def bench_serial(sc, episodes: int, lockstep: int, seed: int = 0) -> dict:
    from safeswarm.pybullet.episodes import PybulletEpisodes

    runner = PybulletEpisodes(sc, "apf", SafetyConfig(), lockstep=lockstep)
    try:
        runner.run(0, runner.warm_up_episodes, seed + 1)  # compile every path the run takes
        t = time.perf_counter()
        m = runner.run(0, episodes, seed)
        dt = time.perf_counter() - t
    finally:
        runner.close()
    return {"seconds": dt, "drone_steps": _steps(m, sc.n_drones), "metrics": m}


def bench_ray(sc, episodes: int, workers: int, lockstep: int, seed: int = 0) -> dict:
    from safeswarm.pybullet.parallel import RayPool

    pool = RayPool(sc, "apf", SafetyConfig(), workers, lockstep=lockstep)
    try:
        pool.warm_up(seed + 1)  # compile in every worker
        t = time.perf_counter()
        m = pool.run(episodes, seed, progress=False)
        dt = time.perf_counter() - t
    finally:
        pool.close()
    return {"seconds": dt, "drone_steps": _steps(m, sc.n_drones), "metrics": m}


def bench_fast(sc, worlds: int, seed: int = 0) -> dict:
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve

    env = LandingEnv(sc, worlds, SafetyConfig())
    policy = resolve("apf", env)
    run_episodes(env, policy, worlds, seed + 1, progress=False)  # compile
    t = time.perf_counter()
    m = run_episodes(env, policy, worlds, seed, progress=False)
    dt = time.perf_counter() - t
    return {"seconds": dt, "drone_steps": _steps(m, sc.n_drones), "metrics": m}


def bench_pybullet(sc, drones: list[int], workers: list[int], episodes: int, fast_worlds: int = 1024,
                   locksteps: tuple[int, ...] = (1, 32)):
    """Rows of (engine, drones, workers, lockstep, drone control-steps/s, physics steps/s of the
    swarm): every lockstep width in one process, then each worker count at the widest; and for
    each swarm size whether the parallel runs gave exactly the serial metrics (same width)."""
    import numpy as np

    rows, same = [], {}
    wide = max(locksteps)

    def row(engine, n, w, lock, r, scn):
        rate = r["drone_steps"] / r["seconds"]
        rows.append({"engine": engine, "drones": n, "workers": w, "lockstep": lock, "drone_steps_per_s": rate,
                     "physics_steps_per_s": rate / n * scn.substeps, "episodes": episodes})

    for n in drones:
        scn = with_drones(sc, n)
        serial = {}
        for lock in locksteps:
            serial[lock] = bench_serial(scn, episodes, lock)
            row("pybullet", n, 1, lock, serial[lock], scn)
        for w in workers:
            if w == 1:
                continue
            r = bench_ray(scn, episodes, w, wide)
            same[(n, w)] = all(np.array_equal(a, b, equal_nan=a.dtype.kind == "f")  # NaN: did not land
                               for a, b in ((serial[wide]["metrics"][k], r["metrics"][k]) for k in r["metrics"]))
            row("pybullet", n, w, wide, r, scn)
        row(f"jax ({fast_worlds} worlds)", n, 1, fast_worlds, bench_fast(scn, fast_worlds), scn)
    return rows, same
