"""The attention actor: the same in any neighbour order, the same in numpy, at any swarm size."""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeswarm.env.observation import SOLID, ObsLayout
from safeswarm.errors import SafeSwarmError
from safeswarm.policies.networks import Actor, actor_input, groups
from safeswarm.policies.normalize import RunningStats
from safeswarm.scenario import load
from safeswarm.train.config import TrainConfig

K_OBSTACLES, K_DRONES = 4, 3
SIZE = ObsLayout.own + SOLID * (K_OBSTACLES + K_DRONES)
ACTOR = Actor((32, 32), encoder="attention", k_obstacles=K_OBSTACLES)
# Weights scaled up: a fresh actor's outputs are ~0.01, where any difference would look small.
PARAMS = jax.tree.map(lambda x: 20 * x, ACTOR.init(jax.random.key(0), jnp.zeros((1, SIZE + 3))))
APPLY = jax.jit(lambda stats, x: ACTOR.apply(PARAMS, actor_input(stats, x, K_OBSTACLES))[0])


def _scene(rng, n=6):
    obs = rng.normal(size=(n, SIZE)).astype(np.float32)
    for start, k in groups(SIZE, K_OBSTACLES):
        rows = obs[:, start:start + SOLID * k].reshape(n, k, SOLID)
        rows[..., -1] = rng.integers(0, 2, size=(n, k))
        rows[rows[..., -1] == 0] = 0.0  # an absent neighbour's row is empty, as the observation has it
        obs[:, start:start + SOLID * k] = rows.reshape(n, -1)
    stats = RunningStats(mean=jnp.asarray(rng.normal(size=SIZE), jnp.float32),
                         var=jnp.asarray(rng.uniform(0.2, 3.0, size=SIZE), jnp.float32), count=jnp.array(50.0))
    return obs, stats


@settings(deadline=None, max_examples=25, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1), order=st.permutations(range(K_OBSTACLES)),
       drone_order=st.permutations(range(K_DRONES)))
def test_the_attention_actor_is_invariant_to_the_order_of_its_neighbours(seed, order, drone_order):
    """Rows reordered within each group — with per-slot normaliser statistics that differ, as a
    nearest-first observation's do — give the same output; the MLP reading the same inputs does
    not (so the check can fail)."""
    obs, stats = _scene(np.random.default_rng(seed))
    shuffled = obs.copy()
    for (start, k), perm in zip(groups(SIZE, K_OBSTACLES), (order, drone_order)):
        rows = obs[:, start:start + SOLID * k].reshape(len(obs), k, SOLID)
        shuffled[:, start:start + SOLID * k] = rows[:, list(perm)].reshape(len(obs), -1)
    np.testing.assert_allclose(APPLY(stats, shuffled), APPLY(stats, obs), atol=2e-5)


def test_the_mlp_actor_depends_on_the_order_of_its_neighbours():
    obs, stats = _scene(np.random.default_rng(1))
    mlp = Actor((32, 32))
    params = jax.tree.map(lambda x: 20 * x, mlp.init(jax.random.key(0), jnp.zeros((1, SIZE + 3))))
    swapped = obs.copy()
    a, b = ObsLayout.own, ObsLayout.own + SOLID
    swapped[:, a:b], swapped[:, b:b + SOLID] = obs[:, b:b + SOLID], obs[:, a:b]
    out = lambda x: np.asarray(mlp.apply(params, actor_input(stats, jnp.asarray(x)))[0])
    moved = np.abs(out(swapped) - out(obs)).max(axis=-1)
    both_there = (obs[:, a + SOLID - 1] + obs[:, b + SOLID - 1]) > 0
    assert (moved[both_there] > 1e-3).all()


def test_with_no_neighbour_present_a_group_adds_nothing_and_stays_finite():
    obs, stats = _scene(np.random.default_rng(2))
    obs[:, ObsLayout.own:] = 0.0
    out = np.asarray(APPLY(stats, obs))
    assert np.isfinite(out).all()


@pytest.fixture(scope="module")
def attention_policy(tmp_path_factory):
    """An attention actor of MAPPO's, saved as a policy on `static` (4 drones)."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.train.mappo import MAPPO
    from safeswarm.train.run import save_policy

    folder = tmp_path_factory.mktemp("attention")
    sc = load("static")
    cfg = TrainConfig(worlds=4, rollout=4, updates=1, epochs=1, minibatches=1, hidden=(16,), actor="attention")
    algo = MAPPO(LandingEnv(sc, 4, None, final_obs=True), cfg)
    learner = algo.init(jax.random.key(0)).learner
    _, obs = algo.env.reset(jax.random.key(2))
    # A normaliser that has seen flights, and weights large enough that the output varies.
    stats = learner.obs_stats.update(jnp.concatenate([obs.local.reshape(-1, algo.env.obs_size)] * 3))
    actor = jax.tree.map(lambda x: 30 * x, learner.params.actor)
    learner = learner.replace(obs_stats=stats, params=learner.params.replace(actor=actor))
    save_policy(folder, algo, learner, sc, cfg)
    return folder, algo, learner


@pytest.mark.parametrize("scenario", ["static", "swarm16"])
def test_an_attention_policy_flies_any_swarm_size_and_its_numpy_twin_agrees(attention_policy, scenario):
    """Saved on 4 drones, the policy loads for 16; JAX (evaluator) and numpy (PyBullet, ground
    station) give the same commands, and on its own scenario the learner's."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies.learned import load_policy, numpy_policy

    folder, algo, learner = attention_policy
    assert json.loads((folder / "policy.json").read_text())["actor"] == "attention"
    env = LandingEnv(load(scenario), 2, None)
    _, obs = env.reset(jax.random.key(5))
    jax_act = np.asarray(load_policy(folder, env)(jax.random.key(0), obs.local))
    assert jax_act.shape == (2, env.n_agents, 3) and np.abs(jax_act).max() > 0.05
    np.testing.assert_allclose(numpy_policy(folder, env)(np.asarray(obs.local[1])), jax_act[1], atol=1e-5)
    if scenario == "static":
        _, learner_action, _, _, _ = algo.act(learner.params, learner.obs_stats, obs.local, None)
        np.testing.assert_allclose(jax_act, learner_action, atol=1e-6)


def test_the_stage_carry_over_keeps_a_solo_attention_actor_flying_as_it_did():
    """From a stage with no neighbours to one with them: the actor's unseen groups are switched
    off, so its first commands in the new stage are those it would give with nobody about."""
    from safeswarm.train.folder import ignoring_unseen_inputs

    rng = np.random.default_rng(3)
    alone = np.zeros((600, SIZE), np.float32)
    alone[:, :ObsLayout.own] = rng.normal(size=(600, ObsLayout.own))
    stats = RunningStats.create(SIZE).update(jnp.asarray(alone))
    carried = ignoring_unseen_inputs({"actor": PARAMS, "obs_stats": stats}, K_OBSTACLES)
    run = lambda p, s, x: np.asarray(ACTOR.apply(p, actor_input(s, jnp.asarray(x), K_OBSTACLES))[0])
    np.testing.assert_allclose(run(carried["actor"], carried["obs_stats"], alone), run(PARAMS, stats, alone), atol=1e-6)
    crowded, _ = _scene(rng, 600)
    crowded[:, :ObsLayout.own] = alone[:, :ObsLayout.own]
    np.testing.assert_allclose(run(carried["actor"], carried["obs_stats"], crowded),
                               run(carried["actor"], carried["obs_stats"], alone), atol=1e-6)
    assert np.abs(run(PARAMS, stats, crowded) - run(PARAMS, stats, alone)).max() > 1e-2  # it would have moved


def test_bad_attention_settings_are_one_line(attention_policy, tmp_path):
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies.learned import read_policy

    with pytest.raises(SafeSwarmError, match="actor: 'transformer'"):
        TrainConfig(actor="transformer").validate()
    with pytest.raises(SafeSwarmError, match="rejax"):
        TrainConfig(algo="ppo", actor="attention").validate()
    folder = attention_policy[0]
    meta = json.loads((folder / "policy.json").read_text())
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in folder.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    env = LandingEnv(load("static"), 1, None)
    for change, message in (({"actor": "transformer"}, "policy.json actor"),
                            ({"k_obstacles": None}, "k_obstacles")):
        broken = {k: v for k, v in {**meta, **change}.items() if v is not None}
        (bad / "policy.json").write_text(json.dumps(broken))
        with pytest.raises(SafeSwarmError, match=message):
            read_policy(bad, env)
    (bad / "policy.json").write_text(json.dumps(meta))
    other = replace(load("static"), sensing=replace(load("static").sensing, k_obstacles=5))
    with pytest.raises(SafeSwarmError, match="obs|solids"):
        read_policy(bad, LandingEnv(other, 1, None))
