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

import contextlib
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from tensorboardX import SummaryWriter
from tqdm import tqdm

from safeswarm.env.landing_env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.files import write_text_atomic
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario import to_dict
from safeswarm.scenario.spec import Scenario
from safeswarm.train import checkpoint, curriculum
from safeswarm.train.config import SINGLE_AGENT, TrainConfig
from safeswarm.train.mappo import MAPPO, METRICS
from safeswarm.train.networks import ACTOR_INPUT


def _describe(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None) -> dict:
    from dataclasses import asdict

    return {"train": cfg.to_dict(), "scenario": to_dict(sc), "safety": None if safety is None else asdict(safety)}


def save_policy(out: Path, algo: MAPPO, learner, sc: Scenario, cfg: TrainConfig, extra: dict | None = None) -> None:
    tree = {"actor": learner.params.actor, "obs_stats": learner.obs_stats}
    meta = {**(extra or {}), "kind": "policy", "scenario": sc.name, "obs_size": algo.env.obs_size,
            "k_obstacles": sc.sensing.k_obstacles, "k_drones": sc.sensing.k_drones,
            "max_speed": sc.max_speed, "hidden": list(cfg.hidden), "barriernet": cfg.barriernet,
            "algo": cfg.algo, "actor_input": ACTOR_INPUT, "action_frame": cfg.action_frame}
    checkpoint.save(out, "policy", tree, meta)


def start_actor_from(folder: Path, learner, env: LandingEnv, cfg: TrainConfig):
    """The learner with the actor and observation normaliser of the policy in `folder`."""
    from safeswarm.policies.learned import read_policy

    tree, meta = read_policy(folder, env)
    _refuse_other_actor(folder, meta, cfg)
    tree = ignoring_unseen_inputs(tree)  # the optimiser starts afresh
    return learner.replace(params=learner.params.replace(actor=tree["actor"]), obs_stats=tree["obs_stats"])


def ignoring_unseen_inputs(tree: dict) -> dict:
    """A policy tree ({"actor", "obs_stats"}) made to start a run on a scenario with inputs it
    never saw vary (e.g. obstacles, for a policy learned without any): their running variance
    is ~0, and normalised by it they would arrive as +-10. They start at unit scale, and the
    first layer starts ignoring them, so the policy flies as it did and learns to use them."""
    stats = tree["obs_stats"]
    unseen = stats.var < 1e-6
    stats = stats.replace(mean=jnp.where(unseen, 0.0, stats.mean), var=jnp.where(unseen, 1.0, stats.var))
    actor = jax.tree_util.tree_map(lambda x: x, tree["actor"])
    first = actor["params"]["MLP_0"]["Dense_0"]
    keep = jnp.concatenate([~unseen, jnp.ones(first["kernel"].shape[0] - unseen.shape[0], bool)])
    first["kernel"] = first["kernel"] * keep[:, None]
    return {**tree, "actor": actor, "obs_stats": stats}


def _refuse_other_actor(folder, meta: dict, cfg: TrainConfig) -> None:
    if tuple(meta.get("hidden", ())) != tuple(cfg.hidden) or bool(meta.get("barriernet")) != cfg.barriernet:
        raise SafeSwarmError(f"init_actor {folder}: its actor has hidden {meta.get('hidden')} and barriernet "
                             f"{meta.get('barriernet')}; this run needs {list(cfg.hidden)} and {cfg.barriernet}")


def check_init_actor(cfg: TrainConfig) -> None:
    """Refuse a start policy that is not there, or (MAPPO, IPPO, marlander: an actor of the
    config's sizes) whose actor has other sizes, before anything is built or written; its
    arrays are read, and checked against the scenario, once the environment is built. (rejax's
    learners check their own sizes: TD3's actor is 64 x 64 whatever the config says.)"""
    if not cfg.init_actor:
        return
    path = Path(cfg.init_actor) / "policy.json"
    if not path.is_file():
        raise SafeSwarmError(f"init_actor {cfg.init_actor}: no policy.json there (a run folder or pretrained:NAME)")
    if cfg.algo not in SINGLE_AGENT:
        _refuse_other_actor(cfg.init_actor, checkpoint.read_meta(Path(cfg.init_actor), "policy"), cfg)


def prepare_folder(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, out: Path) -> None:
    """The run folder with its resolved config; refuses a folder that holds another run. Called
    once the start policy (if any) is accepted, so a refused start leaves no folder behind."""
    out.mkdir(parents=True, exist_ok=True)
    described = _describe(sc, cfg, safety)
    config_path = out / "config.json"
    if config_path.exists():
        try:
            previous = json.loads(config_path.read_text())
        except ValueError as e:
            raise SafeSwarmError(f"{config_path}: not readable ({e})") from None
        # The same run may be extended (more updates); anything else is another run. Runs from
        # before the pad-relative action flew in the world frame; runs from before the
        # per-world critic had MAPPO's agent critic.
        previous["train"].setdefault("action_frame", "world")
        previous["train"].setdefault("critic", "agent")
        previous["train"].setdefault("time_limit", "bootstrap")  # runs from before the option
        # Runs from before the curriculum trained on the scenario alone, to the end of their budget.
        for k, v in {"curriculum": False, "gate": 0.9, "gate_window": 5, "patience": 0, "lr_drops": 2}.items():
            previous["train"].setdefault(k, v)
        strip = lambda d: {**d, "train": {k: v for k, v in d["train"].items() if k != "updates"}}
        if strip(previous) != strip(json.loads(json.dumps(described))):
            raise SafeSwarmError(f"{out}: holds a run with another configuration; use a new --out")
    write_text_atomic(config_path, json.dumps(described, indent=2) + "\n")


def resumed_history(log_path: Path, done: int) -> list[dict]:
    """The metrics lines of a run's first `done` updates, those of its checkpoint; lines written
    after it were logged by the interrupted process and are redone, so the log is cut back to
    them (atomically)."""
    if not log_path.exists():
        return []
    history = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()][:done]
    write_text_atomic(log_path, "".join(json.dumps(h) + "\n" for h in history))
    return history


def resumed_course(out: Path, plan: list[curriculum.Stage], cfg: TrainConfig, meta: dict, history: list[dict],
                   every: int = 1) -> curriculum.Course:
    """Where the run in `out` stands on its stages, from its checkpoint's `meta`, its metrics
    lines and the score of the policy it kept on the last stage."""
    kept = checkpoint.read_meta(out, "policy") if (out / "policy.json").exists() else {}
    best = tuple(kept["score"]) if "score" in kept and kept.get("stage") == len(plan) - 1 else None
    return curriculum.Course(len(plan), cfg.gate, cfg.gate_window, cfg.patience, cfg.lr_drops, every=every,
                             history=history, index=int(meta.get("stage", 0)),
                             lr_scale=float(meta.get("lr_scale", 1.0)), best=best, finished=meta.get("finished"))


def _stage_runner(stage: curriculum.Stage, index: int, cfg: TrainConfig, safety: SafetyConfig | None):
    """The environment, learner and fresh runner state of one stage (its own key stream)."""
    env = LandingEnv(stage.scenario, cfg.worlds // cfg.devices, safety, final_obs=True)
    algo = MAPPO(env, cfg, devices=cfg.devices)
    key = jax.random.key(cfg.seed) if index == 0 else jax.random.fold_in(jax.random.key(cfg.seed), index)
    return env, algo, algo.init(key)


def describe_plan(plan: list[curriculum.Stage], cfg: TrainConfig, every: int = 1) -> str:
    """What a run will do, printed before it starts: its stages, gate, budget and end rule
    (`every`: updates between the learner's scores, as `curriculum.Course` has it)."""
    names = " -> ".join(st.name for st in plan)
    if every > 1:
        names += f" (judged on an evaluation every {every} updates)"
    gate = (f"; a stage is done at {cfg.gate:.0%} training success over {cfg.gate_window} updates once it "
            f"stops improving for {curriculum.STAGE_PATIENCE} updates (at most {curriculum.STAGE_SETTLE} past "
            "the gate)" if len(plan) > 1 else "")
    end = (f"; ends earlier once {plan[-1].name} has met the gate and its success, precision and landing time "
           f"stop improving for "
           f"{cfg.patience} updates after {cfg.lr_drops} learning-rate drop(s) (x1/3 each)" if cfg.patience else "")
    return f"stages: {names}{gate}; budget {cfg.updates} updates in all{end}"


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
    index = min(int(meta.get("stage", 0)), len(plan) - 1)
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

    bar = tqdm(total=cfg.updates, initial=start, unit="upd", disable=not progress, desc=f"train {sc.name}")
    t0 = time.perf_counter() - (history[-1]["wall_s"] if history else 0.0)
    steps = history[-1]["agent_steps"] if history else 0
    # Events past the checkpoint were written by the interrupted process and are redone: purge them.
    board = SummaryWriter(str(out / "tb"), purge_step=steps + 1)
    with open(log_path, "a") as log, contextlib.closing(board):
        for u in range(start, end):
            rs, metrics = algo.iterate(rs, course.lr_scale)
            m = {k: float(v) for k, v in jax.device_get(metrics).items()}
            steps += cfg.worlds * cfg.rollout * env.n_agents
            m.update(update=u + 1, agent_steps=steps, wall_s=time.perf_counter() - t0, stage=course.index,
                     stage_name=plan[course.index].name, lr_scale=course.lr_scale)
            history.append(m)
            log.write(json.dumps(m) + "\n")
            log.flush()
            for k in METRICS:
                if m[k] == m[k]:  # NaN (no landing to measure) is left out of the curves
                    board.add_scalar(f"train/{k}", m[k], steps)
            board.add_scalar("train/stage", course.index, steps)
            board.add_scalar("train/lr", cfg.lr * course.lr_scale, steps)
            bar.set_postfix(stage=f"{course.index + 1}/{len(plan)} {plan[course.index].name}",
                            success=f"{m['success_rate']:.0%}", collide=f"{m['collision_rate']:.0%}",
                            reward=f"{m['reward']:.3f}")
            bar.update(1)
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
                carried = ignoring_unseen_inputs({"actor": prev.params.actor, "obs_stats": prev.obs_stats})
                rs = rs.replace(update=jnp.array(u + 1), learner=rs.learner.replace(
                    params=rs.learner.params.replace(actor=carried["actor"]), obs_stats=carried["obs_stats"]))
                if progress:
                    tqdm.write(f"update {u + 1}: stage {course.index + 1}/{len(plan)}, {plan[course.index].name}")
            if (u + 1) % cfg.checkpoint_every == 0 or u + 1 == end or stop or event:
                board.flush()  # every event up to a checkpoint is on disk before it
                ck = {"update": u + 1, "scenario": sc.name, "stage": course.index,
                      "stage_name": plan[course.index].name, "lr_scale": course.lr_scale}
                if course.finished:
                    ck["finished"] = course.finished
                checkpoint.save(out, "checkpoint", rs, ck)
                if course.index < len(plan) - 1 or event == "advance":  # an earlier stage's policy: the latest
                    save_policy(out, algo, rs.learner, plan[course.index].scenario, cfg,
                                {"update": u + 1, "stage": course.index})
            if stop or course.finished:
                break
    bar.close()
    return history
