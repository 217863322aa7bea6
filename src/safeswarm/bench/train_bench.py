"""`safeswarm bench train`: end-to-end training throughput (rollout with the safety filter +
PPO update, agent-steps per second) on one and on two XLA host devices in the same run, and,
when asked, the wall time a fresh run takes to reach a target training success rate."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import jax

from safeswarm.bench.timing import seconds_per_call
from safeswarm.env.landing_env import LandingEnv
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario.spec import Scenario
from safeswarm.train.config import TrainConfig
from safeswarm.train.mappo import MAPPO
from safeswarm.train.run import start_actor_from, train


def bench_throughput(sc: Scenario, cfg: TrainConfig, devices: int, seconds: float,
                     safety: SafetyConfig | None) -> dict:
    cfg = replace(cfg, devices=devices).validate()
    env = LandingEnv(sc, cfg.worlds // devices, safety, final_obs=True)
    algo = MAPPO(env, cfg, devices=devices)
    rs = algo.init(jax.random.key(cfg.seed))
    if cfg.init_actor:
        rs = rs.replace(learner=start_actor_from(Path(cfg.init_actor), rs.learner, env, cfg))
    per_update = seconds_per_call(lambda r: (algo.iterate(r)[0],), (rs,), seconds, thread=True)
    steps = cfg.worlds * cfg.rollout * sc.n_drones
    out = {"devices": devices, "worlds": cfg.worlds, "rollout": cfg.rollout, "update_s": per_update,
           "agent_steps_per_s": steps / per_update}
    if devices == 1:
        # Where the time goes: the rollout alone (environment, filter, actor and critic
        # forward passes) and the learner alone on one rollout's trajectory (GAE, the
        # normalisers and the PPO epochs).
        # One program, timed and then run once more for the learner's trajectory: it keeps
        # the trajectory as an output, as the update consumes it.
        rollout = jax.jit(lambda lr, s, o, k: (algo.rollout(lr, s, o, k), jax.random.split(k)[0]))

        def roll(lr, s, o, k):
            ((s, o), _), k = rollout(lr, s, o, k)
            return lr, s, o, k

        out["rollout_s"] = seconds_per_call(roll, (rs.learner, rs.env_state, rs.obs, rs.key), seconds / 2,
                                            thread=True)
        (_, traj), _ = rollout(rs.learner, rs.env_state, rs.obs, rs.key)
        learn = jax.jit(lambda lr, t, o, k: (algo.learn(lr, t, o, k)[0], t, o, jax.random.split(k)[0]))
        out["learn_s"] = seconds_per_call(learn, (rs.learner, traj, rs.obs, rs.key), seconds / 2, thread=True)
    return out


def smoothed_success(history: list[dict], window: int) -> float:
    recent = history[-window:]
    return sum(h["success_rate"] for h in recent) / max(len(recent), 1)


def time_to_target(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, target: float,
                   window: int = 5, progress: bool = True) -> dict:
    """A fresh run until the training success rate, averaged over `window` updates, reaches
    `target` (or cfg.updates run out)."""
    with tempfile.TemporaryDirectory() as tmp:
        history = train(sc, cfg, safety, Path(tmp) / "run", progress=progress,
                        stop_when=lambda h: len(h) >= window and smoothed_success(h, window) >= target)
    reached = len(history) >= window and smoothed_success(history, window) >= target
    last = history[-1]
    return {"target": target, "reached": reached, "updates": last["update"], "wall_s": last["wall_s"],
            "agent_steps": last["agent_steps"], "success_rate": smoothed_success(history, window)}
