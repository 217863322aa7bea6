"""`safeswarm bench train`: end-to-end training throughput (rollout with the safety filter +
PPO update, agent-steps per second) on one and on two XLA host devices in the same run, and,
when asked, the wall time a fresh run takes to reach a target training success rate."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path
from statistics import median

import jax

from safeswarm.bench.timing import StepTimer, in_turns
from safeswarm.env.landing_env import LandingEnv
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario.spec import Scenario
from safeswarm.train.config import TrainConfig
from safeswarm.train.mappo import MAPPO
from safeswarm.train.run import start_actor_from, train


def throughput_timers(sc: Scenario, cfg: TrainConfig, devices: int, safety: SafetyConfig | None) -> dict:
    """Timers (`StepTimer`, threaded) of one configuration: whole MAPPO updates ("update_s"),
    and on one device also the rollout alone ("rollout_s": environment, filter, actor and
    critic forward passes) and the learner alone ("learn_s": GAE, the normalisers and the PPO
    epochs on one rollout's trajectory)."""
    cfg = replace(cfg, devices=devices).validate()
    env = LandingEnv(sc, cfg.worlds // devices, safety, final_obs=True)
    algo = MAPPO(env, cfg, devices=devices)
    rs = algo.init(jax.random.key(cfg.seed))
    if cfg.init_actor:
        rs = rs.replace(learner=start_actor_from(Path(cfg.init_actor), rs.learner, env, cfg))
    timers = {"update_s": StepTimer(lambda r: (algo.iterate(r)[0],), (rs,), thread=True)}
    if devices == 1:
        # One program, timed and then run once more for the learner's trajectory: it keeps
        # the trajectory as an output, as the update consumes it.
        rollout = jax.jit(lambda lr, s, o, k: (algo.rollout(lr, s, o, k), jax.random.split(k)[0]))

        def roll(lr, s, o, k):
            ((s, o, _), _), k = rollout(lr, s, o, k)
            return lr, s, o, k

        timers["rollout_s"] = StepTimer(roll, (rs.learner, rs.env_state, rs.obs, rs.key), thread=True)
        (_, traj), _ = rollout(rs.learner, rs.env_state, rs.obs, rs.key)
        learn = jax.jit(lambda lr, t, o, k: (algo.learn(lr, t, o, k)[0], t, o, jax.random.split(k)[0]))
        timers["learn_s"] = StepTimer(learn, (rs.learner, traj, rs.obs, rs.key), thread=True)
    return timers


def bench_throughput(sc: Scenario, cfg: TrainConfig, configs: list[tuple[str, int, int, str]], seconds: float,
                     safety: SafetyConfig | None, rounds: int = 3) -> list[dict]:
    """Agent-steps per second of each (critic, devices, epochs, actor) in `configs`, timed in
    `rounds` rounds, each round timing every configuration in turn for seconds / rounds (the
    rollout and the learner alone half that each): one row per configuration, figures from the
    median round, the best round's beside them."""
    timers, windows = {}, {}
    for c in configs:
        critic, d, epochs, actor = c
        for name, timer in throughput_timers(sc, replace(cfg, critic=critic, epochs=epochs, actor=actor), d,
                                             safety).items():
            timers[c + (name,)] = timer
            windows[c + (name,)] = seconds / rounds / (1 if name == "update_s" else 2)
    times = in_turns(timers, windows, rounds)
    steps = cfg.worlds * cfg.rollout * sc.n_drones
    rows = []
    for c in configs:
        critic, d, epochs, actor = c
        runs = times[c + ("update_s",)]
        row = {"critic": critic, "devices": d, "epochs": epochs, "actor": actor, "worlds": cfg.worlds,
               "drones": sc.n_drones, "rollout": cfg.rollout, "rounds": rounds, "update_s": median(runs),
               "update_s_rounds": runs, "agent_steps_per_s": steps / median(runs),
               "best_agent_steps_per_s": steps / min(runs)}
        for name in ("rollout_s", "learn_s"):
            if c + (name,) in times:
                row[name] = median(times[c + (name,)])
        rows.append(row)
    return rows


def smoothed_success(history: list[dict], window: int) -> float:
    recent = history[-window:]
    return sum(h["success_rate"] for h in recent) / max(len(recent), 1)


def time_to_target(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, target: float,
                   window: int = 5, progress: bool = True) -> dict:
    """A fresh run until the training success rate on `sc` itself (the curriculum's last stage),
    averaged over `window` updates, reaches `target` (or cfg.updates run out). The wall time
    counts from the run's first update, compilation of later stages included."""

    def on_target(h: list[dict]) -> bool:
        final = [m for m in h if m.get("stage_name", sc.name) == sc.name]
        return len(final) >= window and smoothed_success(final, window) >= target

    with tempfile.TemporaryDirectory() as tmp:
        history = train(sc, cfg, safety, Path(tmp) / "run", progress=progress, stop_when=on_target)
    reached = on_target(history)
    last = history[-1]
    return {"scenario": sc.name, "seed": cfg.seed, "target": target, "reached": reached, "updates": last["update"],
            "wall_s": last["wall_s"], "agent_steps": last["agent_steps"],
            "success_rate": smoothed_success(history, window),
            "stages": sorted({m.get("stage_name", sc.name) for m in history}, key=[m.get("stage_name", sc.name)
                                                                                 for m in history].index)}
