"""The paper's single-agent baselines, PPO and TD3, from rejax, on one drone's landing.

rejax (a maintained JAX library: the whole training loop is one jitted program over vmapped
gymnax environments) trains on `env.gymnax_env.SingleDroneLanding`; this module only runs it in
a run folder like MAPPO's: `updates` chunks of `worlds × rollout` environment steps, a
checkpoint of rejax's whole train state after each `checkpoint_every` (plain arrays + JSON, so
a killed run resumes where it was), a metrics line per chunk, and the actor converted into our
policy format, so `--policy RUN` flies it anywhere MAPPO's policies fly — in the fast
simulator, in PyBullet, at the ground station, one copy per drone in a swarm.

Each evaluated chunk's metrics come from our own evaluator on `EVAL_EPISODES` fresh episodes of
the training scenario with the deterministic policy (rejax's own evaluation reports returns
only). The run folder's policy is the best of those evaluations, not the latest: TD3 here
learns to land and forgets it again within a run, and a run should end with what it found.
The evaluator's episodes come from their own seed stream (the run's seed + 10,000), never the
held-out stream (seed 0) that `safeswarm eval` and the shipped figures use.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp

from safeswarm.env.gymnax_env import SingleDroneLanding
from safeswarm.env.landing_env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.policies import checkpoint
from safeswarm.policies.networks import ACTOR_INPUT
from safeswarm.policies.normalize import RunningStats
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario.spec import Scenario
from safeswarm.train import curriculum
from safeswarm.train.config import SINGLE_AGENT, TrainConfig
from safeswarm.train.folder import (
    RunRecord,
    check_init_actor,
    describe_plan,
    ignoring_unseen_inputs,
    prepare_folder,
    resumed_course,
    resumed_history,
    resumed_stage,
)

EVAL_EPISODES = 256


def make_algo(cfg: TrainConfig, env: SingleDroneLanding):
    """rejax's PPO or TD3 for `cfg`, with tanh hidden layers and observation normalisation (so
    its actor is our actor). One chunk of training = worlds × rollout environment steps.

    Rewards are scaled by their running return's spread, as MAPPO normalises its value targets:
    the touchdown bonuses make unscaled returns of order 100, and a critic fitting those under
    gradient clipping lags far behind the actor."""
    from rejax import PPO, TD3

    chunk = cfg.worlds * cfg.rollout
    common = dict(env=env, total_timesteps=chunk, eval_freq=chunk, skip_initial_evaluation=True,
                  learning_rate=cfg.lr, gamma=cfg.gamma, max_grad_norm=cfg.max_grad_norm,
                  normalize_observations=True, normalize_rewards=True)
    if cfg.algo == "ppo":
        return PPO.create(**common, num_envs=cfg.worlds, num_steps=cfg.rollout, num_epochs=cfg.epochs,
                          num_minibatches=cfg.minibatches, gae_lambda=cfg.gae_lambda, clip_eps=cfg.clip,
                          vf_coef=cfg.value_coef, ent_coef=cfg.entropy,
                          agent_kwargs={"activation": "tanh", "hidden_layer_sizes": tuple(cfg.hidden)})
    # rejax fixes TD3's actor and critic at 64 x 64: `hidden` does not apply. Only the actor
    # becomes our policy, so only it needs our tanh layers; the critic keeps rejax's default.
    return TD3.create(**common, num_envs=cfg.worlds, actor_kwargs={"activation": "tanh"},
                      num_epochs=max(1, cfg.epochs), batch_size=256,
                      buffer_size=max(131_072, 4 * chunk), fill_buffer=min(8_192, 4 * chunk))


def init_state(algo, key):
    """rejax's initial train state with float reward statistics: rejax 0.1.3 starts them as the
    Python ints 0 and 1, and its own training scan then refuses the int32 carry it gets back
    as float32."""
    ts = algo.init_state(key)
    rms = ts.rew_rms_state
    return ts.replace(rew_rms_state=rms.replace(mean=jnp.asarray(rms.mean, jnp.float32),
                                                var=jnp.asarray(rms.var, jnp.float32)))


def _dense(p) -> tuple[jax.Array, jax.Array]:
    return jnp.asarray(p["kernel"]), jnp.asarray(p["bias"])


def to_policy_tree(algo, ts, obs_size: int) -> tuple[dict, list[int], str]:
    """rejax's actor as our policy tree ({"actor", "obs_stats"}), its hidden sizes and its
    output ("tanh" for TD3's squashed output, "clip" for PPO's clipped Gaussian mean).

    rejax normalises all of its inputs; ours normalises the observation and reads the close-up
    pad view raw. The view's normalisation is affine, so it folds into the first layer exactly."""
    params = ts.actor_ts.params["params"]
    if "features" in params:  # PPO: GaussianPolicy(features MLP, action_mean)
        layers = [_dense(params["features"][f"Dense_{i}"]) for i in range(len(params["features"]))]
        layers.append(_dense(params["action_mean"]))
        log_std, squash = jnp.asarray(params["action_log_std"]), "clip"
    else:  # TD3: DeterministicPolicy, Dense layers then tanh
        layers = [_dense(params[f"Dense_{i}"]) for i in range(len(params))]
        log_std, squash = jnp.zeros(3), "tanh"
    rms = ts.obs_rms_state
    mean, var = jnp.asarray(rms.mean), jnp.asarray(rms.var)
    std = jnp.sqrt(var + 1e-8)
    w0, b0 = layers[0]
    fine_mean, fine_std = mean[obs_size:], std[obs_size:]
    w_fine = w0[obs_size:] / fine_std[:, None]
    b0 = b0 - (fine_mean / fine_std) @ w0[obs_size:]
    layers[0] = (jnp.concatenate([w0[:obs_size], w_fine]), b0)
    mlp = {f"Dense_{i}": {"kernel": w, "bias": b} for i, (w, b) in enumerate(layers)}
    stats = RunningStats(mean=mean[:obs_size], var=var[:obs_size], count=jnp.asarray(rms.count, jnp.float32))
    hidden = [int(w.shape[1]) for w, _ in layers[:-1]]
    return {"actor": {"params": {"MLP_0": mlp, "log_std": log_std}}, "obs_stats": stats}, hidden, squash


def from_policy_tree(algo, ts, tree: dict, obs_size: int):
    """`ts` with rejax's actor (PPO's, or TD3's and its target copy) and observation normaliser
    set to our policy tree: the inverse of `to_policy_tree`. The close-up pad view, which ours
    reads raw, gets rejax's normaliser at mean 0 and variance 1, so the first layer carries over
    unchanged."""
    mlp = tree["actor"]["params"]["MLP_0"]
    layers = [dict(mlp[f"Dense_{i}"]) for i in range(len(mlp))]
    td3 = "features" not in ts.actor_ts.params["params"]
    if td3:
        params = {f"Dense_{i}": layer for i, layer in enumerate(layers)}
    else:
        params = {"features": {f"Dense_{i}": layer for i, layer in enumerate(layers[:-1])},
                  "action_mean": layers[-1], "action_log_std": tree["actor"]["params"]["log_std"]}
    stats = tree["obs_stats"]
    fine = ts.obs_rms_state.mean.shape[0] - obs_size
    # rejax divides by sqrt(var + 1e-8): a variance of 1 - 1e-8 makes that exactly 1.
    rms = ts.obs_rms_state.replace(mean=jnp.concatenate([stats.mean, jnp.zeros(fine)]),
                                   var=jnp.concatenate([stats.var, jnp.full(fine, 1.0 - 1e-8)]),
                                   count=jnp.asarray(stats.count, jnp.float32))
    ts = ts.replace(actor_ts=ts.actor_ts.replace(params={"params": params}), obs_rms_state=rms)
    return ts.replace(actor_target_params={"params": params}) if td3 else ts


def start_actor_from(folder: Path, algo, ts, env: LandingEnv, cfg: TrainConfig):
    """rejax's train state with the actor and normaliser of the policy in `folder`, trained by
    the same learner (a curriculum: e.g. `single`, then `obstacles`); the critic, the
    optimisers and (TD3's) replay buffer start afresh."""
    from safeswarm.policies.learned import read_policy

    tree, meta = read_policy(folder, env)
    if meta.get("algo") != cfg.algo:
        raise SafeSwarmError(f"init_actor {folder}: a single-agent run starts from a policy of its own learner "
                             f"(this run: {cfg.algo}, the policy: {meta.get('algo')})")
    hidden = to_policy_tree(algo, ts, env.obs_size)[1]  # this run's actor (rejax's TD3: always 64 x 64)
    if list(meta["hidden"]) != hidden:
        raise SafeSwarmError(f"init_actor {folder}: its actor has hidden {meta['hidden']}; "
                             f"this run needs {hidden}")
    return from_policy_tree(algo, ts, ignoring_unseen_inputs(tree), env.obs_size)


def save_policy(out: Path, algo, ts, sc: Scenario, cfg: TrainConfig, obs_size: int, extra: dict | None = None) -> None:
    tree, hidden, squash = to_policy_tree(algo, ts, obs_size)
    meta = {"kind": "policy", "scenario": sc.name, "obs_size": obs_size, "k_obstacles": sc.sensing.k_obstacles,
            "k_drones": sc.sensing.k_drones, "max_speed": sc.max_speed, "hidden": hidden, "barriernet": False,
            "algo": cfg.algo, "actor_input": ACTOR_INPUT, "squash": squash, "trained_with": "rejax",
            "action_frame": cfg.action_frame, **(extra or {})}
    checkpoint.save(out, "policy", tree, meta)


def _evaluator(sc: Scenario, safety: SafetyConfig | None, cfg: TrainConfig, algo, ts, episodes: int, seed: int):
    """ts → the evaluator's summary of `episodes` deterministic episodes of the training scenario."""
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.evaluation.summary import summarize
    from safeswarm.policies.learned import learned_policy

    env = LandingEnv(sc, episodes, safety)
    _, hidden, squash = to_policy_tree(algo, ts, env.obs_size)  # the shapes, fixed for the run
    meta = {"hidden": hidden, "barriernet": False, "max_speed": sc.max_speed, "squash": squash,
            "action_frame": cfg.action_frame}

    def metrics(ts):  # the parameters are arguments of the episodes' program: it compiles once
        tree, _, _ = to_policy_tree(algo, ts, env.obs_size)
        return summarize(run_episodes(env, learned_policy(meta, tree), episodes, seed, progress=False))
    return metrics


def with_learning_rate(ts, tx):
    """`ts` whose actor and critic step with `tx` (rejax's chain(clip, adam) at another learning
    rate): Adam's moments are the same arrays whatever the rate, so they carry over."""
    for name in ("actor_ts", "critic_ts"):
        old = getattr(ts, name)
        if jax.tree_util.tree_structure(tx.init(old.params)) != jax.tree_util.tree_structure(old.opt_state):
            raise SafeSwarmError("rejax's optimiser is not chain(clip, adam): cannot lower its learning rate")
        ts = ts.replace(**{name: old.replace(tx=tx)})
    return ts


def _stage_learner(stage: curriculum.Stage, index: int, cfg: TrainConfig, safety: SafetyConfig | None):
    """One stage's environment, rejax learner, fresh train state (its own key stream) and evaluator."""
    env = SingleDroneLanding(stage.scenario, safety, frame=cfg.frame)  # refuses more than one drone
    algo = make_algo(cfg, env)
    key = jax.random.key(cfg.seed) if index == 0 else jax.random.fold_in(jax.random.key(cfg.seed), index)
    ts = init_state(algo, key)
    evaluate = _evaluator(stage.scenario, safety, cfg, algo, ts, EVAL_EPISODES, cfg.seed + 10_000)
    return env, algo, ts, evaluate


def train_single_agent(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, out: Path,
                       progress: bool = True, stop_after: int | None = None, announce=None) -> list[dict]:
    """Run (or resume) up to `cfg.updates` chunks of rejax's PPO or TD3 in `out`, through the
    curriculum's stages toward `sc` as MAPPO's runs go (`train.run.train`): the same stages,
    gate, plateau rule and kept policy, judged on the evaluations (one every
    `checkpoint_every` chunks), the actor and normaliser carried from stage to stage."""
    import optax

    check_init_actor(cfg)
    plan = curriculum.stages(sc) if cfg.curriculum else [curriculum.Stage(sc.name, sc)]
    meta = checkpoint.read_meta(out, "checkpoint") if (out / "checkpoint.json").exists() else {}
    index = resumed_stage(out, meta, plan)
    env, algo, ts, evaluate = _stage_learner(plan[index], index, cfg, safety)
    if cfg.init_actor and not meta:
        ts = start_actor_from(Path(cfg.init_actor), algo, ts, env.env, cfg)
    prepare_folder(sc, cfg, safety, out)
    log_path = out / "metrics.jsonl"
    txs: dict[float, object] = {}

    def at_rate(ts, scale: float):
        if scale == 1.0:
            return ts
        if scale not in txs:  # one object per rate: the jitted step compiles once for each
            txs[scale] = optax.chain(optax.clip(cfg.max_grad_norm), optax.adam(learning_rate=cfg.lr * scale))
        return with_learning_rate(ts, txs[scale])

    start = int(meta.get("update", 0))
    history = resumed_history(log_path, start)
    course = resumed_course(out, plan, cfg, meta, history, every=cfg.checkpoint_every)
    if meta:
        ts, _ = checkpoint.load(out, "checkpoint", at_rate(ts, course.lr_scale))
    if announce is not None:
        announce(describe_plan(plan, cfg, every=cfg.checkpoint_every)
                 + (f" (finished: {course.finished})" if course.finished else ""))
    chunk = cfg.worlds * cfg.rollout
    step = jax.jit(lambda ts: algo.train(train_state=ts)[0])
    end = cfg.updates if stop_after is None else min(cfg.updates, start + stop_after)
    if course.finished:
        end = start
    with RunRecord(out, f"{cfg.algo} {sc.name}", cfg, plan, history, start, start * chunk, "chunk", progress) as record:
        for u in range(start, end):
            ts = step(ts)
            scored = (u + 1) % cfg.checkpoint_every == 0 or u + 1 == end
            m = record.stamp(u + 1, (u + 1) * chunk, course)
            keep, event = False, ""
            if scored:
                summary = evaluate(ts)
                m.update({k: math.nan if summary[k] is None else summary[k]
                          for k in ("success_rate", "drone_success_rate", "collision_rate", "precision_cm", "time_s")})
                keep, event = course.observe(m)
            record.write(m, course, ("success_rate", "collision_rate") if scored else ())
            if not scored:
                continue
            # The policy before the checkpoint that records it: killed in between, the resumed
            # run repeats this chunk exactly and writes the same policy again.
            if keep or course.index < len(plan) - 1:
                save_policy(out, algo, ts, plan[course.index].scenario, cfg, env.env.obs_size,
                            {"update": u + 1, "stage": course.index, **({"score": list(course.best), "selected":
                             f"best evaluated success, then touchdown error ({EVAL_EPISODES} episodes of "
                             f"{plan[course.index].name} per evaluation)"} if keep else {})})
            if event == "advance":  # the next stage: its own worlds, a fresh critic; the actor flies on
                tree = ignoring_unseen_inputs(to_policy_tree(algo, ts, env.env.obs_size)[0])
                env, algo, ts, evaluate = _stage_learner(plan[course.index], course.index, cfg, safety)
                ts = from_policy_tree(algo, ts, tree, env.env.obs_size)
                step = jax.jit(lambda ts, algo=algo: algo.train(train_state=ts)[0])
                record.advanced(u + 1, course)
            elif event == "drop":
                ts = at_rate(ts, course.lr_scale)
            checkpoint.save(out, "checkpoint", ts, record.checkpoint_meta(u + 1, sc, course, algo=cfg.algo))
            if course.finished:
                break
    return history


def check_single_agent(sc: Scenario, cfg: TrainConfig) -> None:
    if cfg.algo in SINGLE_AGENT and sc.n_drones != 1:
        raise SafeSwarmError(f"--algo {cfg.algo}: a single-agent learner flies one drone; scenario "
                             f"{sc.name} has {sc.n_drones} (try --scenario obstacles)")
    if cfg.algo in SINGLE_AGENT and cfg.barriernet:
        raise SafeSwarmError(f"--algo {cfg.algo}: BarrierNet gains are MAPPO's")

