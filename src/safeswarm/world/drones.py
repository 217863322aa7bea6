"""The drones: crazyflow's dynamics and onboard Mellinger controller, commanded by velocity.

A swarm may mix crazyflow models. crazyflow simulates one model per `Sim`, so the swarm is split
into groups of one model each, every group a crazyflow pipeline of its own; the world gathers the
groups back into scenario order, so drone i is always the scenario's drone i.

A world-frame velocity command is tracked the way a Crazyflie's high-level setpoint would be:
the full-state setpoint carries a reference velocity that slews toward the command at a bounded
acceleration (crazyflow's Mellinger controller has no tilt limit; an unslewed step in the
command saturates the motors and can flip a first-principles drone), and a reference position
that integrates it, kept on a short leash so that a blocked drone does not wind up.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from safeswarm.files import write_text_atomic
from safeswarm.runtime import cache_dir

LEASH = 0.05  # m: largest gap between the reference position and the drone
MAX_ACCEL = 2.0  # m/s^2: slew limit of the reference velocity's change as a vector (about 12 degrees
# of tilt). Limited per axis instead, a command reversing in all three axes asked for 3.5 m/s^2, and
# the light cf2x_L250/P250 models (thrust-to-weight 1.5, slow rotors), descending with little thrust
# left to steer, flipped under a policy oscillating at about 1.5 Hz (164 of 256 in a test).


@contextlib.contextmanager
def _quiet():
    # crazyflow/MuJoCo print warnings about optional back-ends and model specs on every Sim
    # (MuJoCo's from C, past Python's sys.stderr); they are noise here. Errors still raise.
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def make_sim(model: str, dynamics: str, n_worlds: int, n_drones: int, freq: int):
    from crazyflow import Sim
    from crazyflow.control import Control

    with _quiet():
        return Sim(
            n_worlds=n_worlds, n_drones=n_drones, drone=model, dynamics=dynamics,
            control=Control.state, freq=freq, state_freq=freq, attitude_freq=freq,
            force_torque_freq=freq,
        )


def rotor_speed_for(rpm2thrust, thrust, xp=jnp):
    """Rotor speed (RPM) at which one rotor of thrust curve [k0, k1, k2] gives `thrust` (N)."""
    c = xp.ravel(xp.asarray(rpm2thrust))
    return (-c[1] + xp.sqrt(c[1] ** 2 - 4 * c[2] * (c[0] - thrust))) / (2 * c[2])


def hover_rotor_speed(params, mass: Array) -> Array | None:
    """Rotor speed (RPM) at which four rotors carry `mass`; None for models without rotors."""
    if not hasattr(params, "rpm2thrust"):
        return None
    return rotor_speed_for(params.rpm2thrust, mass * 9.81 / 4)


def group_masses(data) -> Array:
    """Each drone's mass this episode (B, n) in kg, of one group."""
    lead = data.states.pos.shape[:2]
    return jnp.broadcast_to(jnp.reshape(data.params.mass, lead + (-1,))[..., 0], lead)


def rotor_thrust(data) -> Array:
    """Each drone's total rotor thrust (B, n) N, from its rotor speeds and thrust curve; for
    models without rotors, its weight (what the thrust is near hover)."""
    if not hasattr(data.params, "rpm2thrust"):
        return group_masses(data) * 9.81
    c, w = jnp.asarray(data.params.rpm2thrust), data.states.rotor_vel
    return jnp.sum(c[..., 0] + c[..., 1] * w + c[..., 2] * w * w, -1)


def set_start(data, pos: Array, mass_scale: Array, ctrl_mass: float):
    """Put a group's drones at `pos` (B, n, 3), at rest, hovering, with their episode masses."""
    states = data.states
    nominal = jnp.ravel(data.params.mass)[0]
    mass = nominal * mass_scale[..., None]
    rpm = hover_rotor_speed(data.params, mass)
    states = states.replace(
        pos=pos,
        vel=jnp.zeros_like(states.vel),
        ang_vel=jnp.zeros_like(states.ang_vel),
        quat=jnp.zeros_like(states.quat).at[..., 3].set(1.0),
        rotor_vel=states.rotor_vel if rpm is None else jnp.broadcast_to(rpm, states.rotor_vel.shape),
    )
    sp = dict(data.controls.state.params)
    sp["mass"] = jnp.full_like(jnp.asarray(sp["mass"], dtype=jnp.float32), ctrl_mass)
    state_ctrl = data.controls.state.replace(params=sp)
    return data.replace(
        states=states,
        params=data.params.replace(mass=mass),
        controls=data.controls.replace(state=state_ctrl),
    )


def slew(xp, ref_vel, vel_cmd, dt: float):
    """The reference velocity after `dt` s of slewing toward the command at MAX_ACCEL (as a
    vector). Slewing along a straight line, n steps of dt are one step of n·dt: the ground
    station advances its drones' references once a policy period with this and gets the world's."""
    change = vel_cmd - ref_vel
    size = xp.sqrt(xp.sum(change * change, axis=-1, keepdims=True))
    return ref_vel + change * xp.minimum(1.0, MAX_ACCEL * dt / xp.maximum(size, 1e-9))


def velocity_setpoint(pos: Array, ref: Array, vel_cmd: Array, dt: float) -> tuple[Array, Array]:
    """Advance the reference (..., 6: position, velocity) toward the command; build the
    16-element state setpoint with the slewing velocity and its acceleration as feed-forward."""
    vel = slew(jnp, ref[..., 3:], vel_cmd, dt)
    ref_pos = ref[..., :3] + vel * dt
    ref_pos = pos + jnp.clip(ref_pos - pos, -LEASH, LEASH)
    cmd = jnp.zeros(pos.shape[:-1] + (16,), pos.dtype)
    cmd = cmd.at[..., 0:3].set(ref_pos).at[..., 3:6].set(vel)
    cmd = cmd.at[..., 12].set(1.0)
    return jnp.concatenate([ref_pos, vel], -1), cmd


@dataclass(frozen=True)
class DroneGroup:
    model: str
    index: np.ndarray  # positions of this group's drones in the swarm
    ctrl_mass: float  # the controller's thrust feed-forward mass, trimmed to hover
    step_fns: tuple  # crazyflow pipeline stages of one physics step
    default: object  # crazyflow SimData for (B, n) at the default state


def _trim_path(model: str, dynamics: str, freq: int) -> str:
    import crazyflow

    return str(cache_dir() / f"trim-{crazyflow.__version__}-{model}-{dynamics}-{freq}.json")


@lru_cache(maxsize=None)
def trimmed_controller_mass(model: str, dynamics: str, freq: int) -> float:
    """The controller mass that makes the nominal model hover without steady-state error.

    crazyflow's controller parameters carry the firmware's thrust conversion, which does not
    match every identified model; a real Crazyflie is trimmed the same way before flight. Found
    by hovering a batch of candidate masses for one second and interpolating the zero of the
    height drift. Cached on disk per crazyflow version, model, dynamics and rate.
    """
    path = _trim_path(model, dynamics, freq)
    with contextlib.suppress(OSError, ValueError, KeyError):
        with open(path) as f:
            return float(json.load(f)["ctrl_mass"])
    n = 64
    sim = make_sim(model, dynamics, n, 1, freq)
    nominal = float(np.ravel(sim.data.params.mass)[0])
    candidates = nominal * np.linspace(0.6, 1.6, n)
    pos = jnp.zeros((n, 1, 3)).at[..., 2].set(1.0)
    data = set_start(sim.data, pos, jnp.ones((n, 1)), 0.0)
    sp = dict(data.controls.state.params)
    sp["mass"] = jnp.asarray(candidates, jnp.float32).reshape(n, 1, 1)
    data = data.replace(controls=data.controls.replace(state=data.controls.state.replace(params=sp)))
    cmd = jnp.zeros((n, 1, 16)).at[..., 0:3].set(pos).at[..., 12].set(1.0)
    from crazyflow.sim.functional import state_control

    data = state_control(data, cmd)
    data = jax.jit(sim._step, static_argnames="n_steps")(data, n_steps=freq)
    drift = np.asarray(data.states.pos[:, 0, 2]) - 1.0
    order = np.argsort(drift)
    ctrl_mass = float(np.interp(0.0, drift[order], candidates[order]))
    with contextlib.suppress(OSError):
        cache_dir().mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(path), json.dumps({"ctrl_mass": ctrl_mass, "nominal_mass": nominal}))
    return ctrl_mass


def build_groups(models: list[str], dynamics: str, n_worlds: int, freq: int) -> tuple[DroneGroup, ...]:
    groups = []
    for model in dict.fromkeys(models):
        index = np.array([i for i, m in enumerate(models) if m == model])
        sim = make_sim(model, dynamics, n_worlds, len(index), freq)
        groups.append(DroneGroup(model=model, index=index,
                                 ctrl_mass=trimmed_controller_mass(model, dynamics, freq),
                                 step_fns=tuple(sim.step_pipeline.values()), default=sim.data))
    return tuple(groups)


def physics_step(group: DroneGroup, data, cmd: Array):
    """One crazyflow physics step of a group under the full-state setpoint `cmd`."""
    data = data.replace(controls=data.controls.replace(state=data.controls.state.replace(staged_cmd=cmd)))
    for fn in group.step_fns:
        data = fn(data)
    return data
