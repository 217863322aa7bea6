"""Learning machinery: GAE, the bounded action's density, checkpoints, resume."""

from __future__ import annotations

import json
from dataclasses import replace

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safeswarm.errors import SafeSwarmError
from safeswarm.policies import checkpoint
from safeswarm.policies.networks import entropy, log_prob, squashed_entropy
from safeswarm.scenario import load
from safeswarm.train.config import TrainConfig
from safeswarm.train.gae import gae
from safeswarm.train.run import train


def test_gae_by_hand_with_a_landing_and_a_truncation():
    # One agent, 4 steps: it lands at step 1 (terminal); a new episode starts at step 2 and is
    # cut off by the time limit at step 3 (bootstrap from the value of the state it ended in).
    g, lam = 0.9, 0.5
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    v = jnp.array([0.5, 1.0, 1.5, 2.0])
    terminal = jnp.array([False, True, False, False])
    done = jnp.array([False, True, False, True])
    truncated = jnp.array([False, False, False, True])
    final_v = jnp.array([0.0, 0.0, 0.0, 10.0])
    adv, ret = gae(r, v, jnp.array(7.0), terminal, truncated, done, final_v, g, lam)
    d3 = 4.0 + g * 10.0 - 2.0  # truncation: bootstrapped from the final state, not from 7.0
    d2 = 3.0 + g * 2.0 - 1.5
    d1 = 2.0 + 0.0 - 1.0  # landed: nothing follows
    d0 = 1.0 + g * 1.0 - 0.5
    want = [d0 + g * lam * d1, d1, d2 + g * lam * d3, d3]
    np.testing.assert_allclose(np.asarray(adv), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), np.asarray(adv) + np.asarray(v), rtol=1e-6)


def test_bounded_action_density_matches_distrax_and_integrates_to_one():
    mean, log_std, scale = jnp.array([0.3, -1.0, 2.0]), jnp.array([-0.5, 0.0, 0.4]), 1.5
    z = jnp.array([[0.1, -2.0, 3.0], [8.0, -9.0, 0.0]])
    ours = log_prob(z, mean, log_std, scale)
    squash = distrax.Block(distrax.Chain([distrax.ScalarAffine(0.0, scale), distrax.Tanh()]), 1)
    dist = distrax.Transformed(distrax.MultivariateNormalDiag(mean, jnp.exp(log_std)), squash)
    ref = dist.log_prob(scale * jnp.tanh(z[0]))
    np.testing.assert_allclose(np.asarray(ours[0]), np.asarray(ref), rtol=1e-4)
    assert np.isfinite(np.asarray(ours[1]))  # far in the tails, where 1 - tanh² underflows
    # A 1-D density over the bounded interval integrates to one.
    a = jnp.linspace(-scale + 1e-6, scale - 1e-6, 200_001)
    zz = jnp.arctanh(a / scale)[:, None]
    dens = jnp.exp(log_prob(zz, mean[:1], log_std[:1], scale))
    assert abs(float(jnp.trapezoid(dens, a)) - 1.0) < 1e-3


def test_squashed_entropy_is_the_bounded_actions_and_stops_rewarding_spread_past_saturation():
    mean, log_std = jnp.array([0.3, -1.0, 2.0]), jnp.array([-0.5, 0.0, 0.4])
    z = mean + jnp.exp(log_std) * jax.random.normal(jax.random.key(0), (200_000, 3))
    ours = float(jnp.mean(squashed_entropy(z, mean, log_std)))
    z64 = np.asarray(z, np.float64)  # the change of variables, naively, in double precision
    ref = float(entropy(log_std)) + float(np.mean(np.sum(np.log1p(-np.tanh(z64) ** 2), -1)))
    assert abs(ours - ref) < 1e-3
    assert ours < float(entropy(log_std))  # squashing only removes spread

    def h(ls):  # one axis, the same noise at every spread
        eps = jax.random.normal(jax.random.key(1), (50_000, 1))
        return jnp.mean(squashed_entropy(jnp.exp(ls) * eps, jnp.zeros(1), ls * jnp.ones(1)))
    assert float(jax.grad(h)(-1.0)) > 0  # narrow: more spread, more entropy
    assert float(jax.grad(h)(2.0)) < 0  # saturated: more spread only piles actions at the limits


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "n": {"k": jax.random.key(3), "c": jnp.array(4, jnp.int32)}}
    checkpoint.save(tmp_path, "ck", tree, {"update": 7})
    back, meta = checkpoint.load(tmp_path, "ck", tree)
    assert meta["update"] == 7
    np.testing.assert_array_equal(np.asarray(back["w"]), np.asarray(tree["w"]))
    assert (jax.random.key_data(back["n"]["k"]) == jax.random.key_data(tree["n"]["k"])).all()
    assert not list(tmp_path.glob("*.tmp*"))
    with pytest.raises(SafeSwarmError, match="shape"):
        checkpoint.load(tmp_path, "ck", {**tree, "w": jnp.zeros((3, 3))})
    # Killed after writing the next arrays but before their JSON: the last complete one loads.
    (tmp_path / "ck-8-abcdef.npz").write_bytes(b"half a file")
    back, meta = checkpoint.load(tmp_path, "ck", tree)
    assert meta["update"] == 7
    (tmp_path / meta["arrays"]).write_bytes(b"not a zip at all")
    with pytest.raises(SafeSwarmError, match="corrupt"):
        checkpoint.load(tmp_path, "ck", tree)
    # Arrays rewritten whole with one weight changed (a valid zip, the same names and shapes).
    checkpoint.save(tmp_path, "ck", tree, {"update": 10})
    name = json.loads((tmp_path / "ck.json").read_text())["arrays"]
    with np.load(tmp_path / name) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["['w']"] = arrays["['w']"] + 1e-3
    np.savez(tmp_path / name, **arrays)
    with pytest.raises(SafeSwarmError, match="digest"):
        checkpoint.load(tmp_path, "ck", tree)
    with pytest.raises(SafeSwarmError, match="no such checkpoint"):
        checkpoint.load(tmp_path, "missing", tree)
    # One flipped bit in a weight: refused (by the zip's CRC where NumPy reads to its end, else the digest).
    checkpoint.save(tmp_path, "ck", tree, {"update": 9})
    name = json.loads((tmp_path / "ck.json").read_text())["arrays"]
    data = bytearray((tmp_path / name).read_bytes())
    at = bytes(data).index(np.asarray(tree["w"]).tobytes()) + 5
    data[at] ^= 0x01
    (tmp_path / name).write_bytes(bytes(data))
    with pytest.raises(SafeSwarmError, match="corrupt"):
        checkpoint.load(tmp_path, "ck", tree)


def _scalars(folder, tag: str) -> dict[int, float]:
    """step -> value of one scalar in a folder of TensorBoard event files (TFRecord framing:
    length, its CRC, the Event proto, its CRC). A step written twice keeps its last value, as
    TensorBoard shows it; purged steps are dropped by the purge marker TensorBoard honours."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[int, float] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            if ev.HasField("session_log") and ev.session_log.status == ev.session_log.START:
                out = {s: v for s, v in out.items() if s < ev.step}
            for v in ev.summary.value:
                if v.tag == tag:
                    out[ev.step] = v.simple_value
    return out


TINY = TrainConfig(worlds=8, rollout=8, updates=4, epochs=1, minibatches=2, hidden=(16,), checkpoint_every=2)


def test_resume_continues_exactly_as_the_uninterrupted_run(tmp_path):
    sc = load("single")
    straight = train(sc, TINY, None, tmp_path / "a", progress=False)
    first = train(sc, TINY, None, tmp_path / "b", progress=False, stop_after=2)  # "killed" after 2
    resumed = train(sc, TINY, None, tmp_path / "b", progress=False)
    assert len(first) == 2 and len(resumed) == 4
    keys = ("reward", "value_loss", "policy_loss", "success_rate")
    for a, b in zip(straight, resumed):
        assert [a[k] for k in keys] == [b[k] for k in keys]
    log = [json.loads(l) for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [m["update"] for m in log] == [1, 2, 3, 4]
    # TensorBoard: the resumed run's events hold each update once, with the logged values.
    events = _scalars(tmp_path / "b" / "tb", "train/reward")
    assert sorted(events) == [m["agent_steps"] for m in log]
    np.testing.assert_allclose([events[m["agent_steps"]] for m in log], [m["reward"] for m in log], rtol=1e-6)
    with pytest.raises(SafeSwarmError, match="another configuration"):
        train(sc, replace(TINY, lr=TINY.lr / 2), None, tmp_path / "b", progress=False)


@pytest.mark.slow
def test_mappo_learns_to_land_one_drone_within_minutes(tmp_path):
    """From a fresh actor to landing: success of the deterministic policy on held-out
    evaluation episodes, before training and after 160 updates (about 1.5 minutes here), with
    the world critic (the agent critic, the default, learns from nothing in
    tests/test_curriculum.py)."""
    critic = "world"
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve
    from safeswarm.safety import SafetyConfig

    sc = load("single")
    cfg = TrainConfig(worlds=1024, rollout=16, updates=160, checkpoint_every=160, critic=critic)
    untrained = train(sc, replace(cfg, updates=1), SafetyConfig(), tmp_path / "before", progress=False)
    history = train(sc, cfg, SafetyConfig(), tmp_path / "run", progress=False)
    env = LandingEnv(sc, 200, SafetyConfig())
    # The policies' weights go in as arguments of one compiled program, not as constants of two.
    before = run_episodes(env, resolve(str(tmp_path / "before"), env), 200, seed=5, progress=False)
    after = run_episodes(env, resolve(str(tmp_path / "run"), env), 200, seed=5, progress=False)
    assert untrained and before["success"].mean() <= 0.1
    assert after["success"].mean() >= 0.8, (after["success"].mean(), history[-1])


@pytest.mark.slow
def test_two_devices_train_and_resume_exactly(tmp_path):
    assert len(jax.devices()) >= 2
    sc = load("single")
    two = replace(TINY, devices=2, worlds=16)
    straight = train(sc, two, None, tmp_path / "a", progress=False)
    train(sc, two, None, tmp_path / "b", progress=False, stop_after=2)
    resumed = train(sc, two, None, tmp_path / "b", progress=False)
    keys = ("reward", "value_loss", "policy_loss", "success_rate")
    assert [[m[k] for k in keys] for m in straight] == [[m[k] for k in keys] for m in resumed]
    with pytest.raises(SafeSwarmError, match="devices: must divide worlds"):
        replace(two, worlds=15, minibatches=1).validate()


@pytest.mark.slow
def test_the_world_critic_values_each_drone_from_one_pass_and_resumes_exactly_on_two_devices(tmp_path):
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.train.mappo import MAPPO

    sc = load("static")
    world = replace(TINY, critic="world", devices=2, worlds=16)
    algo = MAPPO(LandingEnv(sc, 8, None, final_obs=True), replace(world, devices=1))
    rs = algo.init(jax.random.key(0))
    # One pass over each world's state gives every drone its value; nothing reads a drone id.
    assert algo.critic_size == algo.env.state_size
    assert algo.value(rs.learner, rs.obs).shape == (8, sc.n_drones)
    # The heads are the drones': a drone's value moves with its own head's weights only.
    p = rs.learner.params
    out_bias = lambda path, x: x.at[2].add(1.0) if jax.tree_util.keystr(path).endswith("['Dense_1']['bias']") else x  # noqa: E731
    shifted = rs.learner.replace(params=p.replace(critic=jax.tree_util.tree_map_with_path(out_bias, p.critic)))
    dv = algo.value(shifted, rs.obs) - algo.value(rs.learner, rs.obs)
    assert np.all(np.abs(np.asarray(dv[:, 2])) > 0) and np.all(np.asarray(dv[:, [0, 1, 3]]) == 0)
    straight = train(sc, world, None, tmp_path / "a", progress=False)
    train(sc, world, None, tmp_path / "b", progress=False, stop_after=2)
    resumed = train(sc, world, None, tmp_path / "b", progress=False)
    keys = ("reward", "value_loss", "policy_loss", "success_rate")
    assert [[m[k] for k in keys] for m in straight] == [[m[k] for k in keys] for m in resumed]
    assert all(np.isfinite(m["value_loss"]) for m in straight)
    # A world-critic run folder refuses the agent critic (another run), and ippo has no centralised critic.
    with pytest.raises(SafeSwarmError, match="another configuration"):
        train(sc, replace(world, critic="agent"), None, tmp_path / "b", progress=False)
    with pytest.raises(SafeSwarmError, match="critic"):
        replace(world, algo="ippo").validate()


def test_hidden_widths_and_gae_lambda_are_checked_for_the_learner_they_reach():
    """--hidden and --gae-lambda set the MAPPO family's networks and advantages; rejax's TD3 has
    fixed networks and no advantage estimate, so either is refused there, as is a width beyond
    MAX_WIDTH or a lambda outside [0, 1]."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.train.config import MAX_WIDTH
    from safeswarm.train.mappo import MAPPO

    wide = replace(TINY, hidden=(64, 32), gae_lambda=0.98).validate()
    rs = MAPPO(LandingEnv(load("single"), 4, None, final_obs=True), wide).init(jax.random.key(0))
    widths = [leaf.shape[-1] for leaf in jax.tree.leaves(rs.learner.params.actor) if leaf.ndim == 2]
    assert widths[:2] == [64, 32]
    for bad, field in [(dict(hidden=(MAX_WIDTH + 1,)), "hidden"), (dict(hidden=()), "hidden"),
                       (dict(gae_lambda=1.5), "gae_lambda"), (dict(algo="td3", hidden=(32,)), "hidden"),
                       (dict(algo="td3", gae_lambda=0.9), "gae_lambda")]:
        with pytest.raises(SafeSwarmError, match=field):
            replace(TINY, **bad).validate()
    replace(TINY, algo="ppo", hidden=(32,), gae_lambda=0.9).validate()  # rejax's PPO takes both


def test_the_shipped_single_policy_loads_and_lands():
    """`pretrained:single` from the installed package, on held-out episodes: it must do what its
    origin.json says it did (100 % on 1,000 episodes), here on 50."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve
    from safeswarm.policies.pretrained import available, origin
    from safeswarm.safety import SafetyConfig

    assert "single" in available()
    assert origin("single")["command"].startswith("safeswarm train --scenario single")
    env = LandingEnv(load("single"), 50, SafetyConfig())
    m = run_episodes(env, resolve("pretrained:single", env), 50, seed=11, progress=False)
    assert m["success"].mean() >= 0.95 and not m["collisions"].any()
    assert np.nanmean(m["error"][m["success"]]) < 0.03  # metres: it lands near the centre


def test_init_actor_starts_from_another_policy_and_ignores_inputs_it_never_saw(tmp_path):
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.policies.learned import read_policy
    from safeswarm.train.mappo import MAPPO
    from safeswarm.train.run import start_actor_from

    cfg = replace(TINY, updates=2)
    train(load("single"), cfg, None, tmp_path / "single", progress=False)
    sc = load("static")
    env = LandingEnv(sc, cfg.worlds, None, final_obs=True)
    learner = MAPPO(env, cfg).init(jax.random.key(1)).learner
    started = start_actor_from(tmp_path / "single", learner, env, cfg)
    source, _ = read_policy(tmp_path / "single", env)
    unseen = np.asarray(source["obs_stats"].var) < 1e-6
    assert unseen.any() and not unseen.all()  # one drone alone never sees obstacles or drones
    k_new = np.asarray(started.params.actor["params"]["MLP_0"]["Dense_0"]["kernel"])
    k_old = np.asarray(source["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"])
    n = unseen.size
    assert np.all(k_new[:n][unseen] == 0.0)
    np.testing.assert_array_equal(k_new[:n][~unseen], k_old[:n][~unseen])
    np.testing.assert_array_equal(k_new[n:], k_old[n:])  # the close-up pad view is kept
    assert np.all(np.asarray(started.obs_stats.var)[unseen] == 1.0)
    with pytest.raises(SafeSwarmError, match="hidden"):
        start_actor_from(tmp_path / "single", learner, env, replace(cfg, hidden=(8,)))


def test_a_refused_start_policy_leaves_no_run_folder(tmp_path):
    from safeswarm.policies.pretrained import folder

    cfg = replace(TINY, init_actor=str(folder("single"))).validate()  # its actor is wider than TINY's
    with pytest.raises(SafeSwarmError, match="hidden"):
        train(load("single"), cfg, None, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_a_pad_frame_policy_flies_a_moving_pad_as_a_static_one_and_as_the_learner_did(tmp_path):
    """`action_frame: pad`: the actor reads its own velocity relative to its pad's and its output
    is added to the pad's velocity. So an actor that never saw a pad move (its pad-velocity
    inputs ignored, as a policy learned on static pads starts a run on moving ones), given a
    drone and its pad both moving by the same velocity, sends the command it sends for the
    static pad plus that velocity. The evaluator (JAX and numpy) sends what the learner's
    rollouts sent, and a world-frame policy with the same arrays ignores the pad's motion."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.env.observation import ObsLayout
    from safeswarm.policies.learned import load_policy, numpy_policy
    from safeswarm.train.mappo import MAPPO
    from safeswarm.train.run import save_policy

    sc = load("moving")
    env = LandingEnv(sc, 16, None, final_obs=True)
    cfg = replace(TINY, action_frame="pad")
    algo = MAPPO(env, cfg)
    learner = algo.init(jax.random.key(3)).learner
    # A large first layer, blind to the pad's velocity: a fresh actor's outputs are ~0.01 m/s.
    actor = jax.tree.map(lambda x: 40 * x, learner.params.actor)
    actor["params"]["MLP_0"]["Dense_0"]["kernel"] = actor["params"]["MLP_0"]["Dense_0"]["kernel"].at[ObsLayout.pad_vel].set(0.0)
    learner = learner.replace(params=learner.params.replace(actor=actor))
    save_policy(tmp_path / "pad", algo, learner, sc, cfg)
    save_policy(tmp_path / "world", algo, learner, sc, replace(cfg, action_frame="world"))
    pad, world = load_policy(tmp_path / "pad", env), load_policy(tmp_path / "world", env)
    act = lambda p, x: np.asarray(p(jax.random.key(0), x))

    _, obs = env.reset(jax.random.key(4))
    still = obs.local.at[..., ObsLayout.pad_vel].set(0.0)  # the same scene with the pads at rest
    shift = jnp.array([0.2, -0.15, 0.0])
    moving = still.at[..., ObsLayout.vel].add(shift).at[..., ObsLayout.pad_vel].set(shift)
    a_still = act(pad, still)
    assert 0.1 < np.abs(a_still).max() < sc.max_speed - 0.25  # not at the limit, where the clip would act
    np.testing.assert_allclose(act(pad, moving), a_still + np.asarray(shift), atol=1e-5)
    assert np.abs(act(world, moving) - a_still).max() > 0.05  # the world frame reads the drone's own speed

    local = obs.local
    assert np.abs(np.asarray(local[..., ObsLayout.pad_vel])).max() > 0.05  # the pads move
    _, learner_action, _, _, _ = algo.act(learner.params, learner.obs_stats, local, None)
    np.testing.assert_allclose(act(pad, local), learner_action, atol=1e-6)
    np.testing.assert_allclose(numpy_policy(tmp_path / "pad", env)(np.asarray(local[0])), act(pad, local)[0], atol=1e-5)
    with pytest.raises(SafeSwarmError, match="action_frame"):
        replace(TINY, action_frame="body").validate()


def test_the_time_limit_ends_the_episode_or_is_bootstrapped_as_asked(tmp_path):
    """Episodes cut off by a short time limit inside the rollout: the same flights either way,
    but the learner's targets at the cut differ (bootstrapped from the cut-off state's value, or
    nothing after it), so the update does."""
    sc = replace(load("single"), time_limit=0.2).validate()  # 5 policy steps; the rollout has 8
    boot = train(sc, replace(TINY, updates=1), None, tmp_path / "boot", progress=False)[0]
    end = train(sc, replace(TINY, updates=1, time_limit="end"), None, tmp_path / "end", progress=False)[0]
    assert boot["reward"] == end["reward"] and boot["episodes"] == end["episodes"] > 0
    assert boot["value_loss"] != end["value_loss"]
    assert json.loads((tmp_path / "end" / "config.json").read_text())["train"]["time_limit"] == "end"
    with pytest.raises(SafeSwarmError, match="time_limit"):
        replace(TINY, time_limit="never").validate()


@pytest.mark.slow
def test_a_barriernet_policy_flies_its_own_gains_everywhere(tmp_path, monkeypatch):
    """A BarrierNet actor picks the filter's class-K gains. The evaluator's JAX policy and the
    numpy policy (PyBullet, the ground station) give the filter the gains the learner's rollouts
    gave it, and the evaluator passes them to the environment's step."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import command_and_gains, resolve, resolve_numpy
    from safeswarm.safety import SafetyConfig
    from safeswarm.train.mappo import MAPPO
    from safeswarm.train.run import save_policy

    sc = load("static")
    env = LandingEnv(sc, 4, SafetyConfig(), final_obs=True)
    cfg = replace(TINY, barriernet=True)
    algo = MAPPO(env, cfg)
    learner = algo.init(jax.random.key(5)).learner
    # A fresh actor's logits are ~0 (gains mid-range): spread them so that a lost gain shows.
    actor = jax.tree.map(lambda x: 60 * x, learner.params.actor)
    learner = learner.replace(params=learner.params.replace(actor=actor))
    save_policy(tmp_path / "bn", algo, learner, sc, cfg)
    _, obs = env.reset(jax.random.key(6))
    _, action, gains, _, _ = algo.act(learner.params, learner.obs_stats, obs.local, None)
    assert float(jnp.std(gains)) > 0.05

    velocity, alpha = command_and_gains(jnp, env, resolve(str(tmp_path / "bn"), env)(jax.random.key(0), obs.local))
    np.testing.assert_allclose(velocity, action, atol=1e-5)
    np.testing.assert_allclose(alpha, gains, rtol=1e-5)
    np_velocity, np_alpha = resolve_numpy(str(tmp_path / "bn"), env)(None, np.asarray(obs.local))
    np.testing.assert_allclose(np_velocity, action, atol=1e-4)
    np.testing.assert_allclose(np_alpha, gains, rtol=1e-4)

    seen = []
    step_once = env.step_once

    def spy(s, a, alpha=None):
        seen.append(alpha)
        return step_once(s, a, alpha)

    monkeypatch.setattr(env, "step_once", spy)
    run_episodes(env, resolve(str(tmp_path / "bn"), env), 4, 0, progress=False)
    assert seen and all(a is not None and a.shape == (4, sc.n_drones, 3) for a in seen)


def test_correlated_exploration_noise_is_an_ar1_process_of_unit_variance_fresh_at_each_episode():
    """With `noise_correlation` rho, each drone's noise follows e' = rho e + sqrt(1 - rho^2) xi:
    unit variance, lag-one correlation rho, a fresh draw where a world's episode ended; the
    actions flown are the actor's mean plus its spread times that noise."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.train.mappo import MAPPO

    rho = 0.9
    sc = load("single")
    cfg = replace(TINY, worlds=256, rollout=64, noise_correlation=rho)
    algo = MAPPO(LandingEnv(sc, cfg.worlds, None, final_obs=True), cfg)
    rs = algo.init(jax.random.key(0))
    (_, _, last), traj = jax.jit(algo.rollout)(rs.learner, rs.env_state, rs.obs, rs.key, rs.noise)
    e = np.asarray(traj["noise"])  # (T, B, N, 3): after each step
    np.testing.assert_array_equal(np.asarray(last), e[-1])  # the next rollout starts where this one left off
    done = np.asarray(traj["done"])
    assert abs(e.var() - 1) < 0.05
    carried = ~done[1:]  # worlds whose episode went on from step t to t + 1
    lag = np.corrcoef(e[:-1][carried].ravel(), e[1:][carried].ravel())[0, 1]
    assert abs(lag - rho) < 0.03, lag
    # An episode's end draws afresh: uncorrelated with the noise before it (53 ends here: crashes,
    # and first episodes cut short at their random clock offsets).
    ended = done[1:]
    assert ended.sum() >= 40
    assert abs(np.corrcoef(e[:-1][ended].ravel(), e[1:][ended].ravel())[0, 1]) < 0.2
    # The actions flown: z = mean + std * the noise of the step (kept as is where the episode went on).
    from safeswarm.policies.networks import actor_input

    lr = rs.learner
    mean, log_std, _ = algo.actor.apply(lr.params.actor, actor_input(lr.obs_stats, traj["local"], algo.shared_rows))
    used = (np.asarray(traj["z"]) - np.asarray(mean)) / np.exp(np.asarray(log_std))
    np.testing.assert_allclose(used[~done], e[~done], atol=1e-4)
    with pytest.raises(SafeSwarmError, match="noise_correlation"):
        replace(cfg, noise_correlation=1.0).validate()
    with pytest.raises(SafeSwarmError, match="noise_correlation"):
        replace(cfg, algo="ppo").validate()
    # Off (the default): no noise state at all, so run folders and checkpoints are as before.
    assert MAPPO(LandingEnv(sc, 8, None, final_obs=True), TINY).init(jax.random.key(0)).noise is None


def test_the_agent_specific_critic_reads_the_global_state_and_the_drones_own_observation():
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.train.mappo import MAPPO

    sc = load("static")
    env = LandingEnv(sc, 4, None, final_obs=True)
    algo = MAPPO(env, replace(TINY, critic="specific"))
    rs = algo.init(jax.random.key(0))
    x = algo.critic_input(rs.obs)
    assert algo.critic_size == env.state_size + env.obs_size and x.shape == (4, sc.n_drones, algo.critic_size)
    np.testing.assert_array_equal(x[:, :, env.state_size:], rs.obs.local)
    for d in range(sc.n_drones):
        np.testing.assert_array_equal(x[:, d, :env.state_size], rs.obs.state)
    assert algo.value(rs.learner, rs.obs).shape == (4, sc.n_drones)
    with pytest.raises(SafeSwarmError, match="centralised critic"):
        replace(TINY, critic="specific", algo="ippo").validate()
