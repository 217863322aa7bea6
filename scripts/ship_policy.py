"""Ship a trained policy inside the package as `pretrained:NAME` (maintainers' tool).

    python scripts/ship_policy.py RUN_DIR NAME --command "safeswarm train ..." [--episodes 1000]

Copies the run's policy files and training log into src/safeswarm/pretrained/NAME/, evaluates
the policy on held-out episodes (evaluation seed 0: a stream training never draws from) with
the safety filter the run trained with, and writes origin.json: the command that trained it,
the code revision that measured it (and, if given, the one that trained it), and the figures.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from safeswarm.runtime import configure_jax


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("name")
    ap.add_argument("--command", required=True, help="the exact command that trained the run")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--scenario", help="the scenario it is shipped for and evaluated on, where it is not the one "
                                       "the run trained on (default: the run's own)")
    ap.add_argument("--trained-revision", help="the code revision the run was trained with, where it is not "
                                               "the one shipping it (default: the same)")
    ap.add_argument("--note", help="a line for origin.json: how the policy came to be shipped for this scenario")
    args = ap.parse_args()
    configure_jax()
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.errors import SafeSwarmError
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.evaluation.summary import format_table, summarize
    from safeswarm.files import write_text_atomic
    from safeswarm.policies import as_flown
    from safeswarm.policies.learned import load_policy
    from safeswarm.policies.pretrained import root
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import from_dict, load
    from safeswarm.scenario.spec import Scenario

    try:  # everything read and checked before the shipped folder it replaces is removed
        config = json.loads((args.run / "config.json").read_text())
        meta = json.loads((args.run / "policy.json").read_text())
        sc = from_dict(Scenario, config["scenario"]).validate()
        if args.scenario:  # flown as `eval` flies it: at the speed limit the policy learned
            sc = as_flown(load(args.scenario), str(args.run))
    except (SafeSwarmError, OSError, ValueError, KeyError) as e:
        print(f"ship_policy: {args.run}: {e}", file=sys.stderr)
        return 2
    target = root() / args.name
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for f in ("policy.json", meta["arrays"], "metrics.jsonl", "config.json"):
        shutil.copy2(args.run / f, target / f)
    env = LandingEnv(sc, min(1000, args.episodes), SafetyConfig() if config["safety"] else None)
    summary = summarize(run_episodes(env, load_policy(target, env), args.episodes, seed=0), 0)
    print(format_table(summary))
    revision = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    origin = {"name": args.name, "command": args.command, "revision": revision,
              **({"trained_revision": args.trained_revision} if args.trained_revision else {}),
              **({"note": args.note} if args.note else {}), "scenario": sc.name,
              "safety": "cbf" if config["safety"] else "none",
              "evaluation": {"command": f"safeswarm eval --policy pretrained:{args.name} --scenario {sc.name} "
                                        f"{'' if config['safety'] else '--safety none '}--episodes {args.episodes} --seed 0",
                             **{k: summary[k] for k in ("episodes", "success_rate", "success_ci95",
                                                        "drone_success_rate", "precision_cm", "time_s",
                                                        "collision_rate", "collisions")}}}
    write_text_atomic(target / "origin.json", json.dumps(origin, indent=2) + "\n")
    print(f"shipped {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
