"""Where and how a policy's drones crash, on the evaluator's held-out episodes: per kind of
crash, when (s), how far from the start and from the pad, how high and how fast; for obstacle
contacts, the gap to that obstacle and the angle between the drone's heading and the way to
it in the second before; and how squarely the first obstacle across each drone's straight
path from start to pad stands on it, for the drones that crashed into one and those that landed.

    python bench/crash_geometry.py POLICY [--scenario static] [--safety none] [--episodes 256] [--seed 7]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from safeswarm.env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.evaluation.runner import run_recorded
from safeswarm.policies import as_flown, resolve
from safeswarm.safety import SafetyConfig
from safeswarm.scenario import load
from safeswarm.world import geometry as geo
from safeswarm.world.world import CRASHED, KINDS

BEFORE = (1, 6, 12, 25)  # policy steps before the contact


def pct(x) -> str:
    return "/".join(f"{v:.2f}" for v in np.percentile(x, [10, 50, 90]))


def nearest_obstacle(cyl: np.ndarray, box: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
    """Gap from the drone's centre p (3,) to the nearest static obstacle (the world's own closest
    points) and that point's horizontal position."""
    q = np.concatenate([np.asarray(geo.closest_on_cylinder(p, cyl[:, :2], cyl[:, 2], cyl[:, 3])),
                        np.asarray(geo.closest_on_box(p, box[:, :2], box[:, 2:4], box[:, 4]))])
    gaps = np.linalg.norm(q - p, axis=-1)
    i = int(np.argmin(gaps))
    return float(gaps[i]), q[i, :2]


def squareness(cyl: np.ndarray, box: np.ndarray, start: np.ndarray, pad: np.ndarray) -> float | None:
    """Offset of the first obstacle across the straight path start → pad from that path, over the
    obstacle's radius (a box: its larger half side); None if none stands within its radius + 0.2 m."""
    along = pad - start
    length = float(np.linalg.norm(along))
    u = along / max(length, 1e-9)
    perp = np.array([-u[1], u[0]])
    first = None
    for c in [*cyl[:, :3], *(np.array([b[0], b[1], max(b[2], b[3])]) for b in box)]:
        s, off = float((c[:2] - start) @ u), abs(float((c[:2] - start) @ perp))
        if 0 < s < length and off < c[2] + 0.2 and (first is None or s < first[0]):
            first = (s, off / max(c[2], 1e-6))
    return None if first is None else first[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--scenario", default="static")
    ap.add_argument("--safety", choices=("cbf", "none"), default="none")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    try:
        if args.episodes < 1:
            raise SafeSwarmError(f"--episodes: must be >= 1 (got {args.episodes})")
        sc = as_flown(load(args.scenario), args.policy)
        env = LandingEnv(sc, args.episodes, SafetyConfig() if args.safety == "cbf" else None)
        policy = resolve(args.policy, env)
    except SafeSwarmError as e:
        print(f"crash_geometry: {e}", file=sys.stderr)
        return 2
    m, fr = run_recorded(env, policy, args.episodes, args.seed, keep=args.episodes, progress=False)
    pos, status, pad = np.asarray(fr.drone_pos), np.asarray(fr.status), np.asarray(fr.pad_pos)
    cyl, box = np.asarray(fr.cyl), np.asarray(fr.box)
    hz, half = sc.policy_hz, np.asarray(sc.arena.size) / 2
    kinds = list(KINDS)
    col = m["collisions"]
    print(f"{args.policy} on {sc.name}, safety {args.safety}, {args.episodes} episodes (seed {args.seed}): "
          + ", ".join(f"{k} {int(col[..., i].sum())}" for i, k in enumerate(kinds)) + f" of {col[..., 0].size} drones")
    print("10th/50th/90th percentiles")
    for i, kind in enumerate(kinds):
        hits = np.argwhere(col[..., i])
        if not len(hits):
            continue
        rows = []
        for e, d in hits:
            t = int(np.argmax(status[:, e, d] == CRASHED))
            p, v = pos[t, e, d], (pos[t, e, d] - pos[max(t - 1, 0), e, d]) * hz
            rows.append((t / hz, np.linalg.norm(p[:2] - pos[0, e, d, :2]), np.linalg.norm(p[:2] - pad[t, e, d, :2]),
                         p[2], np.linalg.norm(v[:2]), np.min(half - np.abs(p[:2]))))
        r = np.array(rows)
        print(f"{kind} ({len(r)}): at {pct(r[:, 0])} s, {pct(r[:, 1])} m from the start, {pct(r[:, 2])} m from "
              f"the pad, {pct(r[:, 3])} m up, {pct(r[:, 4])} m/s across, {pct(r[:, 5])} m inside the walls")
        if kind != "drone_obstacle":
            continue
        for back in BEFORE:
            gap, speed, cos = [], [], []
            for e, d in hits:
                t = max(int(np.argmax(status[:, e, d] == CRASHED)) - back, 1)
                p, vh = pos[t, e, d, :2], (pos[t, e, d, :2] - pos[t - 1, e, d, :2]) * hz
                g, q = nearest_obstacle(cyl[e], box[e], pos[t, e, d])
                to = (q - p) / max(float(np.linalg.norm(q - p)), 1e-9)
                sp = float(np.linalg.norm(vh))
                gap.append(g), speed.append(sp), cos.append(float(vh @ to) / max(sp, 1e-9))
            print(f"  {back:2d} steps before: gap {pct(gap)} m, speed {pct(speed)} m/s, "
                  f"cos(heading, way to the obstacle) {pct(cos)}")
    landed = m["landed"] & ~np.any(col, -1)
    for label, mask in (("crashed into an obstacle", col[..., kinds.index("drone_obstacle")]), ("landed", landed)):
        drones = np.argwhere(mask)
        sq = [squareness(cyl[e], box[e], pos[0, e, d, :2], pad[0, e, d, :2]) for e, d in drones]
        sq = np.array([x for x in sq if x is not None])
        print(f"{label}: {len(drones)} drones, {len(sq)} with an obstacle across the straight path; its offset "
              f"over its radius, quartiles " + ("/".join(f"{v:.2f}" for v in np.percentile(sq, [25, 50, 75]))
                                               if len(sq) else "-"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
