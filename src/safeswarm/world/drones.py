"""The drones: crazyflow's dynamics and onboard Mellinger controller, commanded by velocity.

A swarm may mix crazyflow models. crazyflow builds one model per `Sim`; a mixed swarm is flown by
one pipeline all the same, vmapped over the drones with each drone's own model parameters (the
models of one dynamics have parameters of the same shapes), so a swarm of four models costs one
computation over all its drones, not four.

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
    """Rotor speed (RPM) at which one rotor of thrust curve [k0, k1, k2] (the last axis; leading
    axes per drone) gives `thrust` (N)."""
    c = xp.asarray(rpm2thrust)
    k0, k1, k2 = c[..., 0], c[..., 1], c[..., 2]
    return (-k1 + xp.sqrt(k1 ** 2 - 4 * k2 * (k0 - thrust))) / (2 * k2)


def model_mass(sim) -> float:
    """The nominal mass (kg) of a crazyflow `Sim`'s drone model."""
    return float(np.ravel(sim.data.params.mass)[0])


def hover_rotor_speed(params, mass: Array) -> Array | None:
    """Rotor speed (RPM) at which four rotors carry `mass`; None for models without rotors."""
    if not hasattr(params, "rpm2thrust"):
        return None
    return rotor_speed_for(params.rpm2thrust, mass * 9.81 / 4)


def drone_masses(data) -> Array:
    """Each drone's mass this episode (B, n) in kg."""
    lead = data.states.pos.shape[:2]
    return jnp.broadcast_to(jnp.reshape(data.params.mass, lead + (-1,))[..., 0], lead)


def rotor_thrust(data) -> Array:
    """Each drone's total rotor thrust (B, n) N, from its rotor speeds and thrust curve; for
    models without rotors, its weight (what the thrust is near hover)."""
    if not hasattr(data.params, "rpm2thrust"):
        return drone_masses(data) * 9.81
    c, w = jnp.asarray(data.params.rpm2thrust), data.states.rotor_vel
    return jnp.sum(c[..., 0] + c[..., 1] * w + c[..., 2] * w * w, -1)


def set_start(data, pos: Array, mass_scale: Array, ctrl_mass, nominal_mass):
    """Put the drones at `pos` (B, n, 3), at rest, hovering, with their episode masses
    (`nominal_mass` times `mass_scale`, (B, n)); `ctrl_mass` and `nominal_mass` are a float for
    one model, one value per drone for a mixed swarm (`SwarmPhysics`)."""
    states = data.states
    mass = (jnp.asarray(nominal_mass, jnp.float32) * mass_scale)[..., None]
    rpm = hover_rotor_speed(data.params, mass)
    states = states.replace(
        pos=pos,
        vel=jnp.zeros_like(states.vel),
        ang_vel=jnp.zeros_like(states.ang_vel),
        quat=jnp.zeros_like(states.quat).at[..., 3].set(1.0),
        rotor_vel=states.rotor_vel if rpm is None else jnp.broadcast_to(rpm, states.rotor_vel.shape),
    )
    sp = dict(data.controls.state.params)
    sp["mass"] = jnp.broadcast_to(jnp.asarray(ctrl_mass, jnp.float32), jnp.shape(sp["mass"]))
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


MIXED = "mixed"  # SwarmPhysics.model of a swarm of several models


@dataclass(frozen=True)
class SwarmPhysics:
    """The one crazyflow pipeline that flies a swarm: crazyflow's own step over (B, n) for one
    model; for a mixed swarm the same pipeline vmapped over the drones, each drone's model
    parameters stacked along a leading axis (`axes`: how each SimData leaf is mapped)."""

    model: str  # the crazyflow model, or MIXED
    ctrl_mass: object  # the controller's thrust feed-forward mass, trimmed to hover (float, or (n,))
    nominal_mass: object  # the model's mass (float, or (n,))
    step_fns: tuple  # (name, function) of crazyflow's pipeline stages of one physics step
    default: object  # crazyflow SimData for (B, n) at the default state
    axes: object = None  # mixed: the vmap axis of each SimData leaf (1: world-batched, 0: per drone)
    rotor_limits: tuple = ()  # mixed: each drone's rotor command limits (lower (n,), upper (n,))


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
    nominal = model_mass(sim)
    candidates = nominal * np.linspace(0.6, 1.6, n)
    pos = jnp.zeros((n, 1, 3)).at[..., 2].set(1.0)
    data = set_start(sim.data, pos, jnp.ones((n, 1)), 0.0, nominal)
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


def _leaf_axis(path, _leaf) -> int:
    """How a mixed swarm's SimData leaf is vmapped over the drones: 1, world-batched (B, n, ...),
    as states and controller memories are; 0, a model parameter stacked per drone (n, ...); -1,
    shared by every drone (the step counters, the core)."""
    keys = [getattr(k, "name", getattr(k, "key", None)) for k in path]
    if keys[0] == "core" or keys[-1] == "steps":
        return -1
    if keys[0] == "params" and keys[-1] == "mass":
        return 1  # each world's episode masses, (B, n, 1) once `set_start` has drawn them
    return 0 if "params" in keys else 1


def _mixed(models: list[str], dynamics: str, n_worlds: int, freq: int) -> SwarmPhysics:
    from crazyflow.sim.sim import rotor_vel_limits

    n = len(models)
    template = make_sim(models[0], dynamics, n_worlds, n, freq)
    one = {m: template if m == models[0] else make_sim(m, dynamics, 1, 1, freq) for m in dict.fromkeys(models)}
    data = template.data
    axes = jax.tree_util.tree_map_with_path(_leaf_axis, data)
    per_model = {m: jax.tree.leaves(s.data) for m, s in one.items()}
    nominal = np.array([model_mass(one[m]) for m in models], np.float32)

    def stacked(i, axis, leaf):
        if axis != 0:
            return leaf
        return jnp.stack([jnp.asarray(per_model[m][i]) for m in models])

    leaves = [stacked(i, a, x) for i, (a, x) in enumerate(zip(jax.tree.leaves(axes), jax.tree.leaves(data)))]
    data = jax.tree.unflatten(jax.tree.structure(data), leaves)
    data = data.replace(params=data.params.replace(
        mass=jnp.broadcast_to(jnp.asarray(nominal)[None, :, None], (n_worlds, n, 1))))
    limits = {m: rotor_vel_limits(one[m].dynamics, one[m].drone) for m in one}
    return SwarmPhysics(
        model=MIXED,
        ctrl_mass=np.array([trimmed_controller_mass(m, dynamics, freq) for m in models], np.float32),
        nominal_mass=nominal, step_fns=tuple(template.step_pipeline.items()), default=data, axes=axes,
        rotor_limits=(np.array([limits[m][0] for m in models], np.float32),
                      np.array([limits[m][1] for m in models], np.float32)))


def build_drones(models: list[str], dynamics: str, n_worlds: int, freq: int) -> SwarmPhysics:
    """The swarm's one pipeline (drone i is `models[i]`): crazyflow's own for one model, vmapped
    over the drones for several."""
    if len(set(models)) > 1:
        return _mixed(models, dynamics, n_worlds, freq)
    sim = make_sim(models[0], dynamics, n_worlds, len(models), freq)
    return SwarmPhysics(model=models[0], ctrl_mass=trimmed_controller_mass(models[0], dynamics, freq),
                        nominal_mass=model_mass(sim),
                        step_fns=tuple(sim.step_pipeline.items()), default=sim.data)


def physics_step(physics: SwarmPhysics, data, cmd: Array):
    """One crazyflow physics step of the swarm under the full-state setpoint `cmd`."""
    data = data.replace(controls=data.controls.replace(state=data.controls.state.replace(staged_cmd=cmd)))
    if physics.axes is None:
        for _, fn in physics.step_fns:
            data = fn(data)
        return data
    return _mixed_step(physics, data)


def _mixed_step(physics: SwarmPhysics, data):
    from crazyflow.sim.sim import clip_rotor_vel_cmd

    clip = dict(physics.step_fns)["clip_rotor_vel_cmd"]
    axes = physics.axes
    in_axes = jax.tree.map(lambda a: None if a < 0 else a, axes)

    def one_drone(d, lower, upper):
        # Each drone as a one-drone crazyflow swarm: world-batched leaves get their drone axis back.
        d = jax.tree.map(lambda a, x: jnp.expand_dims(x, 1) if a == 1 else x, axes, d)
        for name, fn in physics.step_fns:
            if name == "clip_rotor_vel_cmd":  # the limits are each drone's model's
                d = clip_rotor_vel_cmd(d, lower, upper, clip.keywords["dynamics"])
            else:
                d = fn(d)
        return jax.tree.map(lambda a, x: jnp.squeeze(x, 1) if a == 1 else x, axes, d)

    lower, upper = (jnp.asarray(x) for x in physics.rotor_limits)
    return jax.vmap(one_drone, in_axes=(in_axes, 0, 0), out_axes=in_axes)(data, lower, upper)
