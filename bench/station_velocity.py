"""Where the station's touchdown error comes from: the evaluator's own episodes flown through the
ground station (`deploy.episodes.Rehearsal`) with the station's velocity of each drone taken
three ways — the difference of its two newest mocap poses (the station at first), a quadratic
fitted through the recent frames (`station._track`, its fallback), and the drone's own state
estimate (`stateEstimate.vx/vy/vz`, the station now; in a rehearsal the simulator's velocity) —
beside the evaluator on the same episodes.
The measurement behind docs/deploy.md's agreement section.

    python bench/station_velocity.py [--scenario static] [--episodes 30] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np

import safeswarm.deploy.links as links
import safeswarm.deploy.station as station
from safeswarm.deploy.episodes import Rehearsal
from safeswarm.env.landing_env import LandingEnv
from safeswarm.evaluation.runner import episode_keys, run_episodes
from safeswarm.policies import resolve
from safeswarm.safety import SafetyConfig
from safeswarm.scenario import load


def two_newest(history: list, t: float, p: np.ndarray, span: float) -> np.ndarray:
    """The station's velocity before: the last `span` seconds' average (and no acceleration)."""
    if not history or t > history[-1][0]:
        history.append((t, p.copy()))
    while len(history) > 2 and history[1][0] <= t - span:
        history.pop(0)
    (t0, p0), (t1, p1) = history[0], history[-1]
    return ((p1 - p0) / (t1 - t0) if t1 > t0 else np.zeros(3)), np.zeros(3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="static")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sc = load(args.scenario)
    policy = f"pretrained:{args.scenario}"
    keys = episode_keys(args.seed, 0, args.episodes)
    env = LandingEnv(sc, args.episodes, SafetyConfig())
    flown = run_episodes(env, resolve(policy, env), args.episodes, args.seed, progress=False)
    print(f"{policy} on {args.episodes} episodes of {sc.name}, seed {args.seed}: mean touchdown error")
    print(f"  the evaluator                                           {np.nanmean(flown['error']) * 100:.2f} cm")

    fitted, own = station._track, links.SimLink.estimate_velocity
    unheard = lambda self: np.full(3, np.nan)  # noqa: E731  no estimate: the station fits mocap

    ways = {"mocap, two newest poses (before)": (two_newest, unheard),
            "mocap, quadratic fit (the fallback)": (fitted, unheard),
            "the drone's own estimate (the station now)": (fitted, own)}
    rehearsal = Rehearsal(sc, policy, SafetyConfig())
    for name, (track, estimate) in ways.items():
        station._track, links.SimLink.estimate_velocity = track, estimate
        errors = [rehearsal.fly(keys[k:k + 1])["error"][0] for k in range(args.episodes)]
        print(f"  the station, {name:<45} {np.nanmean(np.array(errors)) * 100:.2f} cm")
    station._track, links.SimLink.estimate_velocity = fitted, own
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
