"""Where a moving pad's touchdown error lies: behind the pad, ahead of it, or to its side.

Flies a policy over the evaluator's episodes of a scenario with its pads' speed range set to each
band given, and splits every landing's offset from the pad's centre into the part along the pad's
velocity at touchdown (negative: behind it) and the part across it. A drone that lands a fixed
time τ behind its pad has an along-track offset of −τ·|v| whatever the speed.

    python bench/pad_lag.py [--policy pretrained:moving] [--scenario moving]
        [--speeds 0.1,0.3 0.3,0.5] [--episodes 200] [--seed 0]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from safeswarm.env.landing_env import LandingEnv
from safeswarm.evaluation.record import record
from safeswarm.policies import resolve
from safeswarm.safety import SafetyConfig
from safeswarm.scenario import load
from safeswarm.world.world import LANDED


def offsets(rec, hz: int) -> tuple[np.ndarray, np.ndarray]:
    """(along, across) offsets (m) of every landing, and the pad speeds (m/s) at touchdown."""
    along, across, speed = [], [], []
    for e in range(rec.status.shape[0]):
        for i in range(rec.status.shape[2]):
            down = np.flatnonzero(rec.status[e, :, i] == LANDED)
            if not len(down) or down[0] == 0:
                continue
            t = down[0]
            off = rec.drone_pos[e, t, i, :2] - rec.pad_pos[e, t, i, :2]
            v = (rec.pad_pos[e, t, i, :2] - rec.pad_pos[e, t - 1, i, :2]) * hz
            s = float(np.linalg.norm(v))
            if s < 1e-3:
                continue
            u = v / s
            along.append(float(off @ u))
            across.append(float(off[0] * -u[1] + off[1] * u[0]))
            speed.append(s)
    return np.array(along), np.array(across), np.array(speed)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="pretrained:moving")
    ap.add_argument("--scenario", default="moving")
    ap.add_argument("--speeds", nargs="+", default=["0.1,0.3", "0.3,0.5"])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    base = load(args.scenario)
    print(f"{args.policy} on {args.episodes} episodes of {base.name}, seed {args.seed}")
    print("pad speed band   mean speed   |offset|   along (behind < 0)   across   implied lag")
    for band in args.speeds:
        lo, hi = (float(x) for x in band.split(","))
        sc = replace(base, pads=replace(base.pads, speed=(lo, hi))).validate()
        env = LandingEnv(sc, args.episodes, SafetyConfig())
        rec = record(env, resolve(args.policy, env), args.episodes, args.seed)
        along, across, speed = offsets(rec, sc.policy_hz)
        lag = -np.mean(along) / np.mean(speed)
        print(f"{lo:.1f}-{hi:.1f} m/s      {np.mean(speed):.2f} m/s    {100 * np.mean(np.hypot(along, across)):.2f} cm"
              f"    {100 * np.mean(along):+.2f} cm            {100 * np.mean(across):+.2f} cm   {1000 * lag:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
