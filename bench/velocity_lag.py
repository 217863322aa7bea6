"""How late a drone follows a velocity command: the lag behind `env.observation.PAD_LEAD_S`.

Each drone of one world of a scenario hovers, then is sent a sinusoidal velocity along x (the
command a drone tracking a swinging pad gets); a sinusoid fitted to its velocity gives the
response's gain and its lag behind the command.

    python bench/velocity_lag.py [--scenario moving] [--speed 0.3] [--period 4]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from safeswarm.scenario import load
from safeswarm.world.world import World


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="moving")
    ap.add_argument("--speed", type=float, default=0.3, help="m/s: the command's amplitude")
    ap.add_argument("--period", type=float, default=4.0, help="s")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    sc = load(args.scenario)
    world = World(sc, 1)
    s = world.reset(jax.random.PRNGKey(0))
    step = jax.jit(world.step)
    hz, omega = sc.policy_hz, 2 * np.pi / args.period
    t = np.arange(int(args.seconds * hz)) / hz
    command = np.where(t > 1.0, args.speed * np.sin(omega * (t - 1.0)), 0.0)
    vel = []
    for c in command:
        s, _ = step(s, jnp.zeros((1, world.n, 3)).at[..., 0].set(c))
        vel.append(np.asarray(world.drone_vel(s))[0, :, 0])
    vel = np.array(vel)
    settled = t > 1.0 + args.period / 2  # past the start's transient
    basis = np.stack([np.sin(omega * (t[settled] - 1.0)), np.cos(omega * (t[settled] - 1.0))], 1)
    print(f"{sc.name}: velocity command {args.speed} m/s x sin(2 pi t / {args.period} s), policy at {hz} Hz")
    for i, model in enumerate(sc.drones.models[j % len(sc.drones.models)] for j in range(world.n)):
        a, b = np.linalg.lstsq(basis, vel[settled, i], rcond=None)[0]
        print(f"  drone {i} ({model}): gain {np.hypot(a, b) / args.speed:.2f}, "
              f"lag {1000 * np.arctan2(-b, a) / omega:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
