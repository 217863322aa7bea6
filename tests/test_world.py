from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import fixed, place_drone, still
from safeswarm.scenario import load
from safeswarm.scenario.spec import Pads
from safeswarm.world.pads import CIRCULAR, LINEAR, pad_motion
from safeswarm.world.world import BOUNDS, CRASHED, DRONE, FLOOR, LANDED, OBSTACLE, PAD, PEDESTRIAN, World


def run(world, s, action, steps):
    for _ in range(steps):
        s, _ = world.step(s, action)
    return s


def test_hover_holds_position_within_1cm_for_5s():
    world = World(still(load("static")), 2)
    s = world.reset(jax.random.key(1))
    p0 = np.asarray(world.drone_pos(s))
    worst = 0.0
    for _ in range(5 * 25):
        s, _ = world.step(s, jnp.zeros((2, 4, 3)))
        worst = max(worst, float(np.abs(np.asarray(world.drone_pos(s)) - p0).max()))
    assert worst < 0.01, worst
    assert np.all(np.asarray(s.status) == 0)


def test_commanded_velocity_is_tracked():
    world = World(fixed(starts=[(-1.0, -1.0, 1.0)], pads=[(2.0, 2.0)]), 1)
    s = world.reset(jax.random.key(0))
    cmd = jnp.array([[[0.5, -0.3, 0.2]]])
    s = run(world, s, cmd, 50)
    v = np.asarray(world.drone_vel(s))[0, 0]
    np.testing.assert_allclose(v, [0.5, -0.3, 0.2], atol=0.02)
    p = np.asarray(world.drone_pos(s))[0, 0]
    travelled = p - np.array([-1.0, -1.0, 1.0])
    # 2 s of command; the slewed start and the tracking lag cost at most ~0.3 s of travel.
    assert np.all(np.abs(travelled - np.array([0.5, -0.3, 0.2]) * 2.0) <= np.abs([0.5, 0.3, 0.2]) * 0.3 + 0.01)


def test_touchdown_on_own_pad_is_detected():
    sc = fixed(starts=[(1.5, 1.5, 0.6)], pads=[(1.52, 1.49)])
    world = World(sc, 1)
    s = world.reset(jax.random.key(0))
    for t in range(100):  # noqa: B007 (t: the step it landed at, read below)
        s, _ = world.step(s, jnp.array([[[0.0, 0.0, -0.3]]]))
        if int(s.status[0, 0]) != 0:
            break
    assert int(s.status[0, 0]) == LANDED and int(s.events[0, 0]) == 0
    assert float(s.touchdown_error[0, 0]) == pytest.approx(np.hypot(0.02, 0.01), abs=0.01)
    z = float(world.drone_pos(s)[0, 0, 2])
    assert z == pytest.approx(sc.pads.height + sc.drones.height / 2, abs=1e-5)
    assert 0 < int(s.touchdown_step[0, 0]) <= t + 1


def test_landed_drone_rides_a_moving_pad():
    # Drone 0 lands on its moving pad; drone 1 keeps hovering, so the episode (and its clock,
    # which stops when no drone flies) goes on.
    pads = Pads(positions=((0.0, 0.0), (2.0, -2.0)), motion=("linear",), speed=(0.2, 0.2), amplitude=(0.5, 0.5))
    sc = fixed(n=2, starts=[(0.0, 0.0, 0.4), (2.0, 2.0, 1.5)], pads_spec=pads, pads=None)
    world = World(sc, 1)
    s = world.reset(jax.random.key(0))
    hover = jnp.zeros((1, 1, 3))
    for _ in range(200):
        follow = jnp.concatenate([s.pad_vel[..., :1, :2] + 1.5 * (s.pad_pos[..., :1, :2] - world.drone_pos(s)[..., :1, :2]),
                                  jnp.full((1, 1, 1), -0.25)], -1)
        s, _ = world.step(s, jnp.concatenate([follow, hover], 1))
        if int(s.status[0, 0]) != 0:
            break
    assert int(s.status[0, 0]) == LANDED
    offset = np.asarray(world.drone_pos(s) - s.pad_pos)[0, 0, :2]
    pad_vel = []
    half_period_s = np.pi * 0.5 / 0.2  # amplitude / top speed: the pad turns once in any such span
    for _ in range(int(sc.policy_hz * (half_period_s + 0.5))):
        s, _ = world.step(s, jnp.zeros((1, 2, 3)))
        assert int(s.status[0, 1]) == 0  # still flying: the clock runs
        np.testing.assert_allclose(np.asarray(world.drone_pos(s) - s.pad_pos)[0, 0, :2], offset, atol=1e-5)
        np.testing.assert_allclose(np.asarray(world.drone_vel(s))[0, 0], np.asarray(s.pad_vel)[0, 0], atol=1e-5)
        pad_vel.append(np.asarray(s.pad_vel)[0, 0, :2])
    pad_vel = np.array(pad_vel)
    speed = np.linalg.norm(pad_vel, axis=-1)
    assert speed.max() <= 0.2 + 1e-5 and speed.max() > 0.1  # a sinusoid with top speed 0.2 m/s
    assert (pad_vel @ pad_vel[0]).min() < 0  # the pad reversed, and the drone stayed on it


@pytest.fixture(scope="module")
def contact_world():
    sc = fixed(n=2, starts=[(-2.0, -2.0, 1.0), (2.0, -2.0, 1.0)], pads=[(-2.0, 2.0), (2.0, 2.0)],
               cylinders=[(0.0, 0.0, 0.3, 2.0)], boxes=[(0.0, -2.5, 0.2, 0.2, 2.0)], pedestrians=1)
    world = World(sc, 1)
    return world, world.reset(jax.random.key(0))


@pytest.mark.parametrize(
    "where, other, kind",
    [
        ((0.25, 0.0, 1.0), None, OBSTACLE),  # inside the cylinder's radius + drone radius
        ((0.0, -2.26, 1.0), None, OBSTACLE),  # 4 cm from the box face
        ((-0.5, 0.5, 1.0), (-0.45, 0.5, 1.0), DRONE),  # 5 cm apart
        ((-1.0, 1.0, 0.01), None, FLOOR),
        ((-2.0, 2.0 - 0.2, 0.05), None, PAD),  # against the side of its own pad
        ((2.0, 2.0, 0.05), None, PAD),  # the other drone's pad
        ((4.1, 0.0, 1.0), None, BOUNDS),
        ("pedestrian", None, PEDESTRIAN),
    ],
)
def test_constructed_overlaps_are_counted_by_kind(contact_world, where, other, kind):
    world, s = contact_world
    if where == "pedestrian":
        s = place_drone(world, s, 0, (1.0, 1.0, 1.0))
        s = s.replace(crowd=s.crowd.replace(pos=jnp.array([[[1.05, 1.0]]]), vel=jnp.zeros((1, 1, 2))))
    else:
        s = place_drone(world, s, 0, where)
        if other is not None:
            s = place_drone(world, s, 1, other)
    s, _ = world.step(s, jnp.zeros((1, 2, 3)))
    assert int(s.events[0, 0]) & kind, int(s.events[0, 0])
    assert int(s.status[0, 0]) == CRASHED
    if kind == DRONE:
        assert int(s.events[0, 1]) & DRONE and int(s.status[0, 1]) == CRASHED
    else:
        assert int(s.events[0, 1]) == 0
    # Counted, never resolved: the drone stays where it crashed.
    before = np.asarray(world.drone_pos(s))[0, 0]
    s, _ = world.step(s, jnp.ones((1, 2, 3)))
    np.testing.assert_allclose(np.asarray(world.drone_pos(s))[0, 0], before, atol=1e-6)


def test_pads_move_as_specified():
    t = jnp.linspace(0.0, 20.0, 501)
    origin = jnp.zeros((501, 2))
    ones = jnp.ones(501)
    for kind in (LINEAR, CIRCULAR):
        pos, vel, acc = pad_motion(t, origin, jnp.full(501, kind), 0.25 * ones, 0.6 * ones, 0.3 * ones, 0.1 * ones)
        pos, vel, acc = np.asarray(pos), np.asarray(vel), np.asarray(acc)
        # The acceleration is the velocity's derivative, likewise.
        np.testing.assert_allclose((vel[2:] - vel[:-2]) / (t[2] - t[0]), acc[1:-1], atol=2e-3)
        assert np.abs(acc).max() > 0.05
        speed = np.linalg.norm(vel, axis=-1)
        r = np.linalg.norm(pos, axis=-1)
        # The velocity is the position's derivative (central differences, 40 ms apart).
        np.testing.assert_allclose((pos[2:] - pos[:-2]) / (t[2] - t[0]), vel[1:-1], atol=2e-3)
        if kind == LINEAR:
            # Back and forth, the asked amplitude either side, top speed as asked, and it slows
            # down to turn: no step changes the velocity by more than a smooth swing would.
            assert r.max() <= 0.6 + 1e-5 and r.max() > 0.59
            assert speed.max() == pytest.approx(0.25, abs=1e-3) and speed.min() < 0.01
            assert np.abs(np.diff(vel, axis=0)).max() <= 0.25 ** 2 / 0.6 * 0.04 + 1e-4
        else:
            np.testing.assert_allclose(speed, 0.25, atol=1e-5)
            np.testing.assert_allclose(r, 0.6, atol=1e-5)


def test_pedestrians_walk_and_keep_clear():
    sc = load("crowd")
    world = World(sc, 4)
    s = world.reset(jax.random.key(2))
    speeds, min_gap = [], np.inf
    for _ in range(150):
        s, _ = world.step(s, jnp.zeros((4, 8, 3)))
        v = np.linalg.norm(np.asarray(s.crowd.vel), axis=-1)
        speeds.append(v)
        p = np.asarray(s.crowd.pos)
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + np.eye(12) * 9
        min_gap = min(min_gap, d.min())
    speeds = np.array(speeds)
    pref = np.asarray(s.crowd.speed)
    assert np.all(speeds <= 1.3 * pref[None] + 1e-5)
    assert speeds[50:].mean() > 0.2  # even packed at 1 per 3 m^2 among pads, they keep moving
    half = np.asarray(sc.arena.size) / 2
    assert np.all(np.abs(np.asarray(s.crowd.pos)) <= half - sc.pedestrians.radius + 1e-5)
    assert min_gap > sc.pedestrians.radius  # pushed apart: never more than half overlapped


def test_a_pedestrian_pressed_against_a_wall_moves_as_its_velocity_says():
    from safeswarm.world.crowd import Crowd, crowd_step

    sc = load("crowd")
    spec, dt = sc.pedestrians, 1.0 / sc.policy_hz
    half = jnp.asarray(sc.arena.size) / 2
    edge = -float(half[1]) + spec.radius
    # A row of pads beside the wall pushes it against the wall; its goal lies along the wall.
    xs = jnp.arange(-1.0, 2.01, 0.3)
    discs = jnp.stack([xs, jnp.full_like(xs, edge + 0.45)], -1)
    c = Crowd(pos=jnp.array([[0.0, edge]]), vel=jnp.array([[0.6, -0.3]]), goal=jnp.array([[2.5, edge]]),
              speed=jnp.array([1.0]), timer=jnp.zeros(1))
    no_box = jnp.zeros((0, 2))
    for t in range(20):
        after = crowd_step(jax.random.key(t), c, spec, dt, half, discs, jnp.full(xs.shape, 0.15), no_box, no_box)
        np.testing.assert_allclose(np.asarray(after.pos - c.pos), np.asarray(after.vel) * dt, atol=1e-6)
        c = after
    assert float(c.pos[0, 1]) == pytest.approx(edge)  # still pressed against it, sliding along
    assert float(c.vel[0, 0]) > 0.7


def test_pedestrians_in_open_space_walk_near_their_preferred_speed():
    base = load("static")
    sc = replace(base, pedestrians=replace(base.pedestrians, count=3)).validate()
    world = World(sc, 8)
    s = world.reset(jax.random.key(4))
    speeds = []
    for t in range(100):
        s, _ = world.step(s, jnp.zeros((8, 4, 3)))
        if t >= 50:
            speeds.append(np.linalg.norm(np.asarray(s.crowd.vel), axis=-1))
    ratio = np.mean(speeds) / float(np.mean(np.asarray(s.crowd.speed)))
    assert 0.6 < ratio <= 1.3, ratio


def test_sampled_pads_and_starts_keep_clear_of_fixed_obstacles():
    import jax
    import numpy as np

    from safeswarm.scenario import load
    from safeswarm.scenario.spec import Obstacles
    from safeswarm.world.layout import sample_layout

    base = load("static")
    sc = replace(base, obstacles=Obstacles(cylinders=1, boxes=1, fixed_cylinders=((0.0, 0.0, 0.5, 2.0),),
                                           fixed_boxes=((1.5, -1.0, 0.4, 0.3, 1.0),))).validate()
    layouts = jax.vmap(lambda k: sample_layout(k, sc))(jax.random.split(jax.random.key(0), 256))
    pads, starts = np.asarray(layouts.pad_origin), np.asarray(layouts.start)[..., :2]
    for centre, rho in (((0.0, 0.0), 0.5), ((1.5, -1.0), float(np.hypot(0.4, 0.3)))):
        assert np.linalg.norm(pads - centre, axis=-1).min() >= rho + sc.pads.radius
        assert np.linalg.norm(starts - centre, axis=-1).min() >= rho + sc.drones.radius


def test_a_layout_that_cannot_be_completed_is_drawn_again_and_complete_ones_are_kept():
    import jax
    import numpy as np

    from safeswarm.scenario import load
    from safeswarm.world.layout import sample_layout, sample_layouts

    sc = load("moving")  # its wide pad paths leave no room in about 7 % of first draws
    keys = jax.random.split(jax.random.key(3), 512)
    first = jax.vmap(lambda k: sample_layout(k, sc))(keys)
    final = sample_layouts(keys, sc)
    ok0 = np.asarray(first.ok)
    assert 0 < (~ok0).sum() < 100, "the case needs some incomplete first draws"
    assert np.asarray(final.ok).all()
    for name in ("pad_origin", "start", "cyl", "box"):
        a, b = np.asarray(getattr(first, name)), np.asarray(getattr(final, name))
        assert np.array_equal(a[ok0], b[ok0]), f"{name}: a complete first draw must be kept as it is"
        assert not np.array_equal(a[~ok0], b[~ok0]), f"{name}: an incomplete draw must be replaced"
    # Each layout depends only on its own key: the same key alone gives the same layout.
    bad = int(np.nonzero(~ok0)[0][0])
    alone = sample_layouts(keys[bad:bad + 1], sc)
    assert np.array_equal(np.asarray(alone.start)[0], np.asarray(final.start)[bad])


def test_each_drone_flies_the_command_sent_its_own_latency_ago():
    """Latency drawn from a range: each drone has its own per episode, within the range, and
    flies the command sent that many policy steps before."""
    from safeswarm.scenario.spec import Sensing

    sc = replace(load("static"), sensing=Sensing(action_latency=(0, 2))).validate()
    w = World(sc, 64)
    s = w.reset(jax.random.key(0))
    lat = np.asarray(s.layout.latency)
    assert set(np.unique(lat)) == {0, 1, 2}  # 256 drones: every latency of the range is drawn
    sent = []
    for t in range(4):
        action = jnp.full((64, sc.n_drones, 3), 0.1 * (t + 1))
        cmd, s = w.command(s, action)
        sent.append(np.asarray(cmd)[..., 0])
    for t in range(2, 4):
        np.testing.assert_allclose(sent[t], 0.1 * (t + 1 - lat), rtol=1e-6)


def test_noise_drawn_from_a_range_is_one_level_per_world_within_it():
    from safeswarm.scenario.spec import Sensing

    sc = replace(load("static"), sensing=Sensing(observation_noise=(0.002, 0.01))).validate()
    noise = np.asarray(World(sc, 128).reset(jax.random.key(1)).layout.noise)
    assert noise.shape == (128,) and noise.min() >= 0.002 and noise.max() <= 0.01
    assert noise.std() > 0.001  # not one level for all


def test_geometry_ahead_takes_the_closest_point_afresh_from_where_the_drone_will_be():
    # A drone beside a cylinder, its queued commands taking it 0.3 m along: the clearance it
    # will have is to the cylinder's nearest side from there (0.383 m), not to the point
    # nearest it now, moved (0.424 m) — the overstatement that let drones with two steps of
    # latency slide into curved sides. A neighbour is extrapolated at its velocity.
    sc = fixed(n=2, starts=((1.4, -0.5, 1.0), (2.0, 2.0, 1.0)), pads=((-1.5, -1.5), (-1.5, 1.5)),
               cylinders=((1.4, 0.0, 0.2, 2.0),))
    world = World(sc, 1)
    s = world.reset(jax.random.key(0))
    shift = jnp.zeros((1, 2, 3)).at[0, 0, 0].set(0.3)
    g = world.geometry(s, shift, jnp.full((1, 2), 0.08))
    clearance = float(jnp.linalg.norm(g.obstacle_vec[0, 0, 0]))
    assert clearance == pytest.approx(np.hypot(0.3, 0.5) - 0.2, abs=1e-5)
    now = world.geometry(s)
    np.testing.assert_allclose(g.drone_vec[0, 0, 1], now.drone_vec[0, 0, 1] - shift[0, 0], atol=1e-6)


def test_a_mixed_swarm_is_one_pipeline_and_each_drone_flies_as_its_own_model_would():
    """Four crazyflow models in one swarm, flown by one vmapped pipeline: each drone's path is
    the one a swarm of only its model flies from the same start (and the models' paths differ,
    so a drone flown with another model's parameters would be caught)."""
    from safeswarm.world.drones import MIXED, make_sim

    models = ("cf2x_L250", "cf2x_P250", "cf2x_T350", "cf21B_500")
    starts = [(-1.5 + i, -1.0, 1.0) for i in range(4)]
    pads = [(-1.5 + i, 1.5) for i in range(4)]
    base = fixed(n=4, starts=starts, pads=pads)
    cmd = jnp.broadcast_to(jnp.array([0.8, 0.3, 0.4]), (2, 4, 3))

    def path(models):
        sc = replace(base, drones=replace(base.drones, models=models)).validate()
        world = World(sc, 2)
        s, out = world.reset(jax.random.key(0)), []
        for _ in range(15):
            s, _ = world.step(s, cmd)
            out.append(np.asarray(world.drone_pos(s))[0])
        return world, np.stack(out)  # (steps, drone, 3)

    world, mixed = path(models)
    assert world.drones.model == MIXED
    alone = [path((m,))[1] for m in models]
    for i in range(4):
        np.testing.assert_allclose(mixed[:, i], alone[i][:, i], atol=2e-5)
    spread = max(np.abs(alone[0][:, 0] - alone[j][:, 0]).max() for j in range(1, 4))
    assert spread > 1e-3, spread
    nominal = [float(np.ravel(make_sim(m, "first_principles", 1, 1, 500).data.params.mass)[0]) for m in models]
    np.testing.assert_allclose(np.asarray(world.masses(world.reset(jax.random.key(0))))[0], nominal, rtol=1e-6)
