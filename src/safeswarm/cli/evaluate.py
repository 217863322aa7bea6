"""`safeswarm eval` and `safeswarm record`: fly a policy over episodes."""

from __future__ import annotations

import argparse

from safeswarm.cli.common import SAFETY_ARG, SCENARIO_ARG, _as_flown, _out_folder, _positive_int, _safety, _seed, _write_json
from safeswarm.errors import SafeSwarmError
from safeswarm.files import json_safe


def _flight(args: argparse.Namespace, policy_name: str, flag: str = "--policy"):
    """`policy_name` made ready to fly the command's episodes, every check done: (fly, scenario as
    flown, its speed note), `fly()` returning the per-episode metrics."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes, worlds_per_device
    from safeswarm.policies import kind_of, resolve
    from safeswarm.scenario import load

    kind_of(policy_name, flag)
    sc, limit = _as_flown(load(args.scenario), policy_name)
    if args.backend == "pybullet":
        from safeswarm.pybullet.episodes import LOCKSTEP
        from safeswarm.pybullet.parallel import run_pybullet

        return (lambda: run_pybullet(sc, policy_name, _safety(args.safety), args.episodes, args.seed,
                                     workers=args.workers, address=args.ray_address, gui=args.gui,
                                     progress=not args.quiet, lockstep=args.lockstep or LOCKSTEP)), sc, limit
    env = LandingEnv(sc, worlds_per_device(min(args.batch, args.episodes), args.devices), _safety(args.safety))
    policy = resolve(policy_name, env)
    return (lambda: run_episodes(env, policy, args.episodes, args.seed, progress=not args.quiet,
                                 devices=args.devices)), sc, limit


def cmd_eval(args: argparse.Namespace) -> int:
    from safeswarm.evaluation.summary import format_table, paired_line, paired_tests, per_episode, summarize
    from safeswarm.scenario import load, to_dict
    from safeswarm.world.layout import check_feasible

    sc = load(args.scenario)
    check_feasible(sc)
    if args.backend == "pybullet":
        if args.devices != 1:
            raise SafeSwarmError("--devices: only with --backend jax (PyBullet spreads over --workers)")
    elif args.workers != 1 or args.ray_address or args.gui or args.lockstep:
        raise SafeSwarmError("--workers/--ray-address/--gui/--lockstep: only with --backend pybullet (the jax "
                             "backend batches episodes instead: --batch)")
    fly, sc, limit = _flight(args, args.policy)
    if args.compare is not None:  # a wrong policy stops here, before the first flight
        fly_other, _, other_limit = _flight(args, args.compare, "--compare")
    metrics = fly()
    summary = summarize(metrics, args.seed)
    print(f"policy {args.policy} on scenario {sc.name}{limit} (safety {args.safety}, backend {args.backend}, "
          f"seed {args.seed})")
    print(format_table(summary))
    compared = None
    if args.compare is not None:
        other = fly_other()
        other_summary = summarize(other, args.seed)
        p = paired_tests(per_episode(metrics), per_episode(other), args.seed)
        print(f"\ncompared with policy {args.compare}{other_limit} on the same {args.episodes} episodes")
        print(format_table(other_summary))
        print(f"\npaired, {args.policy} vs {args.compare}: {paired_line(summary, other_summary, p)}")
        compared = {**other_summary, "policy": args.compare, "p_values": p}
    if args.json:
        import datetime

        import crazyflow
        import jax

        from safeswarm import __version__

        result = {**summary, "command": args.command_line, "date": datetime.date.today().isoformat(),
                  "scenario": sc.name, "scenario_spec": to_dict(sc), "policy": args.policy, "safety": args.safety,
                  "backend": args.backend, "workers": args.workers, "seed": args.seed,
                  "versions": {"safeswarm": __version__, "crazyflow": crazyflow.__version__, "jax": jax.__version__}}
        if compared is not None:
            result["compare"] = compared
        _write_json(args.json, json_safe(result))
        print(f"wrote {args.json}")
    return 0


RECORD_MAX = 100
"""`record` keeps every step of every episode in memory, flown at once, and draws each: a
hundred is far more than anyone looks at, and 10**12 ran out of memory inside JAX."""


def cmd_record(args: argparse.Namespace) -> int:
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.record import record, save_recording
    from safeswarm.policies import resolve
    from safeswarm.report.trajectories import animate_top_down, plot_3d
    from safeswarm.scenario import load
    from safeswarm.world.layout import check_feasible

    if args.episodes > RECORD_MAX:
        raise SafeSwarmError(f"--episodes {args.episodes}: record keeps every step of every episode and draws "
                             f"each; at most {RECORD_MAX} (eval flies any number)")
    sc = load(args.scenario)
    check_feasible(sc)
    sc, limit = _as_flown(sc, args.policy)
    out = _out_folder(args.out, make=False)  # made once the policy is accepted and flown
    meta = {"policy": args.policy, "safety": args.safety, "backend": args.backend}
    if args.backend == "pybullet":
        from safeswarm.pybullet.episodes import PybulletEpisodes, record_pybullet

        runner = PybulletEpisodes(sc, args.policy, _safety(args.safety), gui=args.gui)
        try:
            rec = record_pybullet(runner, args.episodes, args.seed, meta)
        finally:
            runner.close()
    else:
        env = LandingEnv(sc, args.episodes, _safety(args.safety))
        rec = record(env, resolve(args.policy, env), args.episodes, args.seed, meta=meta)
    out.mkdir(parents=True, exist_ok=True)
    save_recording(rec, out / "recording.npz")
    print(f"wrote {out / 'recording.npz'} ({args.episodes} episode(s), seed {args.seed}{limit})")
    for e in range(args.episodes):
        suffix = "" if args.episodes == 1 else f"-{e}"
        print(f"wrote {plot_3d(rec, e, out / f'trajectory-3d{suffix}.png')}")
        if not args.no_animation:
            print(f"wrote {animate_top_down(rec, e, out / f'landing{suffix}.gif')}")
    return 0


def add_parsers(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate a policy over many episodes",
                        description="Run N episodes of a policy and print success, precision, "
                                    "time and collisions with 95 %% intervals.")
    ev.add_argument("--policy", default="pretrained:static",
                    help="pretrained:NAME | a training run folder | apf | random | hover "
                         "(default: pretrained:static, SafeSwarm's shipped policy)")
    ev.add_argument("--compare", metavar="POLICY",
                    help="also fly this policy on the same episodes, and test each difference with a paired "
                         "test (McNemar for success and collisions, sign-flip for precision and time)")
    ev.add_argument("--scenario", **SCENARIO_ARG)
    ev.add_argument("--episodes", type=_positive_int, default=1000, help="episodes (default: 1000)")
    ev.add_argument("--seed", type=_seed, default=0, help="evaluation seed (default: 0)")
    ev.add_argument("--batch", type=_positive_int, default=1000, help="episodes run at once (default: 1000)")
    ev.add_argument("--devices", type=_positive_int, default=1,
                    help="jax: XLA host devices sharing each batch (2 uses both cores of a 2-core CPU; default: 1)")
    ev.add_argument("--safety", choices=["cbf", "none"], default="cbf",
                    help="the CBF safety filter between policy and drones, or none (default: cbf)")
    ev.add_argument("--backend", choices=["jax", "pybullet"], default="jax",
                    help="jax: the batched fast simulator; pybullet: the same episodes in PyBullet, a few "
                         "side by side per process (default: jax)")
    ev.add_argument("--lockstep", type=_positive_int,
                    help="pybullet: episodes flown side by side in each process, one PyBullet client each, "
                         "the JAX parts batched (default: 32; the same width gives the same metrics)")
    ev.add_argument("--workers", type=_positive_int, default=1,
                    help="pybullet: episodes in parallel on this many Ray workers (default: 1, no Ray)")
    ev.add_argument("--ray-address", help="pybullet: join this Ray cluster (e.g. ray://host:10001 or auto) "
                                          "instead of starting a local one")
    ev.add_argument("--gui", action="store_true", help="pybullet: open PyBullet's viewer (needs a display)")
    ev.add_argument("--json", help="also write the results to this JSON file")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_eval)
    rc = sub.add_parser("record", help="record episodes; draw their 3D trajectories and a top-down GIF",
                        description="Fly N episodes of a policy (the evaluator's episodes of that seed), save "
                                    "every step's positions to OUT/recording.npz, and draw the paper's 3D "
                                    "trajectory figure and a top-down animation of each.")
    rc.add_argument("--policy", default="pretrained:static",
                    help="pretrained:NAME, a run folder, apf, random or hover (default: pretrained:static)")
    rc.add_argument("--scenario", **SCENARIO_ARG)
    rc.add_argument("--safety", **SAFETY_ARG)
    rc.add_argument("--episodes", type=_positive_int, default=1,
                    help=f"episodes, each kept step by step with its pictures (default: 1, at most {RECORD_MAX})")
    rc.add_argument("--seed", type=_seed, default=0)
    rc.add_argument("--out", default="recording", help="folder (default: recording/)")
    rc.add_argument("--no-animation", action="store_true", help="only the 3D plot")
    rc.add_argument("--backend", choices=["jax", "pybullet"], default="jax", help="simulator (default: jax)")
    rc.add_argument("--gui", action="store_true", help="pybullet: open PyBullet's viewer (needs a display)")
    rc.set_defaults(func=cmd_record)
