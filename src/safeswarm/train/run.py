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
from safeswarm.train import checkpoint
from safeswarm.train.config import SINGLE_AGENT, TrainConfig
from safeswarm.train.mappo import MAPPO, METRICS
from safeswarm.train.networks import ACTOR_INPUT


def _describe(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None) -> dict:
    from dataclasses import asdict

    return {"train": cfg.to_dict(), "scenario": to_dict(sc), "safety": None if safety is None else asdict(safety)}


def save_policy(out: Path, algo: MAPPO, learner, sc: Scenario, cfg: TrainConfig) -> None:
    tree = {"actor": learner.params.actor, "obs_stats": learner.obs_stats}
    meta = {"kind": "policy", "scenario": sc.name, "obs_size": algo.env.obs_size,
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
        strip = lambda d: {**d, "train": {k: v for k, v in d["train"].items() if k != "updates"}}
        if strip(previous) != strip(json.loads(json.dumps(described))):
            raise SafeSwarmError(f"{out}: holds a run with another configuration; use a new --out")
    write_text_atomic(config_path, json.dumps(described, indent=2) + "\n")


def train(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, out: Path, progress: bool = True,
          stop_after: int | None = None, stop_when=None) -> list[dict]:
    """Run (or resume) `cfg.updates` updates in `out`; returns the metrics of every update done.

    `stop_after`: end this call after that many updates (the run stays resumable), for tests.
    `stop_when(history)`: end this call, checkpointed, as soon as it returns True (benchmarks).
    """
    check_init_actor(cfg)
    if cfg.devices > len(jax.devices()):
        raise SafeSwarmError(f"devices: {cfg.devices} asked, JAX has {len(jax.devices())} "
                             "(the CLI's --devices sets them up before JAX starts)")
    env = LandingEnv(sc, cfg.worlds // cfg.devices, safety, final_obs=True)
    algo = MAPPO(env, cfg, devices=cfg.devices)
    rs = algo.init(jax.random.key(cfg.seed))
    if cfg.init_actor:
        rs = rs.replace(learner=start_actor_from(Path(cfg.init_actor), rs.learner, env, cfg))
    prepare_folder(sc, cfg, safety, out)
    log_path = out / "metrics.jsonl"
    history: list[dict] = []
    if (out / "checkpoint.json").exists():
        rs, _ = checkpoint.load(out, "checkpoint", rs)
        done = int(rs.update)
        if log_path.exists():  # lines written after the checkpoint are redone
            history = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()][:done]
        write_text_atomic(log_path, "".join(json.dumps(h) + "\n" for h in history))
    start = int(rs.update)
    end = cfg.updates if stop_after is None else min(cfg.updates, start + stop_after)
    steps_per_update = cfg.worlds * cfg.rollout * env.n_agents
    bar = tqdm(total=cfg.updates, initial=start, unit="upd", disable=not progress, desc=f"train {sc.name}")
    t0 = time.perf_counter()
    # Events past the checkpoint were written by the interrupted process and are redone: purge them.
    board = SummaryWriter(str(out / "tb"), purge_step=start * steps_per_update + 1)
    with open(log_path, "a") as log, contextlib.closing(board):
        for u in range(start, end):
            rs, metrics = algo.iterate(rs)
            m = {k: float(v) for k, v in jax.device_get(metrics).items()}
            m.update(update=u + 1, agent_steps=(u + 1) * steps_per_update, wall_s=time.perf_counter() - t0)
            history.append(m)
            log.write(json.dumps(m) + "\n")
            log.flush()
            for k in METRICS:
                board.add_scalar(f"train/{k}", m[k], m["agent_steps"])
            bar.set_postfix(success=f"{m['success_rate']:.0%}", collide=f"{m['collision_rate']:.0%}",
                            reward=f"{m['reward']:.3f}")
            bar.update(1)
            stop = stop_when is not None and stop_when(history)
            if (u + 1) % cfg.checkpoint_every == 0 or u + 1 == end or stop:
                board.flush()  # every event up to a checkpoint is on disk before it
                checkpoint.save(out, "checkpoint", rs, {"update": u + 1, "scenario": sc.name})
                save_policy(out, algo, rs.learner, sc, cfg)
            if stop:
                break
    bar.close()
    return history
