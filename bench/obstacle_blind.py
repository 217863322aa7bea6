"""Does a policy look at the obstacles? It flies the same worlds twice without the safety filter:
with its observation as it is, and with every solid's rows blanked (as if none were there). A
policy that steers round obstacles lands far fewer drones blind; one that ignores them, about
as many. The measurement behind docs/learning.md's account of the MARLander-style runs.

    python bench/obstacle_blind.py POLICY [--scenario static] [--worlds 256] [--key 3]
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from safeswarm.env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.policies import as_flown, command_and_gains, resolve
from safeswarm.scenario import load
from safeswarm.world.world import CRASHED, LANDED, OBSTACLE


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--scenario", default="static")
    ap.add_argument("--worlds", type=int, default=256)
    ap.add_argument("--key", type=int, default=3)
    args = ap.parse_args()
    try:
        if args.worlds < 1:
            raise SafeSwarmError(f"--worlds: must be >= 1 (got {args.worlds})")
        sc = as_flown(load(args.scenario), args.policy)
        env = LandingEnv(sc, args.worlds, None)
        act = resolve(args.policy, env)
    except SafeSwarmError as e:
        print(f"obstacle_blind: {e}", file=sys.stderr)
        return 2
    step = jax.jit(env.step_once)
    solids = env.layout.obstacles
    for blind in (False, True):
        s, obs = env.reset(jax.random.key(args.key))
        for t in range(sc.max_steps):
            local = obs.local.at[..., solids].set(0.0) if blind else obs.local
            action, gains = command_and_gains(jnp, env, act(jax.random.key(t), local))
            s, obs, _, done, _ = step(s, action, gains)
            if np.all(np.asarray(done)):
                break
        status, events = np.asarray(s.status), np.asarray(s.events)
        hits = int(np.sum((status == CRASHED) & ((events & OBSTACLE) > 0)))
        print(f"{args.policy} on {sc.name}, {'solids blanked' if blind else 'as observed  '}: "
              f"{np.mean(status == LANDED):.1%} of {status.size} drones landed, {hits} hit an obstacle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
