"""`safeswarm train` and `safeswarm sweep`: training runs, one or a grid."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from safeswarm.cli.common import (
    SCENARIO_ARG,
    _check_fits,
    _layer_sizes,
    _non_negative_number,
    _positive_int,
    _positive_number,
    _safety,
    _seed,
)
from safeswarm.errors import SafeSwarmError
from safeswarm.train.sweep import TRAIN_OPTIONS as SWEEP_OPTIONS  # plain Python: no JAX behind it


def _train_setup(args: argparse.Namespace):
    """The scenario, safety layer, training config and run folder a `train` command asks for,
    every part checked; nothing is written."""
    from dataclasses import replace

    from safeswarm.scenario import load, with_fields
    from safeswarm.train.config import ALGO_DEFAULTS, TrainConfig, train_variant
    from safeswarm.world.layout import check_feasible

    sc, safety = train_variant(with_fields(load(args.scenario), args.set), args.algo, args.safety)
    check_feasible(sc)
    cfg = TrainConfig(algo=args.algo, seed=args.seed, **ALGO_DEFAULTS.get(args.algo, {}))
    overrides = {k: getattr(args, k) for k in ("worlds", "rollout", "updates", "lr", "epochs", "minibatches",
                                               "action_frame", "checkpoint_every", "devices", "init_actor", "critic", "time_limit",
                                               "curriculum", "patience", "entropy", "actor",
                                               "noise_correlation", "hidden", "gae_lambda")
                 if getattr(args, k) is not None}
    if args.discount is not None:
        overrides["gamma"] = args.discount
    if args.init_actor:
        from safeswarm.policies.pretrained import policy_folder

        overrides["init_actor"] = str(policy_folder(args.init_actor, "--init-actor"))
        overrides.setdefault("curriculum", False)  # the start policy is the curriculum
    cfg = replace(cfg, **overrides).validate()
    _check_fits(sc, cfg.worlds)
    out = Path(args.out or f"runs/{sc.name}-{cfg.algo}-{safety}-s{cfg.seed}")
    if out.exists() and not out.is_dir():
        raise SafeSwarmError(f"--out {out}: is a file, not a folder")
    return sc, safety, cfg, out


def cmd_train(args: argparse.Namespace) -> int:
    from safeswarm.train.config import SINGLE_AGENT
    from safeswarm.train.run import train

    sc, safety, cfg, out = _train_setup(args)
    if cfg.algo in SINGLE_AGENT:
        from safeswarm.train.baselines import check_single_agent, train_single_agent

        check_single_agent(sc, cfg)
        print(f"train {sc.name}: {cfg.algo} (rejax), safety {safety}, {cfg.worlds} worlds x {cfg.rollout} steps per "
              f"update, seed {cfg.seed}, into {out}", flush=True)
        history = train_single_agent(sc, cfg, _safety(safety), out, progress=not args.quiet,
                                     announce=lambda text: print(text, flush=True))
    else:
        print(f"train {sc.name}: {cfg.algo}, safety {safety}, {cfg.worlds} worlds x {cfg.rollout} steps per update "
              f"on {cfg.devices} device(s), seed {cfg.seed}, into {out}", flush=True)
        history = train(sc, cfg, _safety(safety), out, progress=not args.quiet,
                        announce=lambda text: print(text, flush=True))
    scored = [h for h in history if "success_rate" in h]
    if scored:
        last = scored[-1]
        print(f"{out}: update {last['update']}, success {last['success_rate']:.1%}, "
              f"collisions {last['collision_rate']:.1%}")
    from safeswarm.policies.checkpoint import read_meta

    kept = read_meta(out, "policy")
    which = f", update {kept['update']}: {kept['selected']}" if "selected" in kept else ""
    print(f"policy: {out / 'policy.json'}{which} (evaluate with --policy {out})")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from safeswarm.train import sweep

    root = Path(args.out)
    if root.exists() and not root.is_dir():
        raise SafeSwarmError(f"--out {args.out}: is a file, not a folder")
    runs = sweep.plan(args.scenario, args.algo, args.vary, args.seeds, root)
    common = [a for flag, value in (("--updates", args.updates), ("--worlds", args.worlds),
                                    ("--checkpoint-every", args.checkpoint_every)) if value is not None
              for a in (flag, str(value))]
    from safeswarm.cli.app import build_parser  # the whole command line: `train` parses each run

    parser = build_parser()
    for r in runs:  # every run's command checked as `train` checks it, before anything starts
        _train_setup(parser.parse_args(r.argv(common, args.devices_per_run)))
    if args.ray_address:
        from safeswarm.runtime import check_answers

        check_answers(args.ray_address)  # before the sweep's folder is made
    print(f"sweep: {len(runs)} runs under {root} ({len(runs) // len(args.seeds)} grid points x "
          f"{len(args.seeds)} seeds), {args.devices_per_run} device(s) each, on "
          f"{args.ray_address or f'a local Ray cluster of {args.workers} CPUs'} (rerun to resume)", flush=True)
    if args.dry_run:
        import shlex

        for r in runs:
            print("  safeswarm " + shlex.join(r.argv(common, args.devices_per_run)))
        print("dry run: nothing started, nothing written")
        return 0
    root.mkdir(parents=True, exist_ok=True)
    outcomes = sweep.execute(runs, common, args.workers, args.devices_per_run, args.ray_address,
                             progress=not args.quiet)
    rows = sweep.summarize(runs, outcomes)
    sweep.write(root, rows)
    print(sweep.table(rows))
    for run, outcome in zip(runs, outcomes):
        if outcome["returncode"] != 0:
            last = (outcome["stderr"].strip().splitlines() or ["(no output)"])[-1]
            print(f"failed: {run.out}: {last}", file=sys.stderr)
    print(f"wrote {root / 'sweep.json'} and {root / 'sweep.md'}")
    return 0 if all(o["returncode"] == 0 for o in outcomes) else 1


def add_parsers(sub) -> None:
    tr = sub.add_parser("train", help="train a landing policy (MAPPO or IPPO) through the safety filter",
                        description="Train in a run folder: config.json, metrics.jsonl, atomic checkpoints "
                                    "(plain arrays + JSON), policy.json. Run the same command again to resume.")
    tr.add_argument("--scenario", **SCENARIO_ARG)
    tr.add_argument("--algo", choices=["mappo", "ippo", "marlander", "ppo", "td3"], default="mappo",
                    help="mappo (centralised critic), ippo (local critic), marlander (MAPPO with no safety layer "
                         "at up to 3 m/s, as MARLander), or the single-agent baselines ppo and "
                         "td3 (rejax's; one-drone scenarios such as obstacles; an update is worlds x rollout "
                         "steps, and the curriculum judges them on an evaluation every --checkpoint-every "
                         "updates) (default: mappo)")
    tr.add_argument("--safety", choices=["cbf", "none"],
                    help="safety layer between policy and drone (default: cbf; none for --algo marlander)")
    tr.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="change one scenario field for this run, by its path in `safeswarm scenario show` "
                         "(e.g. reward.precision_scale=0.02; repeatable); the run's config.json records the result")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--out", help="run folder (default: runs/SCENARIO-ALGO-SAFETY-sSEED)")
    tr.add_argument("--worlds", type=_positive_int, help="environments at once (default: 1024; td3: 64)")
    tr.add_argument("--rollout", type=_positive_int, help="steps per world per update (default: 16; td3: 64)")
    tr.add_argument("--updates", type=_positive_int,
                    help="the budget: updates in all, over every stage (default: 2000; the run usually ends "
                         "earlier, see --patience)")
    tr.add_argument("--curriculum", action=argparse.BooleanOptionalAction,
                    help="success-gated stages from one drone near its pad to the scenario: solo, swarm "
                         "(still pads, no people), the scenario (default: on, off with --init-actor)")
    tr.add_argument("--patience", type=int,
                    help="updates of the last stage without a better training success or touchdown error before "
                         "the learning rate drops to a third (three times), then the run ends; 0: the whole budget "
                         "(default: 40)")
    tr.add_argument("--lr", type=_positive_number, help="learning rate (default: 1e-3)")
    tr.add_argument("--entropy", type=_non_negative_number,
                    help="weight of the policy's entropy bonus in the PPO loss (default: 0)")
    tr.add_argument("--discount", type=_positive_number,
                    help="the return's discount per policy step, in (0, 1] (default: 0.99)")
    tr.add_argument("--gae-lambda", type=_non_negative_number, metavar="LAMBDA",
                    help="GAE's lambda (not td3), in [0, 1]: how far the advantage reads actual "
                         "rewards before the critic's estimate (default: 0.95)")
    tr.add_argument("--action-frame", choices=["pad", "world", "heading"],
                    help="pad: the policy's velocity is relative to its pad's, so it keeps up with moving pads; "
                         "world: the velocity itself; the same on static pads; heading: pad, with the actor's "
                         "view and command turned so that +x points at its pad (default: pad)")
    tr.add_argument("--actor", choices=["mlp", "attention"],
                    help="mlp: the actor reads its observation as one vector; attention: its neighbours "
                         "(solids, drones) as sets pooled by attention, the same in any order (default: mlp)")
    tr.add_argument("--time-limit", choices=["bootstrap", "end"],
                    help="mappo/ippo/marlander: the episode's time limit is a cut-off whose return goes on "
                         "from the value of the state cut off (bootstrap), or the end of the episode (end, as "
                         "rejax's learners have it) (default: bootstrap; marlander: end)")
    tr.add_argument("--critic", choices=["agent", "world", "specific"],
                    help="mappo/marlander: agent (the global state and the drone's id, a pass per drone), "
                         "world (a pass per world, a value per drone out: less work) or specific (the global "
                         "state and the drone's own observation, a pass per drone) (default: agent; marlander: "
                         "specific)")
    tr.add_argument("--noise-correlation", type=float, metavar="RHO",
                    help="mappo/ippo/marlander: correlation of the exploration noise from one policy step to "
                         "the next, in [0, 1) (0: white; 0.9: a deviation lasts about ten steps) (default: 0; "
                         "marlander: 0.9)")
    tr.add_argument("--epochs", type=_positive_int, help="PPO passes over each rollout; td3: gradient steps per step of every "
                    "world (default: 4; td3: 64, one per transition)")
    tr.add_argument("--minibatches", type=_positive_int, help="minibatches per pass (default: 4)")
    tr.add_argument("--hidden", type=_layer_sizes, metavar="W,W",
                    help="widths of the actor's and critic's hidden layers (default: 128,128; td3: rejax's 64,64, "
                         "fixed)")
    tr.add_argument("--checkpoint-every", type=_positive_int, help="updates between checkpoints (default: 10)")
    tr.add_argument("--devices", type=_positive_int,
                    help="XLA host devices sharing the worlds, data parallel (default: every core this "
                         "process may use, at most the largest divisor of --worlds)")
    tr.add_argument("--init-actor", help="start the actor from this policy (run folder or pretrained:NAME): "
                                         "your own curriculum, e.g. single, then static; ppo and td3 "
                                         "start from a policy of their own learner")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)

    sw = sub.add_parser("sweep", help="a grid of training runs (scenarios x algos x values x seeds) as Ray tasks",
                        description="Every combination of --scenario, --algo, --vary values and --seeds is an "
                                    "ordinary `safeswarm train` run folder under --out, run as a Ray task (a local "
                                    "cluster, or --ray-address); at the end a table of training success and "
                                    "touchdown error, mean and spread over seeds (sweep.md, sweep.json). The same "
                                    "command again resumes the unfinished runs.")
    sw.add_argument("--scenario", nargs="+", default=["static"], help="built-in names or YAML files (default: static)")
    sw.add_argument("--algo", nargs="+", choices=["mappo", "ippo", "marlander", "ppo", "td3"], default=["mappo"],
                    help="(default: mappo)")
    sw.add_argument("--seeds", type=_seed, nargs="+", default=[0, 1, 2], help="(default: 0 1 2)")
    sw.add_argument("--vary", action="append", default=[], metavar="NAME=V1,V2",
                    help="one axis of the grid: a train option (" + ", ".join(SWEEP_OPTIONS) + ") or a scenario "
                         "field by its path (as --set), with its values (repeatable)")
    sw.add_argument("--updates", type=_positive_int, help="every run's budget (default: train's)")
    sw.add_argument("--worlds", type=_positive_int, help="every run's worlds (default: train's, 1024)")
    sw.add_argument("--checkpoint-every", type=_positive_int, help="every run's checkpoint interval (default: train's)")
    sw.add_argument("--out", required=True, help="folder for the run folders and the summary")
    sw.add_argument("--workers", type=_positive_int, help="CPUs of the local Ray cluster (default: every core)")
    sw.add_argument("--devices-per-run", type=_positive_int, default=1,
                    help="CPUs (XLA host devices) each run takes (default: 1)")
    sw.add_argument("--ray-address", help="join this Ray cluster instead of starting a local one")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("--dry-run", action="store_true", help="check every run's command, print them, start nothing")
    sw.set_defaults(func=cmd_sweep)
