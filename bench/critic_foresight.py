"""Does a run's critic foresee which drones will crash? Its policy flies 160 steps from fresh
episodes (the run's own learner, from its checkpoint, exploration on); each drone whose first
episode ended in a landing or a crash is one sample, and the critic's value at steps 0-40 of it
is scored by how well it ranks the landed above the crashed (AUC: 0.5 blind, 1 perfect). The
measurement behind docs/learning.md's account of the MARLander-style critic.

    python bench/critic_foresight.py RUN [--key 7]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from safeswarm.env.landing_env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.policies import checkpoint
from safeswarm.scenario.io import from_dict
from safeswarm.scenario.spec import Scenario
from safeswarm.train.config import TrainConfig
from safeswarm.train.mappo import MAPPO

STEPS = (0, 10, 20, 30, 40)


def auc(high: np.ndarray, low: np.ndarray) -> float:
    """P(a value of `high` > one of `low`), ties counted half: the Mann-Whitney U over n1 n2."""
    from scipy.stats import mannwhitneyu

    if not len(high) or not len(low):
        return float("nan")
    return float(mannwhitneyu(high, low).statistic / (len(high) * len(low)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a MAPPO / IPPO / marlander run folder with a checkpoint")
    ap.add_argument("--key", type=int, default=7)
    args = ap.parse_args()
    run = Path(args.run)
    try:
        if not (run / "checkpoint.json").is_file():
            raise SafeSwarmError(f"{run}: no checkpoint.json (not a run folder, or not started)")
        conf = json.loads((run / "config.json").read_text())
        cfg = TrainConfig.from_dict(conf["train"])
        sc = from_dict(Scenario, conf["scenario"]).validate()
        if cfg.algo in ("ppo", "td3"):
            raise SafeSwarmError(f"{run}: a {cfg.algo} run; this reads MAPPO's critic")
        # On one device: the checkpoint holds every device's worlds side by side.
        algo = MAPPO(LandingEnv(sc, cfg.worlds, None, final_obs=True), replace(cfg, devices=1))
        rs = algo.init(jax.random.key(args.key))
        learner = checkpoint.load(run, "checkpoint", rs)[0].learner
    except (SafeSwarmError, OSError, ValueError, KeyError) as e:
        print(f"critic_foresight: {e}", file=sys.stderr)
        return 2
    roll = jax.jit(algo.rollout)
    s, o, noise, key = rs.env_state, rs.obs, rs.noise, jax.random.key(args.key + 1)
    keep = ("value", "done", "landed", "terminal", "active")
    parts = []
    for _ in range(10):  # 10 rollouts of 16 steps: most first episodes end within them
        key, k = jax.random.split(key)
        (s, o, noise), tr = roll(learner, s, o, k, noise)
        parts.append({name: np.asarray(tr[name]) for name in keep})
    tr = {name: np.concatenate([p[name] for p in parts]) for name in keep}
    steps = tr["done"].shape[0]
    first_end = np.where(tr["done"].any(0), np.argmax(tr["done"], 0), steps)  # (worlds,)
    live = np.arange(steps)[:, None] <= first_end[None]  # (T, worlds): still the first episode
    landed = np.any(tr["landed"] & live[..., None], 0)
    crashed = np.any(tr["terminal"] & ~tr["landed"] & live[..., None], 0)
    decided = landed | crashed
    print(f"{run} ({cfg.algo}, critic {cfg.critic}, scenario {sc.name}): {decided.sum()} first flights ended, "
          f"{landed.sum()} in a landing, {crashed.sum()} in a crash")
    for t in STEPS:
        ok = decided & tr["active"][t] & live[t][:, None]
        v = tr["value"][t][ok]
        print(f"  step {t:2d}: AUC {auc(v[landed[ok]], v[crashed[ok]]):.3f} of {ok.sum()} drones still flying; "
              f"mean value landed {v[landed[ok]].mean():.2f}, crashed {v[crashed[ok]].mean():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
