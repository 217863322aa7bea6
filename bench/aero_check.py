"""Our ground effect and downwash (`world.aero`) against gym-pybullet-drones' own code.

gym-pybullet-drones is run as it is, from a checkout the user gives (it is not a dependency):
its `CtrlAviary` with the cf2x model, its drones placed by PyBullet, its `_groundEffect` and
`_downwash` called at hover rotor speeds, and the forces they hand PyBullet recorded. Ours are
computed for the same placements. Printed: its and our relative extra thrust (ground effect) and
downward push (downwash), per placement.

    pip install transforms3d   # gym-pybullet-drones imports it
    python bench/aero_check.py --gym-pybullet-drones PATH [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from safeswarm.world import aero


def _theirs(path: str):
    sys.path.insert(0, path)
    import gym_pybullet_drones.envs.BaseAviary as base
    import pybullet as p
    from gym_pybullet_drones.envs.CtrlAviary import CtrlAviary
    from gym_pybullet_drones.utils.enums import DroneModel, Physics

    env = CtrlAviary(drone_model=DroneModel.CF2X, num_drones=2, physics=Physics.PYB_GND_DRAG_DW,
                     initial_xyzs=np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]]), gui=False)
    recorded = []

    class Recorder:  # PyBullet, but applyExternalForce only records what it is given
        def __getattr__(self, name):
            return getattr(p, name)

        @staticmethod
        def applyExternalForce(body, link, forceObj, posObj, flags, physicsClientId):
            recorded.append(np.asarray(forceObj, float))

    def place(xyz):
        for i, at in enumerate(xyz):
            p.resetBasePositionAndOrientation(env.DRONE_IDS[i], at, [0, 0, 0, 1], physicsClientId=env.CLIENT)
        env._updateAndStoreKinematicInformation()

    def ground(height):
        place([(0.0, 0.0, height), (5.0, 0.0, 1.0)])
        recorded.clear()
        rpm = np.full(4, env.HOVER_RPM)
        base.p = Recorder()
        try:
            env._groundEffect(rpm, 0)
        finally:
            base.p = p
        thrust = 4 * env.KF * env.HOVER_RPM ** 2
        return float(sum(f[2] for f in recorded)) / thrust, thrust

    def downwash(dz, dxy):
        place([(0.0, 0.0, 1.0), (dxy, 0.0, 1.0 + dz)])
        recorded.clear()
        base.p = Recorder()
        try:
            env._downwash(0)
        finally:
            base.p = p
        return -float(sum(f[2] for f in recorded))

    return env, ground, downwash


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gym-pybullet-drones", required=True, metavar="PATH", help="a checkout of gym-pybullet-drones")
    ap.add_argument("--json", metavar="F")
    args = ap.parse_args()
    env, ground, downwash = _theirs(args.gym_pybullet_drones)
    rows = []
    print("ground effect: extra thrust / thrust at hover")
    print(f"{'height m':>9} {'theirs':>9} {'ours':>9}")
    for h in (0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0):
        theirs, thrust = ground(h)
        quat = np.array([0.0, 0.0, 0.0, 1.0])
        ours = float(aero.ground_effect_force(np, np.array(thrust), quat, np.array(h))[2]) / thrust
        rows.append({"kind": "ground_effect", "height_m": h, "theirs": theirs, "ours": ours})
        print(f"{h:9.3f} {theirs:9.4f} {ours:9.4f}")
    print("downwash: push on the lower drone (N); ours capped at the upper drone's thrust "
          f"({4 * env.KF * env.HOVER_RPM ** 2:.3f} N at hover)")
    print(f"{'dz m':>6} {'dxy m':>6} {'theirs':>11} {'ours':>11}")
    weight = 4 * env.KF * env.HOVER_RPM ** 2
    for dz in (0.05, 0.2, 0.5, 0.8, 1.0, 1.5):
        for dxy in (0.0, 0.05, 0.1, 0.2):
            theirs = downwash(dz, dxy)
            pos = np.array([[[0.0, 0.0, 1.0], [dxy, 0.0, 1.0 + dz]]])
            ours = -float(aero.downwash_force(np, pos, np.full((1, 2), weight), np.ones((1, 2), bool))[0, 0, 2])
            rows.append({"kind": "downwash", "dz_m": dz, "dxy_m": dxy, "theirs_n": theirs, "ours_n": ours})
            print(f"{dz:6.2f} {dxy:6.2f} {theirs:11.5f} {ours:11.5f}")
    env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
