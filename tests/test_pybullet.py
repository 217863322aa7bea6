"""The PyBullet backend: our URDF, agreement with the fast simulator, contacts, Ray, bad input."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import fixed
from safeswarm.env.landing_env import LandingEnv
from safeswarm.env.metrics import episode_metrics
from safeswarm.evaluation.runner import episode_keys
from safeswarm.pybullet.episodes import CHUNK, PybulletEpisodes
from safeswarm.world.world import FLYING

MODELS = ("cf2x_L250", "cf2x_P250", "cf2x_T350", "cf21B_500")


@pytest.mark.parametrize("model", MODELS)
def test_urdf_loads_with_the_models_mass_and_inertia(model):
    import pybullet as p

    from safeswarm.pybullet.urdf import model_inertia, urdf_path

    mass, inertia = model_inertia(model)
    c = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf_path(model, 0.06, 0.025)), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        info = p.getDynamicsInfo(body, -1, physicsClientId=c)
        assert info[0] == pytest.approx(mass, rel=1e-9)
        np.testing.assert_allclose(info[2], np.diag(inertia), rtol=1e-9)
        lo, hi = p.getAABB(body, -1, physicsClientId=c)
        assert hi[2] - lo[2] == pytest.approx(0.025, abs=0.01)  # the collision cylinder (with Bullet's margin)
    finally:
        p.disconnect(c)
    from crazyflow.dynamics.core import load_fn_params
    from crazyflow.dynamics.first_principles.dynamics import dynamics

    assert mass == load_fn_params(dynamics, model)["mass"]  # the identified model's, not a guess


def _fly_both(sc, command, steps):
    """Drone 0's position at every policy step, flown by a fixed command schedule in each engine
    from the same episode; and each engine's metrics."""
    env = LandingEnv(sc, 1, None)
    s, _ = env.reset_from(episode_keys(0, 0, 1))
    step = jax.jit(env.step_once)
    fast = [np.asarray(env.world.drone_pos(s))[0, 0]]
    for t in range(steps):
        s, *_ = step(s, jnp.asarray(command(t), jnp.float32)[None])
        fast.append(np.asarray(env.world.drone_pos(s))[0, 0])
        if not bool(s.status[0, 0] == FLYING):
            break
    fast_m = jax.tree.map(lambda x: np.asarray(x)[0], episode_metrics(s, sc.policy_hz, sc.pads.radius))
    runner = PybulletEpisodes(replace(sc, time_limit=steps / sc.policy_hz), "hover", None)
    clock = {"t": 0}

    def policy(rng, obs):
        u = np.asarray(command(clock["t"]), np.float64)
        clock["t"] += 1
        return u, None

    runner.policy = policy
    trace: list = []
    try:
        bullet_m = runner.episode(0, 0, trace)
    finally:
        runner.close()
    return np.array(fast), np.array([f[0][0] for f in trace]), fast_m, bullet_m


def _one(model, start, pad):
    sc = fixed(starts=(start,), pads=(pad,))
    return replace(sc, drones=replace(sc.drones, models=(model,)))


@pytest.mark.parametrize("model", ["cf2x_L250", "cf21B_500"])
def test_hover_and_velocity_step_agree_between_engines(model):
    # Tolerances: measured differences were < 0.03 mm hovering and < 5 mm over a 0.5 m/s step
    # (the engines integrate the same forces differently: Euler in crazyflow, Bullet's
    # semi-implicit step); 1 mm and 2 cm leave room for either's details, and a wrong force,
    # frame or mass shows as decimetres.
    sc = _one(model, (0.0, 0.0, 1.0), (2.0, 2.0))
    fast, bullet, _, _ = _fly_both(sc, lambda t: np.zeros((1, 3)), 50)
    assert np.abs(fast[:, 2] - 1.0).max() < 1e-3 and np.abs(bullet[:, 2] - 1.0).max() < 1e-3
    assert np.abs(bullet[:, :2]).max() < 1e-3

    step = lambda t: np.array([[0.5, 0.0, 0.0]]) if t >= 5 else np.zeros((1, 3))  # noqa: E731
    fast, bullet, _, _ = _fly_both(sc, step, 75)
    assert len(fast) == len(bullet) == 76
    assert np.abs(fast - bullet).max() < 0.02
    v_fast, v_bullet = (fast[-1, 0] - fast[-11, 0]) / 0.4, (bullet[-1, 0] - bullet[-11, 0]) / 0.4
    assert v_fast == pytest.approx(0.5, abs=0.02) and v_bullet == pytest.approx(0.5, abs=0.02)


def test_descent_onto_a_pad_agrees_between_engines():
    sc = _one("cf2x_T350", (0.0, 0.0, 0.6), (0.0, 0.0))
    fast, bullet, fm, bm = _fly_both(sc, lambda t: np.array([[0.0, 0.0, -0.3]]), 100)
    assert fm.landed[0] and bm.landed[0]  # both touch down gently on the pad (PyBullet's contact)
    assert abs(float(fm.time[0]) - float(bm.time[0])) <= 0.1  # within about two policy steps
    n = min(len(fast), len(bullet))
    assert np.abs(fast[:n] - bullet[:n]).max() < 0.01


def test_contacts_are_reported_by_kind():
    import pybullet as p

    from safeswarm.pybullet.engine import Scene, connect

    sc = fixed(n=3, starts=((0.4, 0.0, 1.0), (2.0, 2.0, 1.0), (2.5, 2.0, 1.0)), pads=((-2, -2), (2, -2), (-2, 2)),
               cylinders=((0.0, 0.0, 0.25, 2.0),))

    class L:
        cyl = np.array([[0.0, 0.0, 0.25, 2.0]])
        box = np.zeros((0, 5))

    c = connect()
    try:
        pad_pos = np.array([[-2, -2, 0.1], [2, -2, 0.1], [-2, 2, 0.1]])
        # Drone 0 overlaps the cylinder (centre 0.3 m from its axis, radii 0.25 + 0.06);
        # drones 1 and 2 overlap each other; nothing else touches anything.
        scene = Scene(c, sc, ["cf2x_L250"] * 3, L, pad_pos, np.zeros((0, 2)), np.array(
            [[0.3, 0.0, 1.0], [2.0, 2.0, 1.0], [2.05, 2.0, 1.0]]), np.full(3, 0.0328))
        p.stepSimulation(physicsClientId=c)
        t = scene.contacts(np.ones(3, bool))
        assert t.obstacle.tolist() == [True, False, False]
        assert t.drone.tolist() == [False, True, True]
        assert not (t.floor.any() or t.pedestrian.any() or t.own_pad.any() or t.other_pad.any())
        # A drone resting on another drone's pad touches that pad; on its own, its own.
        scene.hold(np.array([True, True, False]), np.array([[2.0, -2.0, 0.11], [2.0, -2.0, 0.11], [0, 0, 0]]),
                   np.zeros((3, 3)))
        p.stepSimulation(physicsClientId=c)
        t = scene.contacts(np.ones(3, bool))
        assert t.other_pad[0] and t.own_pad[1]
    finally:
        p.disconnect(c)


def test_crash_into_an_obstacle_ends_the_flight_in_pybullet():
    sc = _one("cf2x_L250", (0.0, 0.0, 1.0), (2.5, 2.5))
    sc = replace(sc, obstacles=replace(sc.obstacles, cylinders=1, fixed_cylinders=((0.6, 0.0, 0.2, 2.0),)))
    runner = PybulletEpisodes(replace(sc, time_limit=3.0), "hover", None)
    runner.policy = lambda rng, obs: (np.array([[0.5, 0.0, 0.0]]), None)
    try:
        m = runner.episode(0, 0)
    finally:
        runner.close()
    assert not m.landed[0]
    assert m.collisions[0].tolist() == [False, True, False, False, False, False]  # drone_obstacle only


def test_episodes_flown_side_by_side_are_the_episodes_flown_alone():
    # In lockstep, one jitted call serves every episode's onboard chain and bookkeeping; each
    # episode keeps its own PyBullet client, and a place whose episode ended takes the next.
    # Alone or in a group (of another width, with places idle at the end) an episode must end
    # the same way. Its figures may differ by float32 rounding of a
    # differently vectorised program, grown over a closed-loop flight of hundreds of steps
    # (measured: touchdowns 0.18 mm apart at most); 1 mm and one policy step leave room for
    # that, a mixed-up episode or drone is centimetres and seconds off.
    from safeswarm.safety.barriers import SafetyConfig
    from safeswarm.scenario import load

    sc = load("single")
    alone = PybulletEpisodes(sc, "pretrained:single", SafetyConfig(), lockstep=1)
    group = PybulletEpisodes(sc, "pretrained:single", SafetyConfig(), lockstep=4)
    try:
        a, b = alone.run(0, 6, 5), group.run(0, 6, 5)
    finally:
        alone.close()
        group.close()
    assert a["success"].all()
    for k in ("success", "landed", "collisions", "steps"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_allclose(a["error"], b["error"], atol=1e-3)
    np.testing.assert_allclose(a["time"], b["time"], atol=1.01 / sc.policy_hz)


def test_a_pybullet_recording_holds_the_episodes_flown():
    from safeswarm.pybullet.episodes import record_pybullet
    from safeswarm.safety.barriers import SafetyConfig
    from safeswarm.scenario import load

    sc = load("single")
    runner = PybulletEpisodes(sc, "pretrained:single", SafetyConfig(), lockstep=2)  # 3 episodes, 2 places
    try:
        rec = record_pybullet(runner, 3, 4)
        m = runner.run(0, 3, 4)
    finally:
        runner.close()
    assert m["landed"].all()
    np.testing.assert_array_equal(rec.steps, m["steps"])
    np.testing.assert_array_equal(rec.touchdown_error, m["error"])
    for e in range(3):  # each episode's last frame: its drone down on its own pad
        last, pad = rec.drone_pos[e, rec.steps[e], 0], rec.pad_pos[e, rec.steps[e], 0]
        assert np.hypot(*(last - pad)[:2]) < sc.pads.radius and rec.status[e, rec.steps[e], 0] != FLYING


def test_the_random_policy_flies_beside_idle_places():
    from safeswarm.scenario import load

    sc = load("single")
    runner = PybulletEpisodes(replace(sc, time_limit=1.0), "random", None, lockstep=4)  # 2 episodes, 4 places
    try:
        m = runner.run(0, 2, 0)
    finally:
        runner.close()
    assert m["steps"].shape == (2,) and (m["steps"] >= 1).all()


def test_ray_workers_give_the_serial_metrics():
    from safeswarm.pybullet.parallel import run_pybullet
    from safeswarm.safety.barriers import SafetyConfig
    from safeswarm.scenario import load

    sc = load("single")
    # Two side by side, in chunks of CHUNK episodes: two chunks and a bit, over both workers.
    episodes = 2 * CHUNK + 3
    serial = run_pybullet(sc, "pretrained:single", SafetyConfig(), episodes, 3, workers=1, progress=False, lockstep=2)
    spread = run_pybullet(sc, "pretrained:single", SafetyConfig(), episodes, 3, workers=2, progress=False, lockstep=2)
    assert serial["success"].all()
    for k in serial:
        np.testing.assert_array_equal(serial[k], spread[k], err_msg=k)


@pytest.mark.parametrize("workers", ["1", "2"])
def test_bad_policy_for_pybullet_is_one_line_exit_2(tmp_path, workers):
    import shutil
    import subprocess
    import sys

    from safeswarm.policies.pretrained import policy_folder

    def run(policy):
        r = subprocess.run([sys.executable, "-m", "safeswarm", "eval", "--backend", "pybullet", "--episodes", "1",
                            "--scenario", "single", "--workers", workers, "--policy", str(policy)],
                           capture_output=True, text=True, timeout=300)
        lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
        return r.returncode, lines

    code, lines = run(tmp_path / "missing")
    assert code == 2 and len(lines) == 1 and "no such run folder" in lines[0], lines
    bad = tmp_path / "corrupt"
    shutil.copytree(policy_folder("pretrained:single"), bad)
    arrays = next(bad.glob("policy-*.npz"))
    arrays.write_bytes(arrays.read_bytes()[:200])  # truncated: a half-written or damaged file
    code, lines = run(bad)
    assert code == 2 and len(lines) == 1 and "corrupt" in lines[0].lower() + " ".join(lines).lower(), lines
