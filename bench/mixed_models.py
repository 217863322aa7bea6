"""World.step on a mixed-model scenario against the same scenario flown by its first model only,
same worlds, same run, windows taken in turns: drone-steps per second of each and their ratio.

    python bench/mixed_models.py [SCENARIO] [WORLDS] [--seconds S] [--rounds R]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from safeswarm.runtime import configure_jax


def _timer(world, sc, worlds: int):
    import jax
    import jax.numpy as jnp

    from safeswarm.bench.timing import StepTimer

    state = world.reset(jax.random.key(0))
    action = jnp.zeros((worlds, sc.n_drones, 3))
    return StepTimer(lambda s: (world.step(s, action)[0],), (state,), thread=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="swarm16")
    ap.add_argument("worlds", nargs="?", type=int, default=256)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    if args.worlds < 1 or not args.seconds > 0 or args.rounds < 1:
        ap.error("WORLDS and --rounds must be >= 1 and --seconds > 0")
    configure_jax()
    from safeswarm.bench.timing import in_turns
    from safeswarm.errors import SafeSwarmError
    from safeswarm.scenario import load
    from safeswarm.world.world import World

    try:
        sc = load(args.scenario)
    except SafeSwarmError as err:  # one line and status 2, as the CLI answers bad input
        print(f"mixed_models.py: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    one = replace(sc, drones=replace(sc.drones, models=sc.drones.models[:1]))
    flown = {"mixed": sc, "one model": one}
    timers = {label: _timer(World(s, args.worlds), s, args.worlds) for label, s in flown.items()}
    times = in_turns(timers, {label: args.seconds for label in timers}, args.rounds)
    for label, s in flown.items():
        rates = ", ".join(f"{args.worlds * s.n_drones / t:,.0f}" for t in times[label])
        print(f"{label:<10} {sorted(set(s.drones.models))}: {rates} drone-steps/s")
    ratios = ", ".join(f"{b / a:.2f}" for a, b in zip(times["mixed"], times["one model"]))
    print(f"mixed / one model, each round: {ratios}")


if __name__ == "__main__":
    main()
