"""`safeswarm reproduce`: the paper's experiment suite as a report folder."""

from __future__ import annotations

import argparse

from safeswarm.cli.common import _out_folder, _positive_int, _seed
from safeswarm.errors import SafeSwarmError

ABOUT = dict(
    help="the paper's experiment suite, as a report folder",
    description="Every method (SafeSwarm, MARLander-style MARL, PPO and TD3 with and "
                "without the barrier, PID + potential field) on the same held-out "
                "episodes of static, moving and crowd; tables beside the paper's "
                "numbers, training curves, 3D trajectories and an animation, as "
                "OUT/index.md and a self-contained OUT/index.html.",
)
"""The command's line in `safeswarm --help` and the opening of its own."""


def cmd_reproduce(args: argparse.Namespace) -> int:
    import time

    from safeswarm.report import suite

    t0 = time.perf_counter()
    if args.train_updates is not None and not args.train:
        raise SafeSwarmError("--train-updates: only with --train")
    if args.pybullet_episodes is not None and args.pybullet_episodes < 0:
        raise SafeSwarmError(f"--pybullet-episodes: must be >= 0 (0: none), got {args.pybullet_episodes}")
    out = _out_folder(args.out, make=False)  # made with its first file: a run killed before leaves none
    trained = None
    if args.train:
        from safeswarm.report import recipes

        steps, folders = recipes.plan(suite.shipped_names(), out, args.train_updates)
        print(f"reproduce --train: {len(steps)} training runs under {out / 'runs'} (rerun to resume)")
        recipes.run(steps, progress=not args.quiet)
        trained = {f"pretrained:{name}": str(folder) for name, folder in folders.items()}
    episodes = args.episodes or (200 if args.quick else 1000)
    print(f"reproduce: {episodes} episodes per method and scenario, seed {args.seed}")
    pb_episodes = args.pybullet_episodes if args.pybullet_episodes is not None else (10 if args.quick else 200)
    plan = suite.Plan(episodes, args.seed, args.batch, args.devices, tuple((trained or {}).items()))
    rows, engines, images = suite.run_suite(plan, pybullet_episodes=pb_episodes, workers=args.workers,
                                            out=out, animate=not args.no_animation, jobs=args.jobs,
                                            progress=not args.quiet)
    agreement = None
    if trained:
        from dataclasses import replace

        print("reproduce --train: the shipped policies on the same episodes, to compare", flush=True)
        shipped, _, _ = suite.run_suite(replace(plan, trained=()), suite.retrained_methods(plan), pybullet_episodes=0,
                                        workers=args.workers, jobs=args.jobs, progress=not args.quiet)
        agreement = suite.against_shipped(rows, shipped, args.seed)
    md, page = suite.write_report(out, rows, images, suite.command_line(), episodes, args.seed,
                                  time.perf_counter() - t0, engines=engines, agreement=agreement)
    print(suite.terminal_summary(rows))
    print(f"wrote {md}, {page} and {out / 'results.json'} in {time.perf_counter() - t0:.0f} s")
    return 0


def add_parsers(sub) -> None:
    rp2 = sub.add_parser("reproduce", **ABOUT)
    rp2.add_argument("--out", default="report", help="report folder (default: report/)")
    rp2.add_argument("--quick", action="store_true", help="200 episodes per row instead of 1,000")
    rp2.add_argument("--episodes", type=_positive_int, help="episodes per row (overrides --quick)")
    rp2.add_argument("--train", action="store_true", help="first retrain every shipped policy the suite flies, "
                     "from the command in its origin.json, under OUT/runs/ (hours on a laptop CPU; rerun to "
                     "resume), and fly those instead")
    rp2.add_argument("--train-updates", type=_positive_int, help="with --train: cap every training run at this "
                     "many updates (a smoke run of the pipeline; its policies are undertrained)")
    rp2.add_argument("--seed", type=_seed, default=0, help="evaluation seed (default: 0)")
    rp2.add_argument("--batch", type=_positive_int, default=1000, help="episodes run at once (default: 1000)")
    rp2.add_argument("--jobs", type=_positive_int, default=2,
                     help="worker processes sharing the suite's rows, PyBullet runs and recordings (default: 2, "
                          "both cores of a 2-core CPU: XLA compiles on one core, so two processes compile two "
                          "programs at once; 1: everything in this process)")
    rp2.add_argument("--devices", type=_positive_int, default=1,
                     help="XLA host devices sharing each batch of the fast simulator, in each job (default: 1)")
    rp2.add_argument("--pybullet-episodes", type=int, help="episodes of SafeSwarm in PyBullet per scenario, beside "
                     "the fast simulator's on the same episodes (default: 200, 10 with --quick; 0: none)")
    rp2.add_argument("--workers", type=_positive_int, default=1, help="Ray workers for the PyBullet episodes "
                     "(default: 1, no Ray)")
    rp2.add_argument("--no-animation", action="store_true", help="skip the GIF")
    rp2.add_argument("--quiet", action="store_true", help="no progress output")
    rp2.set_defaults(func=cmd_reproduce)
