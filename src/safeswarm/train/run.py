"""A training run in a folder: resolved config, metrics log, atomic checkpoints, resume, policy.

    OUT/config.json        the resolved training config, scenario and safety settings
    OUT/metrics.jsonl      one line per update
    OUT/checkpoint.json (+ checkpoint-*.npz)  the whole runner state (learner, environments, key)
    OUT/policy.json (+ policy-*.npz)          the actor and its normaliser, for `--policy OUT`
    OUT/tb/                TensorBoard events (`tensorboard --logdir OUT/tb`), x-axis agent-steps

The same command on a folder with a checkpoint resumes from it; since the checkpoint holds the
environments and the key too, the resumed run continues exactly as the uninterrupted one would.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from safeswarm.env.landing_env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.policies import checkpoint
from safeswarm.policies.networks import ACTOR_INPUT, shared_rows
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario.spec import Scenario
from safeswarm.train import curriculum
from safeswarm.train.config import TrainConfig
from safeswarm.train.folder import (
    RunRecord,
    check_init_actor,
    describe_plan,
    ignoring_unseen_inputs,
    prepare_folder,
    refuse_other_actor,
    resumed_course,
    resumed_history,
    resumed_stage,
)
from safeswarm.train.mappo import MAPPO, METRICS


def save_policy(out: Path, algo: MAPPO, learner, sc: Scenario, cfg: TrainConfig, extra: dict | None = None) -> None:
    tree = {"actor": learner.params.actor, "obs_stats": learner.obs_stats}
    meta = {**(extra or {}), "kind": "policy", "scenario": sc.name, "obs_size": algo.env.obs_size,
            "k_obstacles": sc.sensing.k_obstacles, "k_drones": sc.sensing.k_drones,
            "max_speed": sc.max_speed, "hidden": list(cfg.hidden), "barriernet": cfg.barriernet,
            "algo": cfg.algo, "actor_input": ACTOR_INPUT, "action_frame": cfg.action_frame,
            "actor": cfg.actor}
    checkpoint.save(out, "policy", tree, meta)


def start_actor_from(folder: Path, learner, env: LandingEnv, cfg: TrainConfig):
    """The learner with the actor and observation normaliser of the policy in `folder`."""
    from safeswarm.policies.learned import read_policy

    tree, meta = read_policy(folder, env)
    refuse_other_actor(folder, meta, cfg)
    # The optimiser starts afresh.
    tree = ignoring_unseen_inputs(tree, shared_rows(cfg.actor, env.scenario.sensing.k_obstacles))
    return learner.replace(params=learner.params.replace(actor=tree["actor"]), obs_stats=tree["obs_stats"])


def _stage_runner(stage: curriculum.Stage, index: int, cfg: TrainConfig, safety: SafetyConfig | None):
    """The environment, learner and fresh runner state of one stage (its own key stream)."""
    env = LandingEnv(stage.scenario, cfg.worlds // cfg.devices, safety, final_obs=True)
    algo = MAPPO(env, cfg, devices=cfg.devices)
    key = jax.random.key(cfg.seed) if index == 0 else jax.random.fold_in(jax.random.key(cfg.seed), index)
    return env, algo, algo.init(key)


def train(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, out: Path, progress: bool = True,
          stop_after: int | None = None, stop_when=None, announce=None) -> list[dict]:
    """Run (or resume) up to `cfg.updates` updates in `out`, through the curriculum's stages
    toward `sc` (`cfg.curriculum`; otherwise on `sc` alone); returns the metrics of every update
    done. The run ends early once the last stage stops improving (`cfg.patience`).

    `stop_after`: end this call after that many updates (the run stays resumable), for tests.
    `stop_when(history)`: end this call, checkpointed, as soon as it returns True (benchmarks).
    `announce(text)`: told the plan before the first update (the CLI prints it).
    """
    check_init_actor(cfg)
    if cfg.devices > len(jax.devices()):
        raise SafeSwarmError(f"devices: {cfg.devices} asked, JAX has {len(jax.devices())} "
                             "(the CLI's --devices sets them up before JAX starts)")
    plan = curriculum.stages(sc) if cfg.curriculum else [curriculum.Stage(sc.name, sc)]
    meta: dict = {}
    if (out / "checkpoint.json").exists():
        meta = checkpoint.read_meta(out, "checkpoint")
    index = resumed_stage(out, meta, plan)
    env, algo, rs = _stage_runner(plan[index], index, cfg, safety)
    if cfg.init_actor and not meta:
        rs = rs.replace(learner=start_actor_from(Path(cfg.init_actor), rs.learner, env, cfg))
    prepare_folder(sc, cfg, safety, out)
    log_path = out / "metrics.jsonl"
    if meta:
        rs, _ = checkpoint.load(out, "checkpoint", rs)
    history = resumed_history(log_path, int(rs.update))
    course = resumed_course(out, plan, cfg, meta, history)
    if announce is not None:
        announce(describe_plan(plan, cfg) + (f" (finished: {course.finished})" if course.finished else ""))
    start = int(rs.update)
    end = cfg.updates if stop_after is None else min(cfg.updates, start + stop_after)
    if course.finished:
        end = start

    steps = history[-1]["agent_steps"] if history else 0
    with RunRecord(out, f"train {sc.name}", cfg, plan, history, start, steps, "upd", progress) as record:
        for u in range(start, end):
            rs, metrics = algo.iterate(rs, course.lr_scale)
            steps += cfg.worlds * cfg.rollout * env.n_agents
            m = {k: float(v) for k, v in jax.device_get(metrics).items()}
            m.update(record.stamp(u + 1, steps, course))
            record.write(m, course, METRICS)
            stop = stop_when is not None and stop_when(history)
            # On the last stage the policy kept is the best so far: a late slump does not replace it.
            keep, event = course.observe(m)
            if keep:
                save_policy(out, algo, rs.learner, plan[course.index].scenario, cfg,
                            {"update": u + 1, "stage": course.index, "score": list(course.best),
                             "selected": f"best training success, then touchdown error, over {cfg.gate_window} "
                                         f"updates of {plan[course.index].name}"})
            if event == "advance":
                # The next stage: its own worlds, a fresh critic; the actor flies on.
                prev = rs.learner
                env, algo, rs = _stage_runner(plan[course.index], course.index, cfg, safety)
                carried = ignoring_unseen_inputs({"actor": prev.params.actor, "obs_stats": prev.obs_stats},
                                                 algo.shared_rows)
                rs = rs.replace(update=jnp.array(u + 1), learner=rs.learner.replace(
                    params=rs.learner.params.replace(actor=carried["actor"]), obs_stats=carried["obs_stats"]))
                record.advanced(u + 1, course)
            if (u + 1) % cfg.checkpoint_every == 0 or u + 1 == end or stop or event:
                checkpoint.save(out, "checkpoint", rs, record.checkpoint_meta(u + 1, sc, course))
                if course.index < len(plan) - 1 or event == "advance":  # an earlier stage's policy: the latest
                    save_policy(out, algo, rs.learner, plan[course.index].scenario, cfg,
                                {"update": u + 1, "stage": course.index})
            if stop or course.finished:
                break
    return history
