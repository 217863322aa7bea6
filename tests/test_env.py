import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from safeswarm.env import LandingEnv
from safeswarm.env.pettingzoo_env import SafeSwarmParallelEnv
from safeswarm.env.reward import funnel_distance, reward_terms
from safeswarm.evaluation.runner import run_episodes
from safeswarm.evaluation.stats import wilson
from safeswarm.evaluation.summary import summarize
from safeswarm.policies import resolve
from safeswarm.scenario import load
from safeswarm.scenario.spec import Reward


def test_each_reward_term_equals_a_hand_computation():
    spec = Reward(lam=0.3, eps=0.1, collision_penalty=-7.0, edge_penalty=-0.2, gamma=-0.05, landing_bonus=4.0,
                  precision_bonus=3.0, precision_scale=0.02, progress=1.5, approach_slope=0.0,
                  proximity_penalty=-2.0, proximity_range=0.8)
    rel_pad = jnp.array([[[1.0, 2.0, -0.5], [0.0, 0.0, 0.1]]])
    vel = jnp.array([[[0.3, 0.0, -0.4], [0.0, 0.1, 0.0]]])
    obstacles = jnp.array([[[[0.5, 0.0, 0.0], [0.0, 2.0, 0.0]], [[1.0, 1.0, 0.0], [0.1, 0.0, 0.0]]]])
    valid = jnp.array([[[True, True], [True, False]]])
    t = reward_terms(spec, rel_pad, vel, obstacles, valid, below=jnp.array([[True, False]]),
                     crashed_now=jnp.array([[False, True]]), landed_now=jnp.array([[True, False]]),
                     flying_before=jnp.array([[True, True]]),
                     rel_pad_before=jnp.array([[[1.0, 2.0, 0.5], [0.0, 0.3, 0.4]]]),
                     touchdown_error=jnp.array([[0.01, jnp.nan]]))
    d2 = np.array([1 + 4 + 0.25, 0.01])
    np.testing.assert_allclose(t.encourage[0], 0.3 / (d2 + 0.1), rtol=1e-6)
    alpha = np.array([1 / (0.25 + 0.1), 1 / (2 + 0.1)])  # nearest valid solid; the masked one is ignored
    v2 = np.array([0.09 + 0.16, 0.01])
    np.testing.assert_allclose(t.velocity[0], -0.05 * v2 * (alpha + 1 / (d2 + 0.1)), rtol=1e-6)
    np.testing.assert_allclose(t.edge[0], [-0.2, 0.0])
    np.testing.assert_allclose(t.penalty[0], [0.0, -7.0])
    np.testing.assert_allclose(t.landing[0], [4.0 + 3.0 * np.exp(-0.5), 0.0], rtol=1e-6)
    # Progress: the same distance before and after for the first drone, 0.5 m - 0.1 m closer for the second.
    np.testing.assert_allclose(t.progress[0], [0.0, 1.5 * 0.4], atol=1e-6)
    # Proximity: the nearest valid solid, 0.5 m and sqrt(2) m away; only the first is within 0.8 m.
    np.testing.assert_allclose(t.proximity[0], [-2.0 * (1 - 0.5 / 0.8) ** 2, 0.0], rtol=1e-6)
    np.testing.assert_allclose(t.total()[0], t.encourage[0] + t.velocity[0] + t.edge[0] + t.penalty[0]
                               + t.landing[0] + t.progress[0] + t.proximity[0])
    # The approach funnel: wanted height slope x horizontal distance, capped.
    funnel = Reward(approach_slope=1.0, approach_height=0.8)
    np.testing.assert_allclose(funnel_distance(funnel, jnp.array([[0.3, 0.4, 0.9], [3.0, 4.0, 0.8], [0.0, 0.0, 0.2]])),
                               [np.sqrt(0.25 + 0.16), 5.0, 0.2], rtol=1e-6)
    done = reward_terms(spec, rel_pad, vel, obstacles, valid, jnp.array([[True, True]]), jnp.array([[True, True]]),
                        jnp.array([[True, True]]), flying_before=jnp.array([[False, False]]))
    assert float(jnp.abs(done.total()).max()) == 0.0  # finished drones earn nothing


def test_observation_and_state_shapes_and_auto_reset():
    sc = load("static")
    env = LandingEnv(sc, 3)
    s, obs = env.reset(jax.random.key(0))
    assert obs.local.shape == (3, 4, env.obs_size) and obs.state.shape == (3, env.state_size)
    assert bool(obs.active.all())
    np.testing.assert_allclose(obs.local[..., 6:9], s.pad_pos + jnp.array([0, 0, sc.drones.height / 2])
                               - env.world.drone_pos(s), atol=1e-6)
    # Crash every drone into the floor: each episode ends, and its next observation is a new one.
    ended = np.zeros(3, bool)
    for _ in range(200):
        s, obs, reward, done, info = env.step(s, jnp.tile(jnp.array([0.0, 0.0, -1.0]), (3, 4, 1)))
        d = np.asarray(done)
        if d.any():
            assert np.all(np.asarray(info.terminated)[d])
            assert not np.asarray(info.final.success)[d].any()
            assert np.asarray(info.final.collisions)[d][..., 3].all()  # drone_floor, every drone
            assert np.all(np.asarray(s.step)[d] == 0) and np.asarray(obs.active)[d].all()
            r = np.asarray(reward)[d]  # the step's crashers pay the penalty, earlier crashers nothing
            assert np.all((r <= sc.reward.collision_penalty + 1.0) | (r == 0.0)) and (r < 0).any()
        ended |= d
        if ended.all():
            break
    assert ended.all()


def test_a_moving_pads_velocity_is_read_ahead_by_its_acceleration():
    """The actor (and the pad frame's feed-forward) reads a pad's velocity PAD_LEAD_S ahead:
    its velocity now plus its acceleration times the lead, the world's own closed form."""
    from safeswarm.env.observation import PAD_LEAD_S, ObsLayout

    env = LandingEnv(load("moving"), 8)
    s, obs = env.reset(jax.random.PRNGKey(3))
    for _ in range(10):
        s, obs, *_ = env.step(s, jnp.zeros((8, env.n_agents, 3)))
    acc = np.asarray(s.pad_acc)
    assert np.abs(acc).max() > 0.01  # the pads turn
    ahead = np.asarray(s.pad_vel) + PAD_LEAD_S * acc
    np.testing.assert_allclose(np.asarray(obs.local[..., ObsLayout.pad_vel]), ahead, atol=1e-6)


def test_pettingzoo_api():
    parallel_api_test(SafeSwarmParallelEnv(load("static")), num_cycles=60)


def test_apf_lands_most_drones_in_static():
    env = LandingEnv(load("static"), 64)
    m = run_episodes(env, resolve("apf", env), 64, seed=3, progress=False)
    s = summarize(m)
    assert s["drone_success_rate"] >= 0.7, s
    assert s["precision_cm"] < 3.0


def test_random_policy_fails_where_apf_succeeds():
    env = LandingEnv(load("single"), 32)
    apf = summarize(run_episodes(env, resolve("apf", env), 32, seed=0, progress=False))
    rnd = summarize(run_episodes(env, resolve("random", env), 32, seed=0, progress=False))
    assert apf["success_rate"] >= 0.9 and rnd["success_rate"] <= 0.1


def test_an_episode_counts_its_own_steps_not_its_batchs():
    # In a batch, worlds whose episode ended wait for the rest; their clock must stop with the
    # episode. A one-drone episode that lands ends at its touchdown step.
    sc = load("single")
    env = LandingEnv(sc, 16)
    m = run_episodes(env, resolve("apf", env), 16, seed=0, progress=False)
    landed = m["landed"][:, 0]
    assert landed.sum() >= 12 and len(set(m["steps"][landed].tolist())) > 1
    np.testing.assert_array_equal(m["steps"][landed], np.round(m["time"][landed, 0] * sc.policy_hz).astype(int))
    assert (m["steps"] <= sc.max_steps).all()


def test_two_devices_fly_the_same_episodes():
    # Each device flies its own share of the keys; an episode depends only on its key, so the
    # outcomes are one device's (figures to float rounding: the programs' shapes differ).
    sc = load("single")
    one = LandingEnv(sc, 16)
    two = LandingEnv(sc, 8)
    a = run_episodes(one, resolve("apf", one), 24, seed=2, progress=False)
    b = run_episodes(two, resolve("apf", two), 24, seed=2, progress=False, devices=2)
    for k in ("success", "landed", "collisions", "steps"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_allclose(a["error"], b["error"], atol=1e-4)


@pytest.mark.slow
def test_policies_of_different_kinds_fly_as_one_program_exactly_as_alone():
    # `one_program`: the potential field and two learned actors (MAPPO's tanh, PPO's clip)
    # switched by a parameter give each policy's own actions, and all the episodes they fly
    # compile one evaluation program, not three.
    from safeswarm.evaluation import runner
    from safeswarm.policies import one_program
    from safeswarm.safety import SafetyConfig

    env = LandingEnv(load("static"), 4, SafetyConfig())
    alone = [resolve(name, env) for name in ("pretrained:static", "pretrained:ppo-cbf", "apf")]
    together = one_program(alone)
    _, obs = env.reset(jax.random.key(3))
    for a, b in zip(alone, together):
        np.testing.assert_allclose(b(jax.random.key(0), obs.local), a(jax.random.key(0), obs.local), atol=1e-6)
    before = runner._run_batch._cache_size()
    flown = [run_episodes(env, policy, 4, seed=1, progress=False) for policy in together]
    assert runner._run_batch._cache_size() == before + 1
    apf = run_episodes(env, alone[2], 4, seed=1, progress=False)
    for k in ("success", "landed", "collisions", "steps"):
        np.testing.assert_array_equal(flown[2][k], apf[k], err_msg=k)
    # The two programs fuse differently: actions equal to float rounding (above) drift apart
    # over a whole flight by a fraction of a millimetre (0.15 mm seen, 2026-12-17).
    np.testing.assert_allclose(flown[2]["error"], apf["error"], atol=1e-3)


def test_a_recording_is_the_evaluators_own_episode():
    # The frames come from the evaluation's own program: episode 0 of a batch of 6, recorded,
    # ends as that episode's metrics say, and `record` (one world) shows the same flight.
    from safeswarm.evaluation.record import record, recording_of
    from safeswarm.evaluation.runner import run_recorded

    sc = load("static")
    env = LandingEnv(sc, 6)
    metrics, frames = run_recorded(env, resolve("apf", env), 6, seed=4, keep=1, progress=False)
    rec = recording_of(frames, metrics["steps"][:1], sc, 4)
    steps = int(metrics["steps"][0])
    assert rec.drone_pos.shape == (1, steps + 1, sc.n_drones, 3) and rec.steps[0] == steps
    np.testing.assert_array_equal(rec.status[0, -1] == 1, metrics["landed"][0])
    np.testing.assert_allclose(rec.touchdown_error[0][metrics["landed"][0]],
                               metrics["error"][0][metrics["landed"][0]], atol=1e-6)
    assert (rec.status[0, 0] == 0).all() and np.isfinite(rec.drone_pos).all()
    one = record(LandingEnv(sc, 1), resolve("apf", LandingEnv(sc, 1)), 1, seed=4)
    assert one.steps[0] == steps
    np.testing.assert_allclose(one.drone_pos[0], rec.drone_pos[0], atol=1e-3)
    np.testing.assert_array_equal(one.cyl, rec.cyl)


def test_wilson_interval_known_values():
    low, high = wilson(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    assert wilson(0, 100)[0] == pytest.approx(0.0, abs=1e-12)


def test_eval_command_writes_the_documented_json(tmp_path, capsys):
    import json

    from safeswarm.cli import main

    out = tmp_path / "r.json"
    assert main(["eval", "--policy", "apf", "--scenario", "single", "--episodes", "16", "--quiet",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("success_rate", "success_ci95", "precision_cm", "time_s", "collision_rate",
                "collisions", "episodes", "scenario", "policy"):
        assert key in data
    assert set(data["collisions"]) >= {"drone_drone", "drone_obstacle", "drone_pedestrian"}
    assert data["episodes"] == 16 and "episode success" in capsys.readouterr().out


def test_eval_compare_flies_both_on_the_same_episodes_with_paired_tests(tmp_path, capsys):
    import json

    from safeswarm.cli import main

    out = tmp_path / "r.json"
    assert main(["eval", "--policy", "apf", "--compare", "hover", "--scenario", "single", "--episodes", "16",
                 "--quiet", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["policy"] == "apf" and data["compare"]["policy"] == "hover"
    assert data["success_rate"] > 0.5 and data["compare"]["success_rate"] == 0.0  # hovering never lands
    discordant = round(16 * data["success_rate"])  # every apf landing is an episode hover did not land
    assert data["compare"]["p_values"]["success_ci95"] == pytest.approx(min(1.0, 2 * 0.5 ** discordant))
    assert "paired, apf vs hover: success" in capsys.readouterr().out
    # The file says how it was made, and the table of evaluations on record reads it back.
    assert data["command"].startswith("safeswarm eval --policy apf --compare hover --scenario single")
    assert data["date"] == __import__("datetime").date.today().isoformat()
    page = tmp_path / "results.md"
    page.write_text("before\n<!-- evaluations: generated by `safeswarm report --results` -->\nold\n"
                    "<!-- evaluations: end -->\nafter\n")
    assert main(["report", "--results", str(tmp_path), "--into", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    own, compared = [ln for ln in text.splitlines() if ln.startswith("| `r.json")]
    assert f"| {100 * data['success_rate']:.1f} % [" in own and "`apf`" in own and data["command"] in own
    assert "`hover`" in compared and "| 0.0 % [" in compared and "paired: success p =" in compared
    # Against itself: the same episodes, no discordant pair.
    assert main(["eval", "--policy", "apf", "--compare", "apf", "--scenario", "single", "--episodes", "4",
                 "--quiet", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["compare"]["p_values"]["success_ci95"] == 1.0
    before = out.stat().st_mtime_ns
    assert main(["eval", "--compare", "nope", "--scenario", "single", "--episodes", "2", "--json", str(out)]) == 2
    assert out.stat().st_mtime_ns == before


def test_the_python_api_example_runs():
    """examples/api.py, as a user would run it: the environment stepped by hand, then evaluated."""
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).parent.parent / "examples" / "api.py"
    r = subprocess.run([sys.executable, str(example), "--episodes", "2"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "distance to pad" in r.stdout and "episode success" in r.stdout, r.stdout[-2000:]


def test_the_heading_frame_turns_the_scene_so_that_the_pad_is_ahead():
    """`action_frame: heading`: the actor's view of a scene turned about the vertical is the
    same view (the pad straight ahead on +x), and its command turns with the scene, in numpy and
    in JAX; with heading off it is the pad frame unchanged."""
    import jax.numpy as jnp

    from safeswarm.env.observation import ObsLayout, frame_of, in_frame, velocity_command

    layout = ObsLayout(k_obstacles=4, k_drones=3)
    rng = np.random.default_rng(0)
    local = rng.normal(size=(6, layout.size)).astype(np.float32)

    def turned(x, angle):  # the same scene turned by `angle`: every horizontal pair of the layout
        c, s = np.cos(angle), np.sin(angle)
        y = x.copy()
        firsts = [0, 3, 6, 9] + [layout.own + 7 * j + k for j in range(7) for k in (0, 3)]
        for i in firsts:
            y[:, i], y[:, i + 1] = c * x[:, i] - s * x[:, i + 1], s * x[:, i] + c * x[:, i + 1]
        return y

    heading, pad = frame_of("heading"), frame_of("pad")
    output = rng.normal(size=(6, 3)).astype(np.float32)
    for xp in (np, jnp):
        seen = np.asarray(in_frame(xp, local, heading))
        np.testing.assert_allclose(np.asarray(in_frame(xp, turned(local, 0.9), heading)), seen, atol=1e-5)
        assert np.all(seen[:, ObsLayout.pad.start] > 0) and np.abs(seen[:, ObsLayout.pad.start + 1]).max() < 1e-5
        np.testing.assert_allclose(seen[:, ObsLayout.pad.start + 2], local[:, ObsLayout.pad.start + 2])  # heights stay
        sent = np.asarray(velocity_command(xp, output, local, heading, 10.0))
        sent_turned = np.asarray(velocity_command(xp, output, turned(local, 0.9), heading, 10.0))
        velocity_only = turned(np.concatenate([sent, np.zeros((6, layout.size - 3), np.float32)], -1), 0.9)[:, :3]
        np.testing.assert_allclose(sent_turned, velocity_only, atol=1e-5)
        pad_view = np.asarray(in_frame(xp, local, pad))
        np.testing.assert_allclose(pad_view[:, 3:], local[:, 3:])  # only the own velocity changes there


def test_observation_noise_falls_on_what_is_measured_not_on_flags_or_absent_neighbours():
    from dataclasses import replace

    from safeswarm.env.observation import SOLID, ObsLayout
    from safeswarm.scenario.spec import Sensing

    sc = load("single")  # one drone, nothing else: every neighbour row is empty
    noisy = replace(sc, sensing=Sensing(observation_noise=0.05))
    (s, exact), (_, seen) = (LandingEnv(x, 8).reset(jax.random.key(3)) for x in (sc, noisy))
    diff = np.asarray(seen.local - exact.local)
    assert np.abs(diff[..., :ObsLayout.own]).max() > 0.01  # the drone's own state is measured
    rows = diff[..., ObsLayout.own:].reshape(diff.shape[:-1] + (-1, SOLID))
    assert np.all(rows == 0.0)  # no neighbour there, and no flag, carries any noise


def test_a_crash_is_explained_only_by_a_slack_event_within_the_window_before_it():
    from safeswarm.env import filter_log as fl

    hz = 25
    window = int(fl.WINDOW * hz)

    def crash_after(event_steps, crash_step):
        log = jnp.zeros((1, 1, fl.SIZE))
        yes, no = jnp.ones((1, 1), bool), jnp.zeros((1, 1), bool)
        for t in range(crash_step + 1):
            log = fl.update(log, yes, no, jnp.zeros((1, 1)), yes if t in event_steps else no,
                            yes if t == crash_step else no, jnp.array([t]), hz)
        return bool(log[0, 0, fl.EXPLAINED])

    assert crash_after({0}, window)  # an event at the episode's first step counts
    assert not crash_after({0}, window + 1)
    assert crash_after({5, 40}, 40 + window)
    assert not crash_after(set(), 10)
