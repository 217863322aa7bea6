"""The single-agent baselines: rejax's PPO and TD3 on one drone, in our run folders and policy format."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safeswarm.env.gymnax_env import SingleDroneLanding
from safeswarm.errors import SafeSwarmError
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario import load
from safeswarm.train.config import TrainConfig


def _perturbed(algo, ts, key):
    """The initial train state with a non-trivial observation normaliser and actor, so the
    conversion is checked on something other than zeros and ones."""
    k1, k2, k3 = jax.random.split(key, 3)
    rms = ts.obs_rms_state
    rms = rms.replace(mean=jax.random.normal(k1, rms.mean.shape), var=jnp.exp(jax.random.normal(k2, rms.var.shape)))
    leaves, tree = jax.tree_util.tree_flatten(ts.actor_ts.params)
    keys = jax.random.split(k3, len(leaves))
    params = jax.tree_util.tree_unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    return ts.replace(obs_rms_state=rms, actor_ts=ts.actor_ts.replace(params=params))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["td3", "ppo"])
def test_rejax_actor_converts_exactly_into_our_policy_format(tmp_path, kind):
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies.learned import load_policy, numpy_policy
    from safeswarm.train.baselines import init_state, make_algo, save_policy

    sc = load("obstacles")
    env = SingleDroneLanding(sc, SafetyConfig())
    cfg = TrainConfig(algo=kind, worlds=4, rollout=8, minibatches=2, epochs=1).validate()
    algo = make_algo(cfg, env)
    ts = _perturbed(algo, init_state(algo, jax.random.key(0)), jax.random.key(1))
    save_policy(tmp_path, algo, ts, sc, cfg, env.env.obs_size)

    # Real observations (the raw local observation and the close-up pad view rejax reads).
    obs, s = env.reset(jax.random.key(2), env.default_params)
    lenv = LandingEnv(sc, 1, SafetyConfig())
    ours, ours_np = load_policy(tmp_path, lenv), numpy_policy(tmp_path, lenv)
    for k in range(5):
        obs, s, _, _, _ = env.step(jax.random.key(10 + k), s, jnp.array([0.3, -0.2, -0.4]), env.default_params)
        x = obs
        normed = algo.normalize_obs(ts.obs_rms_state, x)
        if kind == "td3":
            want = algo.actor.apply(ts.actor_ts.params, normed[None])[0]
        else:  # PPO flies its Gaussian's mean, clipped to the speed limit
            dist = algo.actor.apply(ts.actor_ts.params, normed[None], method="_action_dist")
            want = jnp.clip(dist.mean()[0], -sc.max_speed, sc.max_speed)
        local = x[: lenv.obs_size][None, None]
        got = ours(jax.random.key(0), local)[0, 0]
        got_np = ours_np(np.asarray(local[0]))
        np.testing.assert_allclose(got, want, atol=1e-4)
        np.testing.assert_allclose(got_np[0], want, atol=1e-4)


@pytest.mark.parametrize("kind", ["td3", "ppo"])
def test_our_policy_converts_back_into_rejax_and_starts_a_run_flying_as_it_did(tmp_path, kind):
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies import resolve
    from safeswarm.policies.learned import read_policy
    from safeswarm.train.baselines import from_policy_tree, init_state, make_algo, save_policy, start_actor_from

    sc = load("obstacles")
    env = SingleDroneLanding(sc, SafetyConfig())
    cfg = TrainConfig(algo=kind, worlds=4, rollout=8, minibatches=2, epochs=1).validate()
    algo = make_algo(cfg, env)
    fresh = init_state(algo, jax.random.key(0))
    ts = _perturbed(algo, fresh, jax.random.key(1))
    save_policy(tmp_path / "a", algo, ts, sc, cfg, env.env.obs_size)
    lenv = LandingEnv(sc, 3, SafetyConfig())
    _, obs = lenv.reset(jax.random.key(3))
    want = resolve(str(tmp_path / "a"), lenv)(jax.random.key(0), obs.local)

    back = from_policy_tree(algo, fresh, read_policy(tmp_path / "a", lenv)[0], env.env.obs_size)
    save_policy(tmp_path / "b", algo, back, sc, cfg, env.env.obs_size)
    np.testing.assert_allclose(resolve(str(tmp_path / "b"), lenv)(jax.random.key(0), obs.local), want, atol=1e-5)
    if kind == "td3":  # TD3's target actor starts as the actor, as rejax starts it
        jax.tree.map(np.testing.assert_array_equal, back.actor_target_params, back.actor_ts.params)

    # As a run's start (inputs the policy saw vary here, so nothing is masked): flies the same.
    started = start_actor_from(tmp_path / "a", algo, fresh, lenv, cfg)
    save_policy(tmp_path / "c", algo, started, sc, cfg, env.env.obs_size)
    np.testing.assert_allclose(resolve(str(tmp_path / "c"), lenv)(jax.random.key(0), obs.local), want, atol=1e-5)
    other = "ppo" if kind == "td3" else "td3"
    with pytest.raises(SafeSwarmError, match=f"its own learner.*this run: {other}, the policy: {kind}"):
        start_actor_from(tmp_path / "a", algo, fresh, lenv, TrainConfig(algo=other).validate())


def test_a_refused_start_policy_leaves_no_run_folder(tmp_path):
    from safeswarm.policies.pretrained import folder
    from safeswarm.train.baselines import train_single_agent

    cfg = TrainConfig(algo="ppo", worlds=4, rollout=8, minibatches=2, epochs=1, updates=1,
                      init_actor=str(folder("static"))).validate()  # MAPPO's policy, not PPO's
    with pytest.raises(SafeSwarmError, match="its own learner"):
        train_single_agent(load("obstacles"), cfg, SafetyConfig(), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_single_agent_learners_refuse_a_swarm(tmp_path):
    from safeswarm.train.baselines import check_single_agent

    with pytest.raises(SafeSwarmError, match="one drone.*static has 4"):
        check_single_agent(load("static"), TrainConfig(algo="ppo"))
    with pytest.raises(SafeSwarmError, match="one drone"):
        SingleDroneLanding(load("static"), None)


def test_the_baselines_scenario_shares_the_swarms_observation_layout():
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.world.layout import check_feasible

    one, swarm = load("obstacles"), load("static")
    check_feasible(one)  # raises below 95 % of layouts placed
    assert one.n_drones == 1 and one.obstacles.count == 2
    assert LandingEnv(one, 1).obs_size == LandingEnv(swarm, 1).obs_size


@pytest.mark.slow
def test_a_baseline_run_resumes_where_it_stopped_and_its_policy_flies(tmp_path):
    from safeswarm.train.baselines import train_single_agent

    sc = load("obstacles")
    cfg = TrainConfig(algo="ppo", worlds=8, rollout=8, minibatches=2, epochs=1, updates=2, checkpoint_every=1).validate()
    first = train_single_agent(sc, cfg, None, tmp_path, progress=False, stop_after=1)
    assert [h["update"] for h in first] == [1] and (tmp_path / "checkpoint.json").is_file()
    both = train_single_agent(sc, cfg, None, tmp_path, progress=False)  # resumes at update 2
    assert [h["update"] for h in both] == [1, 2] and json.dumps(both[0]) == json.dumps(first[0])  # NaN: no landing
    assert 0.0 <= both[1]["success_rate"] <= 1.0 and both[1]["agent_steps"] == 2 * 8 * 8
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies import resolve

    env = LandingEnv(load("static"), 2, SafetyConfig())  # a single-agent policy flies a swarm
    _, obs = env.reset(jax.random.key(0))
    act = resolve(str(tmp_path), env)(jax.random.key(1), obs.local)
    assert act.shape == (2, 4, 3) and bool(jnp.all(jnp.abs(act) <= sc.max_speed + 1e-6))


@pytest.mark.slow
def test_a_baseline_run_keeps_its_best_evaluated_policy_across_a_resume(tmp_path, monkeypatch):
    """The run folder's policy is the best-scoring evaluation's, not the latest; the best score
    lives in the policy's meta, so a resumed run compares against it. The evaluator is replaced
    by a scripted one (its success by update) to make the ranking known in advance."""
    from safeswarm.policies import checkpoint
    from safeswarm.train import baselines

    chunk = 4 * 8
    script = {1: 0.25, 2: 0.75, 3: 0.5, 4: 0.875}

    def fake_evaluator(*args, **kwargs):
        return lambda ts: {"success_rate": script[int(ts.global_step) // chunk], "drone_success_rate": 0.0,
                           "collision_rate": 0.0, "precision_cm": 2.0, "time_s": 3.0}

    monkeypatch.setattr(baselines, "_evaluator", fake_evaluator)
    sc = load("obstacles")
    cfg = TrainConfig(algo="ppo", worlds=4, rollout=8, minibatches=2, epochs=1, updates=4, checkpoint_every=1,
                      curriculum=False, gate_window=1, patience=0).validate()
    baselines.train_single_agent(sc, cfg, None, tmp_path, progress=False, stop_after=2)
    kept = checkpoint.read_meta(tmp_path, "policy")
    assert kept["update"] == 2 and kept["score"][0] == 0.75
    arrays = (tmp_path / kept["arrays"]).read_bytes()

    baselines.train_single_agent(sc, cfg, None, tmp_path, progress=False, stop_after=1)  # update 3: worse
    assert checkpoint.read_meta(tmp_path, "checkpoint")["update"] == 3
    assert checkpoint.read_meta(tmp_path, "policy") == kept and (tmp_path / kept["arrays"]).read_bytes() == arrays

    baselines.train_single_agent(sc, cfg, None, tmp_path, progress=False)  # update 4: better
    assert checkpoint.read_meta(tmp_path, "policy")["update"] == 4


@pytest.mark.slow
@pytest.mark.heavy
def test_a_baseline_goes_through_the_curriculum_drops_its_rate_ends_and_resumes_exactly(tmp_path, monkeypatch):
    """rejax's learners take MAPPO's path: the same stages (a stand-in gate, met at once), the
    learning-rate drop and the end on a plateau, shown in metrics.jsonl and the checkpoint; a run
    stopped part-way and resumed logs what the uninterrupted one did. TD3, whose state (a replay
    buffer, target networks) is the larger; PPO's loop is the same code."""
    kind = "td3"
    from safeswarm.train import baselines, curriculum

    monkeypatch.setattr(curriculum, "gate_met", lambda success, gate, window: True)
    monkeypatch.setattr(curriculum, "STAGE_SETTLE", 0)
    monkeypatch.setattr(baselines, "EVAL_EPISODES", 8)
    sc = load("obstacles")
    cfg = TrainConfig(algo=kind, worlds=4, rollout=8, minibatches=2, epochs=1, updates=12, checkpoint_every=1,
                      patience=1, lr_drops=1).validate()
    straight = baselines.train_single_agent(sc, cfg, None, tmp_path / "a", progress=False)
    names = [m["stage_name"] for m in straight]
    assert names[0] == "solo" and set(names[1:]) == {"obstacles"}
    assert sorted({round(m["lr_scale"], 6) for m in straight}) == [round(1 / 3, 6), 1.0] and len(straight) < 12
    meta = json.loads((tmp_path / "a" / "checkpoint.json").read_text())
    assert meta["finished"] == "plateau" and meta["stage_name"] == "obstacles"
    assert json.loads((tmp_path / "a" / "policy.json").read_text())["scenario"] == "obstacles"
    baselines.train_single_agent(sc, cfg, None, tmp_path / "b", progress=False, stop_after=3)
    resumed = baselines.train_single_agent(sc, cfg, None, tmp_path / "b", progress=False)
    strip = lambda h: json.dumps([{k: v for k, v in m.items() if k != "wall_s"} for m in h])  # NaN == NaN
    assert strip(resumed) == strip(straight)


@pytest.mark.slow
def test_rejax_ppo_learns_to_land_one_drone_within_minutes(tmp_path):
    """rejax's PPO from a fresh actor to landing on `single`, through the safety layer: our
    evaluator flies the converted policy on held-out episodes before training and after 70
    updates of 512 x 32 steps (under three minutes here)."""
    from dataclasses import replace

    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve
    from safeswarm.train.baselines import train_single_agent

    sc = load("single")
    cfg = TrainConfig(algo="ppo", worlds=512, rollout=32, updates=70, checkpoint_every=70, lr=3e-4,
                      curriculum=False).validate()
    train_single_agent(sc, replace(cfg, updates=1), SafetyConfig(), tmp_path / "before", progress=False)
    history = train_single_agent(sc, cfg, SafetyConfig(), tmp_path / "run", progress=False)
    env = LandingEnv(sc, 200, SafetyConfig())
    before = run_episodes(env, resolve(str(tmp_path / "before"), env), 200, seed=5, progress=False)
    after = run_episodes(env, resolve(str(tmp_path / "run"), env), 200, seed=5, progress=False)
    assert before["success"].mean() <= 0.1
    assert after["success"].mean() >= 0.8, (after["success"].mean(), history[-1])
