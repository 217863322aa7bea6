"""The batched landing world: B worlds x N drones, pads, obstacles, pedestrians, contacts.

Pure functions over a `WorldState` pytree; `World` only holds what is fixed for a run (the
scenario, the crazyflow pipeline, the batch size). One `step` is one policy step: the drones'
physics runs `scenario.substeps` times under the velocity command, then pads and pedestrians
move and every contact is checked. Contacts are counted by kind and never resolved: a drone that
touches anything other than its own pad's top, gently, is out of the episode where it stopped
(it stays in the world as an obstacle). A drone that lands rests on its pad and rides along.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

from safeswarm.scenario.spec import Scenario
from safeswarm.world import aero
from safeswarm.world import geometry as geo
from safeswarm.world.crowd import Crowd, crowd_step
from safeswarm.world.drones import (
    build_drones,
    drone_masses,
    physics_step,
    rotor_thrust,
    set_start,
    velocity_setpoint,
)
from safeswarm.world.layout import Layout, sample_layouts
from safeswarm.world.pads import pad_motion
from safeswarm.world.select import select_worlds
from safeswarm.world.touchdown import touchdown

FLYING, LANDED, CRASHED = 0, 1, 2
# Collision kinds, as bits of WorldState.events.
DRONE, OBSTACLE, PEDESTRIAN, FLOOR, PAD, BOUNDS = 1, 2, 4, 8, 16, 32
KINDS = {"drone_drone": DRONE, "drone_obstacle": OBSTACLE, "drone_pedestrian": PEDESTRIAN,
         "drone_floor": FLOOR, "drone_pad": PAD, "out_of_bounds": BOUNDS}


@struct.dataclass
class WorldState:
    sim: object  # crazyflow SimData of every drone, (B, N, ...) in scenario order
    ref: Array  # (B, N, 6) each drone's reference position and velocity
    step: Array  # (B,) policy steps since reset
    layout: Layout  # (B, ...)
    pad_pos: Array  # (B, N, 3) centre of each pad's top
    pad_vel: Array  # (B, N, 3)
    pad_acc: Array  # (B, N, 3)
    crowd: Crowd  # (B, P, ...)
    status: Array  # (B, N) FLYING / LANDED / CRASHED
    hold: Array  # (B, N, 3) where a crashed drone stopped; for a landed one, its offset on the pad
    events: Array  # (B, N) collision-kind bits, accumulated over the episode
    touchdown_step: Array  # (B, N) policy step of touchdown, -1 before
    touchdown_error: Array  # (B, N) horizontal distance to the pad centre at touchdown (m)
    min_separation: Array  # (B, N) smallest clearance to anything while flying (m)
    queue: Array  # (B, L, N, 3) commands waiting out the action latency
    key: Array  # (B,) PRNG keys
    next_layout: Layout  # (B, ...) the layout each world's next episode will use
    tick: Array  # () steps since the first reset; picks the slice of next_layout to renew
    log: Array  # (B, N, L) per-episode counters kept by the environment; zeroed at every reset


class Contacts(NamedTuple):
    """What another physics engine reports a drone touched during a step, (B, N) each."""

    drone: Array
    obstacle: Array
    pedestrian: Array
    floor: Array
    other_pad: Array
    own_pad: Array


@struct.dataclass
class Geometry:
    """What each drone can see of the solids around it, for observations, rewards and filters."""

    obstacle_vec: Array  # (B, N, M, 3) closest point of each solid minus the drone position
    obstacle_vel: Array  # (B, N, M, 3) velocity of that solid
    obstacle_valid: Array  # (B, N, M) False for the drone's own pad
    drone_vec: Array  # (B, N, N, 3) other drone minus this one
    drone_vel: Array  # (B, N, N, 3) other drone's velocity minus this one's
    drone_valid: Array  # (B, N, N) False on the diagonal


def _strong(x):
    if not hasattr(x, "dtype") or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return x
    return jax.lax.convert_element_type(x, x.dtype) if getattr(x, "weak_type", False) else x


class World:
    def __init__(self, scenario: Scenario, n_worlds: int, log_size: int = 0):
        self.scenario = scenario
        self.n_worlds = n_worlds
        self.log_size = log_size
        self.n = scenario.n_drones
        models = [scenario.drones.model_of(i) for i in range(self.n)]
        self.models = models
        self.drones = build_drones(models, scenario.drones.dynamics, n_worlds, scenario.physics_hz)
        self.half = np.asarray(scenario.arena.size, np.float32) / 2
        sc = scenario
        self.n_obstacles = sc.obstacles.cylinders + sc.obstacles.boxes + sc.pedestrians.count + self.n
        own = np.zeros((self.n, self.n_obstacles), bool)
        first_pad = sc.obstacles.cylinders + sc.obstacles.boxes + sc.pedestrians.count
        own[np.arange(self.n), first_pad + np.arange(self.n)] = True
        self._own_pad = own
        # What each solid is, in Geometry's order (cylinders, boxes, pedestrians, pads).
        kinds = np.zeros(self.n_obstacles, np.int32)
        kinds[sc.obstacles.cylinders + sc.obstacles.boxes:first_pad] = 1
        self.solid_is_pedestrian = kinds.astype(bool)
        chunk = max(1, n_worlds // 16)
        self._chunk = chunk if n_worlds % chunk == 0 else n_worlds

    def bytes_per_world(self) -> int:
        """Bytes one world's state takes (from the traced shapes: nothing is computed)."""
        state = jax.eval_shape(self._fresh, jax.ShapeDtypeStruct((self.n_worlds, 2), jnp.uint32))
        total = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(state))
        return total // self.n_worlds

    # -- drone state in scenario order ------------------------------------------------------
    def drone_pos(self, s: WorldState) -> Array:
        return s.sim.states.pos

    def drone_vel(self, s: WorldState) -> Array:
        return s.sim.states.vel

    def ref_vel(self, s: WorldState) -> Array:
        """The velocity each drone's setpoint is slewing toward the last command with."""
        return s.ref[..., 3:]

    def drone_quat(self, s: WorldState) -> Array:
        return s.sim.states.quat

    # -- reset -------------------------------------------------------------------------------
    @partial(jax.jit, static_argnums=0)
    def reset(self, key: Array) -> WorldState:
        return self._fresh(jax.random.split(key, self.n_worlds))

    @partial(jax.jit, static_argnums=0)
    def reset_from(self, keys: Array) -> WorldState:
        """One key per world: episode i depends only on keys[i], not on the batch it is in."""
        return self._fresh(keys)

    def _fresh(self, keys: Array) -> WorldState:
        split = jax.vmap(lambda k: tuple(jax.random.split(k, 3)))(keys)
        layout = self._sample(split[0])
        return self._build(layout, self._sample(split[1]), split[2], jnp.zeros((), jnp.int32))

    def _sample(self, keys: Array) -> Layout:
        return sample_layouts(keys, self.scenario)

    def _build(self, layout: Layout, next_layout: Layout, run_keys: Array, tick: Array) -> WorldState:
        sc = self.scenario
        d = self.drones
        sim = set_start(d.default, layout.start, layout.mass_scale, d.ctrl_mass, d.nominal_mass)
        ref = jnp.concatenate([layout.start, jnp.zeros_like(layout.start)], -1)
        t = jnp.zeros((self.n_worlds, 1))
        pad_pos, pad_vel, pad_acc = self._pads(layout, t)
        crowd = Crowd(pos=layout.ped_pos, vel=jnp.zeros_like(layout.ped_pos), goal=layout.ped_goal,
                      speed=layout.ped_speed, timer=jnp.zeros(layout.ped_speed.shape))
        b, n = self.n_worlds, self.n
        state = WorldState(
            sim=sim, ref=ref, step=jnp.zeros(b, jnp.int32), layout=layout,
            pad_pos=pad_pos, pad_vel=pad_vel, pad_acc=pad_acc, crowd=crowd,
            status=jnp.zeros((b, n), jnp.int32), hold=jnp.zeros((b, n, 3)),
            events=jnp.zeros((b, n), jnp.int32), touchdown_step=jnp.full((b, n), -1, jnp.int32),
            touchdown_error=jnp.full((b, n), jnp.nan), min_separation=jnp.full((b, n), jnp.inf),
            queue=jnp.zeros((b, sc.sensing.latency, n, 3)), key=run_keys,
            next_layout=next_layout, tick=tick, log=jnp.zeros((b, n, self.log_size)),
        )
        # Strong dtypes everywhere: a weakly typed leaf would make `step` compile twice.
        return jax.tree.map(_strong, state)

    def reset_where(self, s: WorldState, done: Array) -> WorldState:
        """Fresh episodes in the worlds flagged `done` (B,); the others continue untouched.

        A new episode takes the layout sampled for it in advance. Sampling layouts costs about
        as much as a step, so each step renews only one slice (1/16) of the advance layouts:
        a world that ends two episodes within 16 steps reuses a layout, nothing else changes.
        """
        split = jax.vmap(lambda k: tuple(jax.random.split(k, 3)))(s.key)
        fresh = self._build(s.next_layout, s.next_layout, split[1], s.tick)
        s = s.replace(key=split[0])

        s = select_worlds(done, fresh, s)
        chunk = self._chunk
        begin = (s.tick % (self.n_worlds // chunk)) * chunk
        keys = jax.lax.dynamic_slice_in_dim(split[2], begin, chunk)
        renewed = self._sample(keys)
        next_layout = jax.tree.map(lambda old, new: jax.lax.dynamic_update_slice_in_dim(old, new, begin, 0),
                                   s.next_layout, renewed)
        return s.replace(next_layout=next_layout, tick=s.tick + 1)

    # -- pieces of a step --------------------------------------------------------------------
    def _pads(self, layout: Layout, t: Array) -> tuple[Array, Array, Array]:
        """Each pad's top centre, velocity and acceleration at time `t`."""
        xy, vxy, axy = pad_motion(t, layout.pad_origin, layout.pad_kind, layout.pad_speed,
                                  layout.pad_amplitude, layout.pad_heading, layout.pad_phase)
        top = jnp.full(xy.shape[:-1] + (1,), self.scenario.pads.height)
        flat = lambda v: jnp.concatenate([v, jnp.zeros_like(top)], -1)  # noqa: E731
        return jnp.concatenate([xy, top], -1), flat(vxy), flat(axy)

    def _discs(self, layout: Layout, crowd: Crowd, pad_pos: Array, pad_vel: Array):
        """All vertical cylinders: static cylinders, pedestrians, pads (centre, radius, top, vel)."""
        sc = self.scenario
        b = self.n_worlds
        n_p = sc.pedestrians.count
        centre = jnp.concatenate([layout.cyl[..., :2], crowd.pos, pad_pos[..., :2]], axis=1)
        radius = jnp.concatenate([layout.cyl[..., 2], jnp.full((b, n_p), sc.pedestrians.radius),
                                  jnp.full((b, self.n), sc.pads.radius)], axis=1)
        top = jnp.concatenate([layout.cyl[..., 3], jnp.full((b, n_p), sc.pedestrians.height),
                               jnp.full((b, self.n), sc.pads.height)], axis=1)
        vel = jnp.concatenate([jnp.zeros_like(layout.cyl[..., :2]), crowd.vel, pad_vel[..., :2]], axis=1)
        return centre, radius, top, vel

    def geometry(self, s: WorldState, shift: Array | None = None, lead: Array | None = None) -> Geometry:
        """What each drone senses now; with `shift` (B, N, 3) and `lead` (B, N) s, what drone i
        will sense `lead[i]` s from now, once its own queued commands have moved it by `shift[i]`
        and everything else carried on at its velocity (static solids stay put). Closest points
        are taken afresh from there: the old one, moved, overstates the clearance to a curved side."""
        sc = self.scenario
        pos, vel = self.drone_pos(s), self.drone_vel(s)
        centre, radius, top, dvel = self._discs(s.layout, s.crowd, s.pad_pos, s.pad_vel)
        p, centre = pos[:, :, None, :], centre[:, None]
        if shift is not None:
            p, centre = p + shift[:, :, None, :], centre + lead[:, :, None, None] * dvel[:, None]
        q_disc = geo.closest_on_cylinder(p, centre, radius[:, None], top[:, None])
        box = s.layout.box
        q_box = geo.closest_on_box(p, box[:, None, :, :2], box[:, None, :, 2:4], box[:, None, :, 4])
        nc = sc.obstacles.cylinders
        # Order: cylinders, boxes, pedestrians, pads (matches `_own_pad`).
        q = jnp.concatenate([q_disc[:, :, :nc], q_box, q_disc[:, :, nc:]], axis=2)
        v2 = jnp.concatenate([dvel[:, :nc], jnp.zeros_like(box[..., :2]), dvel[:, nc:]], axis=1)
        v3 = jnp.concatenate([v2, jnp.zeros_like(v2[..., :1])], -1)
        m = self.n_obstacles
        return Geometry(
            obstacle_vec=q - p,
            obstacle_vel=jnp.broadcast_to(v3[:, None], (self.n_worlds, self.n, m, 3)),
            obstacle_valid=jnp.broadcast_to(~self._own_pad, (self.n_worlds, self.n, m)),
            drone_vec=geo.pairwise(pos) if shift is None else
            geo.pairwise(pos) - shift[:, :, None] + lead[:, :, None, None] * vel[:, None],
            drone_vel=geo.pairwise(vel),
            drone_valid=jnp.broadcast_to(~np.eye(self.n, dtype=bool), (self.n_worlds, self.n, self.n)),
        )

    def _move_drones(self, s: WorldState, cmd: Array) -> tuple[object, Array]:
        dt = 1.0 / self.scenario.physics_hz

        def substep(carry, _):
            sim, ref = carry
            sim = self._aerodynamics(s, sim)
            ref, setpoint = velocity_setpoint(sim.states.pos, ref, cmd, dt)
            return (physics_step(self.drones, sim, setpoint), ref), None

        (sim, ref), _ = jax.lax.scan(substep, (s.sim, s.ref), length=self.scenario.substeps)
        return sim, ref

    def _aerodynamics(self, s: WorldState, sim):
        """The drones' states with this physics step's ground effect and downwash as their
        disturbance force (`world.aero`); unchanged where the scenario has neither."""
        on = self.scenario.aerodynamics
        if not (on.ground_effect or on.downwash):
            return sim
        pos, thrust = sim.states.pos, rotor_thrust(sim)
        force = jnp.zeros_like(pos)
        if on.ground_effect:
            height = aero.surface_below(jnp, pos, s.pad_pos, self.scenario.pads.radius)
            force = force + aero.ground_effect_force(jnp, thrust, sim.states.quat, height)
        if on.downwash:
            force = force + aero.downwash_force(jnp, pos, thrust, s.status == FLYING)
        return sim.replace(states=sim.states.replace(force=force))

    def _pin(self, sim, ref: Array, frozen: Array, pos: Array, vel: Array) -> tuple[object, Array]:
        """Overwrite the physics state of landed and crashed drones (they no longer fly)."""
        st = sim.states
        f3 = frozen[..., None]
        st = st.replace(
            pos=jnp.where(f3, pos, st.pos), vel=jnp.where(f3, vel, st.vel),
            quat=jnp.where(f3, jnp.array([0.0, 0.0, 0.0, 1.0]), st.quat),
            ang_vel=jnp.where(f3, 0.0, st.ang_vel),
        )
        return sim.replace(states=st), jnp.where(f3, jnp.concatenate([pos, vel], -1), ref)

    # -- step --------------------------------------------------------------------------------
    @partial(jax.jit, static_argnums=0)
    def step(self, s: WorldState, action: Array) -> tuple[WorldState, Geometry]:
        cmd, s = self.command(s, action)
        sim, ref = self._move_drones(s, cmd)
        return self.settle(s, sim, ref)

    def command(self, s: WorldState, action: Array) -> tuple[Array, WorldState]:
        """The velocity command (B, N, 3) the drones fly this step: clipped to the speed limit,
        delayed by the action latency, zero for drones that no longer fly."""
        sc = self.scenario
        cmd = jnp.clip(action, -sc.max_speed, sc.max_speed)
        if sc.sensing.varied_latency:
            # Each drone its own latency l: the command sent l steps ago, from the queue of the
            # longest latency's commands (oldest first) with this one appended.
            full = jnp.concatenate([s.queue, cmd[:, None]], axis=1)
            index = (sc.sensing.latency - s.layout.latency)[:, None, :, None]
            cmd = jnp.take_along_axis(full, index, axis=1)[:, 0]
            s = s.replace(queue=full[:, 1:])
        elif sc.sensing.latency:
            queue = jnp.concatenate([s.queue[:, 1:], cmd[:, None]], axis=1)
            cmd, s = s.queue[:, 0], s.replace(queue=queue)
        return jnp.where((s.status == FLYING)[..., None], cmd, 0.0), s

    def with_drones(self, s: WorldState, pos: Array, vel: Array, quat: Array, ang_vel: Array,
                    ref: Array) -> tuple[object, Array]:
        """The crazyflow states and references of `s` overwritten with drone states (B, N, ...)
        flown by another engine, in scenario order: what `settle` reads after that engine's step."""
        return s.sim.replace(states=s.sim.states.replace(pos=pos, vel=vel, quat=quat, ang_vel=ang_vel)), ref

    def refs(self, s: WorldState) -> Array:
        """The drones' reference positions and velocities (B, N, 6), in scenario order."""
        return s.ref

    def masses(self, s: WorldState) -> Array:
        """Each drone's mass this episode (B, N) in kg."""
        return drone_masses(s.sim)

    def settle(self, s: WorldState, sim, ref: Array, contacts: "Contacts | None" = None
               ) -> tuple[WorldState, Geometry]:
        """Everything of a step after the drones flew it, as named stages: the scene moves (pads,
        pedestrians), contacts are found (from our analytic shapes, or as another physics engine
        reports them), each drone's outcome is judged (landed, crashed, flying on), landed and
        crashed drones are pinned, and the closest approach is kept."""
        pos, vel = sim.states.pos, sim.states.vel
        flew = s.status == FLYING
        sep = self._separation(pos)
        pad_pos, pad_vel, pad_acc, crowd, key = self._move_scene(s)
        found = self._contacts(s.layout, crowd, pad_pos, pad_vel, pos, sep) if contacts is None else contacts
        s = self._judge(s, pos, vel, pad_pos, pad_vel, found).replace(pad_pos=pad_pos, pad_vel=pad_vel,
                                                                      pad_acc=pad_acc, crowd=crowd, key=key)
        sim, ref = self._pin_settled(s, sim, ref)
        s = s.replace(sim=sim, ref=ref)
        g = self.geometry(s)
        return self._closest_approach(s, flew, sep, g), g

    def _move_scene(self, s: WorldState) -> tuple[Array, Array, Array, Crowd, Array]:
        """Pads and pedestrians one step on: (pad_pos, pad_vel, pad_acc, crowd, the next key)."""
        sc = self.scenario
        t = ((s.step + 1) / sc.policy_hz)[:, None]
        pad_pos, pad_vel, pad_acc = self._pads(s.layout, t)
        keys = jax.vmap(lambda k: jax.random.split(k))(s.key)
        disc_c, disc_r = s.layout.cyl[..., :2], s.layout.cyl[..., 2]
        pad_r = jnp.full(pad_pos.shape[:2], sc.pads.radius)
        crowd = jax.vmap(
            lambda k, c, dc, dr, pc, pr, bx: crowd_step(
                k, c, sc.pedestrians, sc.dt, jnp.asarray(self.half),
                jnp.concatenate([dc, pc]), jnp.concatenate([dr, pr]), bx[:, :2], bx[:, 2:4])
        )(keys[:, 1], s.crowd, disc_c, disc_r, pad_pos[..., :2], pad_r, s.layout.box)
        return pad_pos, pad_vel, pad_acc, crowd, keys[:, 0]

    def _contacts(self, layout: Layout, crowd: Crowd, pad_pos: Array, pad_vel: Array, pos: Array, sep: Array
                  ) -> Contacts:
        """What each drone touches, from the analytic shapes of the scene as it now is (`sep`: the
        drones' centre distances, `_separation`)."""
        sc = self.scenario
        r, hd = sc.drones.radius, sc.drones.height / 2
        centre, radius, top, _ = self._discs(layout, crowd, pad_pos, pad_vel)
        p = pos[:, :, None, :]
        hit_disc = geo.drone_hits_cylinder(p, r, hd, centre[:, None], radius[:, None], top[:, None])
        box = layout.box
        hit_box = geo.drone_hits_box(p, r, hd, box[:, None, :, :2], box[:, None, :, 2:4], box[:, None, :, 4])
        nc, n_p = sc.obstacles.cylinders, sc.pedestrians.count
        hit_pad = hit_disc[..., nc + n_p:]  # (B, N, N): drone i touches pad j
        own = jnp.eye(self.n, dtype=bool)
        return Contacts(drone=jnp.any(sep < 2 * r, -1),
                        obstacle=jnp.any(hit_disc[..., :nc], -1) | jnp.any(hit_box, -1),
                        pedestrian=jnp.any(hit_disc[..., nc:nc + n_p], -1), floor=pos[..., 2] - hd <= 0.0,
                        other_pad=jnp.any(hit_pad & ~own, -1), own_pad=jnp.any(hit_pad & own, -1))

    def _separation(self, pos: Array) -> Array:
        """Centre distances between the drones of each world (B, N, N), a drone from itself inf."""
        return jnp.linalg.norm(geo.pairwise(pos), axis=-1) + jnp.where(jnp.eye(self.n, dtype=bool), jnp.inf, 0.0)

    def _judge(self, s: WorldState, pos: Array, vel: Array, pad_pos: Array, pad_vel: Array, c: Contacts) -> WorldState:
        """Each flying drone's outcome of the step, by the one landing rule (`touchdown`): landed,
        crashed (with the kinds of contact as event bits), or flying on; the episode's clock."""
        sc = self.scenario
        flying = s.status == FLYING
        out = jnp.any(jnp.abs(pos[..., :2]) > self.half, -1) | (pos[..., 2] > sc.arena.ceiling)
        down = touchdown(jnp, sc, pos, vel, pad_pos, pad_vel, c.own_pad)
        bits = (DRONE * c.drone + OBSTACLE * c.obstacle + PEDESTRIAN * c.pedestrian + FLOOR * c.floor
                + PAD * (c.other_pad | down.hard) + BOUNDS * out)
        bits = jnp.where(flying, bits, 0)
        crashes = bits > 0
        lands = flying & down.landed & ~crashes
        offset = jnp.concatenate([pos[..., :2] - pad_pos[..., :2], jnp.zeros_like(pos[..., :1])], -1)
        # A world's clock stops with its episode (no drone flew this step): `steps` then counts
        # the episode's own steps, not those of the batch it finished in.
        step = s.step + jnp.any(flying, -1)
        return s.replace(status=jnp.where(crashes, CRASHED, jnp.where(lands, LANDED, s.status)),
                         events=s.events | bits, step=step,
                         hold=jnp.where(crashes[..., None], pos, jnp.where(lands[..., None], offset, s.hold)),
                         touchdown_step=jnp.where(lands, step[:, None], s.touchdown_step),
                         touchdown_error=jnp.where(lands, down.error, s.touchdown_error))

    def _pin_settled(self, s: WorldState, sim, ref: Array) -> tuple[object, Array]:
        """Landed drones sit on their pad's top and ride along; crashed ones stay where they stopped."""
        hd = self.scenario.drones.height / 2
        on_pad = s.pad_pos + s.hold * jnp.array([1.0, 1.0, 0.0]) + jnp.array([0.0, 0.0, hd])
        landed = (s.status == LANDED)[..., None]
        return self._pin(sim, ref, s.status != FLYING, jnp.where(landed, on_pad, s.hold), jnp.where(landed, s.pad_vel, 0.0))

    def _closest_approach(self, s: WorldState, flew: Array, sep: Array, g: Geometry) -> WorldState:
        """The smallest gap each drone has kept to any solid or drone while it flew (`flew`: the
        drones flying at the start of the step)."""
        r = self.scenario.drones.radius
        clearance = jnp.min(jnp.where(g.obstacle_valid, jnp.linalg.norm(g.obstacle_vec, axis=-1), jnp.inf), -1) - r
        clearance = jnp.minimum(clearance, jnp.min(sep, -1) - 2 * r)
        return s.replace(min_separation=jnp.where(flew, jnp.minimum(s.min_separation, clearance), s.min_separation))
