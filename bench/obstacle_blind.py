"""Does a policy look at the obstacles? It flies the same held-out episodes twice without the
safety filter, through the evaluator's runner: with its observation as it is, and with every
solid's rows blanked (as if none were there). A policy that steers round obstacles lands far
fewer drones blind; one that ignores them, about as many. The measurement behind
docs/learning.md's account of the MARLander-style runs.

    python bench/obstacle_blind.py POLICY [--scenario static] [--episodes 256] [--seed 3]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from safeswarm.env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.evaluation.runner import run_episodes
from safeswarm.policies import Bound, as_flown, resolve
from safeswarm.scenario import load
from safeswarm.world.world import KINDS


@dataclass(frozen=True)
class Blind:
    """`program` reading observations whose columns [start, stop) are zero."""

    program: object
    start: int
    stop: int

    def __call__(self, params, key, obs):
        return self.program(params, key, obs.at[..., self.start:self.stop].set(0.0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--scenario", default="static")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    try:
        if args.episodes < 1:
            raise SafeSwarmError(f"--episodes: must be >= 1 (got {args.episodes})")
        sc = as_flown(load(args.scenario), args.policy)
        env = LandingEnv(sc, min(args.episodes, 256), None)
        seen = resolve(args.policy, env)
    except SafeSwarmError as e:
        print(f"obstacle_blind: {e}", file=sys.stderr)
        return 2
    solids = env.layout.obstacles
    blind = Bound(Blind(seen.program, solids.start, solids.stop), seen.params)
    obstacle = list(KINDS).index("drone_obstacle")
    for name, policy in (("as observed  ", seen), ("solids blanked", blind)):
        m = run_episodes(env, policy, args.episodes, args.seed, progress=False)
        hits = int(np.sum(m["collisions"][..., obstacle]))
        print(f"{args.policy} on {sc.name}, {name}: {np.mean(m['landed']):.1%} of {m['landed'].size} drones "
              f"landed, {hits} hit an obstacle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
