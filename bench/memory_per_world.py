"""Memory of one MAPPO update per world, to size a GPU run: XLA's own account of the compiled
update (its arguments — the runner state — and its temporaries) at two world counts, on one
device, and the slope between them.

    python bench/memory_per_world.py [--scenario swarm32] [--worlds 32 64] [--actor mlp] [--json F]
"""

from __future__ import annotations

import argparse
import json

import jax


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="swarm32")
    ap.add_argument("--worlds", type=int, nargs=2, default=[32, 64])
    ap.add_argument("--actor", default="mlp", choices=["mlp", "attention"])
    ap.add_argument("--json", metavar="F")
    args = ap.parse_args()
    from safeswarm.runtime import configure_jax

    configure_jax()
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load
    from safeswarm.train.config import TrainConfig
    from safeswarm.train.mappo import MAPPO

    sc = load(args.scenario)
    rows = []
    for worlds in args.worlds:
        cfg = TrainConfig(worlds=worlds, actor=args.actor).validate()
        algo = MAPPO(LandingEnv(sc, worlds, SafetyConfig(), final_obs=True), cfg)
        rs = jax.eval_shape(algo._init, jax.random.key(0))
        compiled = MAPPO._iterate_one.lower(algo, rs, jax.numpy.float32(1.0)).compile()
        m = compiled.memory_analysis()
        total = m.argument_size_in_bytes + m.temp_size_in_bytes + m.output_size_in_bytes
        rows.append({"scenario": sc.name, "drones": sc.n_drones, "worlds": worlds, "actor": args.actor,
                     "argument_bytes": m.argument_size_in_bytes, "temp_bytes": m.temp_size_in_bytes,
                     "output_bytes": m.output_size_in_bytes, "total_bytes": total})
        print(f"{worlds:5d} worlds x {sc.n_drones} drones: arguments {m.argument_size_in_bytes / 2**20:8.1f} MiB, "
              f"temporaries {m.temp_size_in_bytes / 2**20:8.1f} MiB, outputs {m.output_size_in_bytes / 2**20:8.1f} MiB",
              flush=True)
    a, b = rows
    per_world = (b["total_bytes"] - a["total_bytes"]) / (b["worlds"] - a["worlds"])
    print(f"per world: {per_world / 2**20:.2f} MiB (slope between {a['worlds']} and {b['worlds']} worlds); "
          f"fixed: {(a['total_bytes'] - per_world * a['worlds']) / 2**20:.1f} MiB")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "per_world_bytes": per_world}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
