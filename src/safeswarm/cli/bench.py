"""`safeswarm bench ...`: the throughput and learning benchmarks."""

from __future__ import annotations

import argparse

from safeswarm.cli.common import SAFETY_ARG, SCENARIO_ARG, _check_fits, _positive_int, _positive_number, _safety, _seed, _write_json
from safeswarm.errors import SafeSwarmError
from safeswarm.files import json_safe


def cmd_bench_env(args: argparse.Namespace) -> int:
    from safeswarm.bench.env_bench import bench_env, with_drones
    from safeswarm.scenario import load

    sc = load(args.scenario)
    for n in args.drones:
        _check_fits(with_drones(sc, n), max(args.worlds))
    if _dry(args, f"{len(args.worlds) * len(args.drones)} rows of {sc.name} (worlds {args.worlds} x drones "
                  f"{args.drones}), {args.seconds:g} s each"):
        return 0
    rows = []
    print(f"scenario {sc.name}: {sc.policy_hz} Hz policy, {sc.physics_hz} Hz physics, "
          f"{sc.drones.dynamics} dynamics; drone control-steps per second")
    print(f"{'worlds':>7} {'drones':>6} {'environment':>12} {'crazyflow':>12} {'ratio':>6}")
    for n in args.drones:
        for b in args.worlds:
            r = bench_env(sc, b, n, args.seconds)
            rows.append(r)
            print(f"{b:>7} {n:>6} {r['env_steps_per_s']:>12,.0f} {r['crazyflow_steps_per_s']:>12,.0f} {r['ratio']:>6.2f}",
                  flush=True)
    if args.json:
        _write_json(args.json, {"scenario": sc.name, "rows": rows})
    return 0


def cmd_bench_pybullet(args: argparse.Namespace) -> int:
    from safeswarm.bench.pybullet_bench import bench_pybullet
    from safeswarm.scenario import load

    sc = load(args.scenario)
    _check_fits(sc, args.fast_worlds, "--fast-worlds")
    if _dry(args, f"PyBullet on {sc.name}: drones {args.drones} x workers {args.workers} x lockstep {args.lockstep}, "
                  f"{args.episodes} episodes each"):
        return 0
    print(f"scenario {sc.name}, APF through the filter, {args.episodes} PyBullet episodes per row; "
          f"policy {sc.policy_hz} Hz, physics {sc.physics_hz} Hz ({sc.substeps} physics steps per control step)")
    rows, same = bench_pybullet(sc, args.drones, args.workers, args.episodes, args.fast_worlds,
                                tuple(dict.fromkeys(args.lockstep)))
    print(f"{'engine':>20} {'drones':>6} {'workers':>7} {'lockstep':>8} {'drone ctrl-steps/s':>19} "
          f"{'swarm physics steps/s':>22}")
    alone, one_worker = {}, {}
    for r in rows:
        speedup = ""
        if r["engine"] == "pybullet" and r["workers"] == 1:
            one_worker[(r["drones"], r["lockstep"])] = r["drone_steps_per_s"]
            if r["drones"] not in alone:  # the first width asked: the baseline of the others
                alone[r["drones"]] = r["drone_steps_per_s"]
            else:
                speedup = f"  {r['drone_steps_per_s'] / alone[r['drones']]:.2f}x lockstep {args.lockstep[0]}"
        elif r["engine"] == "pybullet" and (r["drones"], r["lockstep"]) in one_worker:
            speedup = f"  {r['drone_steps_per_s'] / one_worker[(r['drones'], r['lockstep'])]:.2f}x one worker"
        print(f"{r['engine']:>20} {r['drones']:>6} {r['workers']:>7} {r['lockstep']:>8} {r['drone_steps_per_s']:>19,.0f} "
              f"{r['physics_steps_per_s']:>22,.0f}{speedup}", flush=True)
    for (n, w), ok in same.items():
        print(f"{n} drones, {w} workers: metrics {'identical to' if ok else 'DIFFERENT from'} the serial run's")
    print("reference (measured here in an earlier session): gym-pybullet-drones 2.1, 4 drones, 48 Hz control, 240 Hz physics: "
          "~2,250 drone control-steps/s")
    if args.json:
        _write_json(args.json, json_safe({"rows": rows, "identical": {f"{n}x{w}": ok for (n, w), ok in same.items()}}))
    return 0


def cmd_bench_filter(args: argparse.Namespace) -> int:
    from safeswarm.bench.filter_bench import bench_env_filter, bench_qp
    from safeswarm.scenario import load

    sc = load(args.scenario)
    _check_fits(sc, args.worlds)
    if _dry(args, f"the QP at batch {args.batch} and {sc.name}'s step at {args.worlds} worlds, {args.seconds:g} s each"):
        return 0
    rows = sc.sensing.k_obstacles + sc.sensing.k_drones
    qp = bench_qp(args.batch, rows, args.seconds)
    print(f"QP: batch {qp['batch']}, {rows} barrier rows + speed box: {qp['forward_ms']:.1f} ms "
          f"= {qp['qps']:,.0f} QPs/s; forward + backward {qp['forward_backward_ms']:.1f} ms", flush=True)
    env = bench_env_filter(sc, args.worlds, args.seconds)
    print(f"environment ({sc.name}, {env['worlds']} worlds x {env['drones']} drones, APF policy): "
          f"step {env['step_ms_off']:.1f} ms without the filter, {env['step_ms_on']:.1f} ms with it "
          f"(overhead {env['overhead'] * 100:.0f} %)")
    if args.json:
        _write_json(args.json, {"scenario": sc.name, "qp": qp, "env": env})
    return 0


def cmd_bench_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from safeswarm.bench.train_bench import bench_throughput, time_to_target
    from safeswarm.scenario import load
    from safeswarm.train.config import TrainConfig

    sc = load(args.scenario)
    cfg = replace(TrainConfig(), worlds=args.worlds).validate()
    _check_fits(sc, cfg.worlds)
    if args.init_actor:
        from safeswarm.policies.pretrained import policy_folder
        from safeswarm.train.folder import check_init_actor

        cfg = replace(cfg, init_actor=str(policy_folder(args.init_actor, "--init-actor")))
        check_init_actor(cfg)
    safety = _safety(args.safety)
    configs = [(critic, d, e, a) for critic in args.critic for e in args.epochs or [cfg.epochs] for a in args.actor
               for d in args.devices]
    if _dry(args, f"MAPPO on {sc.name}: {len(configs)} configurations (critic, devices, epochs, actor) {configs}"
                  + (f", then training to {args.target:.0%}" if args.target is not None else "")):
        return 0
    start = f", actor from {args.init_actor}" if args.init_actor else ", fresh policy"
    print(f"training throughput, {sc.name} ({sc.n_drones} drones), MAPPO, safety {args.safety}, "
          f"{cfg.worlds} worlds x {cfg.rollout} steps per update{start}; every configuration timed in "
          f"turns, {args.rounds} round(s) of {args.seconds / args.rounds:.0f} s, median round (best round)", flush=True)
    rows = bench_throughput(sc, cfg, configs, args.seconds, safety, rounds=args.rounds)
    for r in rows:
        ratio = "" if r is rows[0] else f"  ({r['agent_steps_per_s'] / rows[0]['agent_steps_per_s']:.2f}x)"
        split = (f"; rollout alone {r['rollout_s']:.2f} s, learner alone {r['learn_s']:.2f} s"
                 if "rollout_s" in r else "")
        print(f"  {r['critic']} critic, {r['actor']} actor, {r['devices']} device(s), {r['epochs']} epochs: "
              f"{r['update_s']:.2f} s per update = {r['agent_steps_per_s']:,.0f} agent-steps/s "
              f"({r['best_agent_steps_per_s']:,.0f})" + ratio + split, flush=True)
    result = {"scenario": sc.name, "safety": args.safety, "init_actor": args.init_actor, "throughput": rows}
    if args.target is not None:
        tt = time_to_target(sc, replace(cfg, critic=args.critic[0], actor=args.actor[0], devices=max(args.devices),
                                        epochs=configs[0][2], updates=args.max_updates), safety,
                            args.target, progress=not args.quiet)
        result["time_to_target"] = tt
        verdict = "reached" if tt["reached"] else "NOT reached"
        print(f"time to {args.target:.0%} training success (mean of 5 updates): {verdict} after "
              f"{tt['updates']} updates, {tt['wall_s']:.0f} s, {tt['agent_steps']:,} agent-steps")
    if args.json:
        _write_json(args.json, result)
    return 0


def cmd_bench_learn(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from safeswarm.bench.train_bench import time_to_target
    from safeswarm.scenario import load
    from safeswarm.train.config import TrainConfig
    from safeswarm.world.layout import check_feasible

    if not 0 < args.target <= 1:
        raise SafeSwarmError(f"--target: must be in (0, 1] (got {args.target})")
    scenarios = [load(name) for name in args.scenario]
    for sc in scenarios:
        check_feasible(sc)
    cfg = TrainConfig(devices=args.devices, updates=args.max_updates).validate()
    if _dry(args, f"{len(scenarios) * len(args.seeds)} runs from nothing (scenarios "
                  f"{[sc.name for sc in scenarios]} x seeds {args.seeds}), at most {cfg.updates} updates each"):
        return 0
    print(f"wall time from nothing to {args.target:.0%} training success on the scenario itself (mean of 5 "
          f"updates), the default curriculum, {cfg.devices} device(s), at most {cfg.updates} updates", flush=True)
    rows = []
    for sc in scenarios:
        for seed in args.seeds:
            r = time_to_target(sc, replace(cfg, seed=seed), _safety(args.safety), args.target, progress=not args.quiet)
            rows.append(r)
            verdict = "reached" if r["reached"] else "NOT reached"
            print(f"  {sc.name} seed {seed}: {verdict} after {r['updates']} updates, {r['wall_s']:.0f} s, "
                  f"{r['agent_steps']:,} agent-steps (stages {' -> '.join(r['stages'])})", flush=True)
    if args.json:
        _write_json(args.json, {"target": args.target, "safety": args.safety, "runs": rows})
    return 0


def _dry(args: argparse.Namespace, plan: str) -> bool:
    """With --dry-run (the arguments checked by now): say what would be measured, and that nothing was."""
    if args.dry_run:
        print(f"dry run: would measure {plan}; nothing run, nothing written")
    return args.dry_run


def _bench(bsub, name: str, func, what: str, scenario=SCENARIO_ARG, **about) -> argparse.ArgumentParser:
    """One benchmark's parser, with what every benchmark takes: its scenario (`scenario`: that
    option's settings), --json, for `what` it prints, and --dry-run."""
    p = bsub.add_parser(name, **about)
    p.add_argument("--scenario", **scenario)
    p.add_argument("--json", help=f"also write {what} to this JSON file")
    p.add_argument("--dry-run", action="store_true", help="check the arguments, say what would be measured, run nothing")
    p.set_defaults(func=func)
    return p


def add_parsers(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks", description="Throughput benchmarks.")
    bsub = bench.add_subparsers(dest="bench", required=True)
    be = _bench(bsub, "env", cmd_bench_env, "the figures",
                help="environment vs raw crazyflow throughput",
                description="Drone control-steps per second of the full environment beside "
                            "crazyflow alone, same drones, same rates, same run.")
    be.add_argument("--worlds", type=_positive_int, nargs="+", default=[1, 256, 1024, 4096])
    be.add_argument("--drones", type=_positive_int, nargs="+", default=[4, 16])
    be.add_argument("--seconds", type=_positive_number, default=3.0, help="timing window per measurement")
    bf = _bench(bsub, "filter", cmd_bench_filter, "the figures",
                help="safety-filter QP throughput and its cost in the environment",
                description="QPs per second of the exact CBF-QP at one batch size, and the "
                            "environment's step time with the filter off and on, same run.")
    bf.add_argument("--batch", type=_positive_int, default=4096, help="QPs solved at once (default: 4096)")
    bf.add_argument("--worlds", type=_positive_int, default=1024, help="worlds for the step timing (default: 1024)")
    bf.add_argument("--seconds", type=_positive_number, default=5.0, help="timing window per measurement")

    bp = _bench(bsub, "pybullet", cmd_bench_pybullet, "the rows",
                help="PyBullet backend throughput (1/N drones, 1/W Ray workers) beside the fast simulator",
                description="Drone control-steps per second of the PyBullet backend for each swarm size "
                            "and worker count, and of the fast simulator on the same scenario, same run.")
    bp.add_argument("--drones", type=_positive_int, nargs="+", default=[1, 4], help="swarm sizes (default: 1 4)")
    bp.add_argument("--workers", type=_positive_int, nargs="+", default=[1, 2], help="Ray workers (default: 1 2)")
    bp.add_argument("--episodes", type=_positive_int, default=64,
                    help="PyBullet episodes per row (default: 64: two chunks, one per worker)")
    bp.add_argument("--lockstep", type=_positive_int, nargs="+", default=[1, 32],
                    help="episodes flown side by side per process, each width a row; the first is the baseline "
                         "and Ray rows use the widest (default: 1 32)")
    bp.add_argument("--fast-worlds", type=_positive_int, default=1024, help="fast-simulator batch (default: 1024)")

    bl = _bench(bsub, "learn", cmd_bench_learn, "the rows",
                scenario=dict(nargs="+", default=["static"], help="built-in names or YAML files (default: static)"),
                help="wall time from a fresh start to a training success rate, per scenario and seed",
                description="Trains each scenario from nothing with train's defaults (the curriculum "
                            "included) until the training success rate on the scenario itself, averaged "
                            "over 5 updates, reaches --target; prints the wall time, updates and "
                            "agent-steps of each run.")
    bl.add_argument("--seeds", type=_seed, nargs="+", default=[0], help="(default: 0)")
    bl.add_argument("--target", type=_positive_number, default=0.95, help="training success rate (default: 0.95)")
    bl.add_argument("--max-updates", type=_positive_int, default=2000, help="give up after this many (default: 2000)")
    bl.add_argument("--devices", type=_positive_int, help="XLA host devices (default: every core, as train)")
    bl.add_argument("--safety", **SAFETY_ARG)
    bl.add_argument("--quiet", action="store_true", help="no progress bars")

    bt = _bench(bsub, "train", cmd_bench_train, "the figures",
                help="end-to-end training throughput, and time to a target success rate",
                description="Agent-steps per second of MAPPO (rollout through the safety filter + "
                            "update) on each device count, same run; with --target, the wall time "
                            "of a fresh run to that training success rate.")
    bt.add_argument("--safety", **SAFETY_ARG)
    bt.add_argument("--worlds", type=_positive_int, default=1024, help="(default: 1024)")
    bt.add_argument("--devices", type=_positive_int, nargs="+", default=[1, 2],
                    help="device counts to time (default: 1 2)")
    bt.add_argument("--seconds", type=_positive_number, default=20.0,
                    help="timing window per configuration (critic x device count), split over the rounds")
    bt.add_argument("--rounds", type=_positive_int, default=3,
                    help="rounds of timing windows, every configuration in turn in each: the machine's "
                         "slow spells then fall on all alike (default: 3)")
    bt.add_argument("--critic", choices=["agent", "world"], nargs="+", default=["agent", "world"],
                    help="MAPPO critics to time, each on every device count; --target trains with the "
                         "first (default: agent world)")
    bt.add_argument("--epochs", type=_positive_int, nargs="+",
                    help="PPO passes over each rollout to time, each with every critic and device count; "
                         "--target trains with the first (default: train's, 4)")
    bt.add_argument("--actor", choices=["mlp", "attention"], nargs="+", default=["mlp"],
                    help="the actors to time, in turns (default: mlp)")
    bt.add_argument("--init-actor", metavar="POLICY",
                    help="start the actor from this policy (pretrained:NAME or a run folder): a trained "
                         "policy's flights make the filter and the resets work as in a real run, which a "
                         "fresh policy's hovering does not")
    bt.add_argument("--target", type=_positive_number, help="also train until this training success rate")
    bt.add_argument("--max-updates", type=_positive_int, default=1500, help="give up after (default: 1500)")
    bt.add_argument("--quiet", action="store_true", help="no progress bar")
