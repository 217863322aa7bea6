"""World.step on a mixed-model scenario against the same scenario flown by its first model only,
same worlds, same run: drone-steps per second of each and their ratio.

    python bench/mixed_models.py [SCENARIO] [WORLDS] [--seconds S]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from safeswarm.runtime import configure_jax


def _rate(world, sc, worlds: int, seconds: float) -> float:
    import jax
    import jax.numpy as jnp

    state = world.reset(jax.random.key(0))
    action = jnp.zeros((worlds, sc.n_drones, 3))
    state, _ = world.step(state, action)
    jax.block_until_ready(state)
    t0, k = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        state, _ = world.step(state, action)
        k += 1
    jax.block_until_ready(state)
    return worlds * sc.n_drones * k / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="swarm16")
    ap.add_argument("worlds", nargs="?", type=int, default=256)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    configure_jax()
    from safeswarm.scenario import load
    from safeswarm.world.world import World

    sc = load(args.scenario)
    one = replace(sc, drones=replace(sc.drones, models=sc.drones.models[:1]))
    rates = {}
    for label, s in (("mixed", sc), ("one model", one)):
        rates[label] = _rate(World(s, args.worlds), s, args.worlds, args.seconds)
        print(f"{label:<10} {sorted(set(s.drones.models))}: {rates[label]:,.0f} drone-steps/s", flush=True)
    print(f"mixed / one model: {rates['mixed'] / rates['one model']:.2f}")


if __name__ == "__main__":
    main()
