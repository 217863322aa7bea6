"""The Crazyflie's onboard chain, for drones whose rigid-body physics another engine integrates.

Per physics step, the stages the fast simulator runs, with crazyflow's own functions: the velocity
command's slewing reference (`world.drones.velocity_setpoint`), Mellinger's position and attitude
controllers, the power distribution to rotor speeds and crazyflow's rotor lag — and from the rotor
speeds, the first-principles model's per-rotor thrusts, the rotors' drag torque about the body's
z axis, the propellers' gyroscopic torque and the body drag. The engine applies those forces and
torques; it integrates the rigid body itself. Jitted over the whole swarm (one call per physics
step, vmapped over the drones with each drone's model parameters): this chain in eager numpy
took 0.7 ms per step for four drones, most of the engine's time.
"""

from __future__ import annotations

from functools import partial

import crazyflow  # noqa: F401  (crazyflow must be imported before scipy: it sets scipy's array API flag)
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array
from jax.scipy.spatial.transform import Rotation

from safeswarm.world.drones import rotor_speed_for, trimmed_controller_mass, velocity_setpoint

RPM_TO_RAD = 2 * np.pi / 60


@struct.dataclass
class ControlState:
    """What the onboard chain carries from one physics step to the next, (N, ...) per drone."""

    ref: Array  # (N, 6) reference position and velocity
    pos_err_i: Array  # (N, 3) position integral
    r_int_error: Array  # (N, 3) attitude integral
    prev_ang_vel: Array  # (N, 3) body rates of the previous step
    rotor_vel: Array  # (N, 4) rotor speeds (RPM)
    rotor_cmd: Array  # (N, 4) the rotor speeds last commanded (RPM): what the rotors' lag chases


def wrench_rows(packed) -> list[list[float]]:
    """What the rotors exert during a physics step, as `SwarmControl.step` packs it (one transfer
    from the device), per drone as a plain list (what `engine.Scene.fly` hands to PyBullet):
    [0:4] thrust (N) along each rotor's axis (body z) at `SwarmControl.rotor_pos`, [4:7] rotor
    drag (yaw) and gyroscopic torque, world frame, [7:10] body drag force, world frame."""
    return np.asarray(packed, np.float64).tolist()


def _group_params(model: str, ctrl_mass: float) -> dict:
    from crazyflow.control.core import load_fn_params
    from crazyflow.control.mellinger.control import attitude2force_torque, force_torque2rotor_vel, state2attitude
    from crazyflow.dynamics.core import load_fn_params as load_dynamics
    from crazyflow.dynamics.first_principles.dynamics import dynamics
    from crazyflow.sim.sim import Dynamics, rotor_vel_limits

    state = dict(load_fn_params(state2attitude, model, xp=jnp))
    state["mass"] = jnp.float32(ctrl_mass)  # trimmed to hover, as in the fast simulator
    dyn = {k: jnp.asarray(v, jnp.float32) for k, v in load_dynamics(dynamics, model).items()}
    return {"state": state, "att": dict(load_fn_params(attitude2force_torque, model, xp=jnp)),
            "ft": dict(load_fn_params(force_torque2rotor_vel, model, xp=jnp)), "dyn": dyn,
            "rpm": tuple(float(x) for x in rotor_vel_limits(Dynamics.first_principles, model))}


def rotor_positions(model: str) -> np.ndarray:
    """(4, 3) rotor positions in the body frame: a thrust f at (x, y) gives the torque (y·f, −x·f),
    the mixing matrix's roll and pitch rows times the arm."""
    from crazyflow.dynamics.core import load_fn_params
    from crazyflow.dynamics.first_principles.dynamics import dynamics

    d = load_fn_params(dynamics, model)
    mix, arm = np.asarray(d["mixing_matrix"], np.float64), float(np.ravel(d["L"])[0])
    return np.stack([-mix[1] * arm, mix[0] * arm, np.zeros(4)], axis=-1)


def _chain(p: dict, cs: ControlState, pos, quat, vel, ang_vel_body, setpoint, freq: int):
    """One drone's onboard chain for one physics step (vmapped over the swarm, parameters per drone)."""
    from crazyflow.control.mellinger.control import _attitude2force_torque, force_torque2rotor_vel, state2attitude

    rpyt, pos_err_i = state2attitude(pos, quat, vel, setpoint, cs.pos_err_i, ctrl_freq=freq, **p["state"])
    rate_des = setpoint[13:16]
    force, torque, r_int = _attitude2force_torque(quat, ang_vel_body, rpyt[:3], rate_des, rpyt[3],
                                                  cs.prev_ang_vel, rate_des, cs.r_int_error, freq, **p["att"])
    cmd = jnp.clip(force_torque2rotor_vel(jnp.reshape(force, (1,)), torque, **p["ft"]), p["rpm"][0], p["rpm"][1])
    d = p["dyn"]
    w = cs.rotor_vel  # this step's forces from the rotor speeds now (explicit Euler, as crazyflow)
    k, c, a = d["rpm2thrust"], d["rpm2torque"], d["rotor_dyn_coef"]
    rotor_force = k[0] + k[1] * w + k[2] * w ** 2
    rotor_torque = c[0] + c[1] * w + c[2] * w ** 2
    w_dot = jnp.where(cmd > w, a[0] * (cmd - w) + a[1] * (cmd ** 2 - w ** 2), a[2] * (cmd - w) + a[3] * (cmd ** 2 - w ** 2))
    mix = d["mixing_matrix"]
    spin = mix[-1] * d["prop_inertia"]
    h = jnp.sum(spin * w * RPM_TO_RAD)
    h_dot = jnp.sum(spin * w_dot * RPM_TO_RAD)
    torque_body = jnp.stack([ang_vel_body[1] * h, -ang_vel_body[0] * h, jnp.dot(rotor_torque, mix[-1]) + h_dot])
    new = cs.replace(pos_err_i=pos_err_i, r_int_error=r_int, prev_ang_vel=ang_vel_body, rotor_vel=w + w_dot / freq,
                     rotor_cmd=cmd)
    return new, rotor_force, torque_body


def _per_drone(models: list[str], dynamics: str, freq: int) -> dict:
    """Every parameter of the chain stacked over the swarm's drones (N, ...), so one vmapped
    computation serves a swarm of mixed models."""
    per_model = {m: _group_params(m, trimmed_controller_mass(m, dynamics, freq)) for m in dict.fromkeys(models)}
    flat = lambda m: {**{f"state.{k}": v for k, v in per_model[m]["state"].items()},  # noqa: E731
                      **{f"att.{k}": v for k, v in per_model[m]["att"].items()},
                      **{f"ft.{k}": v for k, v in per_model[m]["ft"].items()},
                      **{f"dyn.{k}": v for k, v in per_model[m]["dyn"].items()},
                      "rpm": jnp.asarray(per_model[m]["rpm"])}
    stacked = {k: jnp.stack([jnp.asarray(flat(m)[k], jnp.float32) for m in models]) for k in flat(models[0])}
    out: dict = {"state": {}, "att": {}, "ft": {}, "dyn": {}}
    for key, v in stacked.items():
        if key == "rpm":
            out["rpm"] = v
        else:
            part, name = key.split(".", 1)
            if part == "dyn" and name in ("rpm2thrust", "rpm2torque", "rotor_dyn_coef", "prop_inertia", "L"):
                v = jnp.reshape(v, (len(models), -1))
            out[part][name] = v
    return out


class SwarmControl:
    """The onboard chain of every drone of a swarm (models may differ), one jitted call per step."""

    def __init__(self, models: list[str], dynamics: str, freq: int):
        if dynamics != "first_principles":
            from safeswarm.errors import SafeSwarmError

            raise SafeSwarmError(f"drones.dynamics: the pybullet backend needs first_principles (rotor forces), "
                                 f"got {dynamics!r}")
        self.models = list(models)
        self.freq = freq
        self.params = _per_drone(self.models, dynamics, freq)
        self.rotor_pos = np.stack([rotor_positions(m) for m in models])  # (N, 4, 3)
        self.drag = self.params["dyn"]["drag_matrix"]  # (N, 3, 3)

    def initial(self, pos: np.ndarray, masses: np.ndarray) -> ControlState:
        """At rest at pos (N, 3), rotors at hover speed for each drone's mass (N,)."""
        n = len(self.models)
        curves = np.asarray(self.params["dyn"]["rpm2thrust"], np.float64)  # (N, 3)
        rpm = np.stack([np.full(4, rotor_speed_for(curves[i], masses[i] * 9.81 / 4, np)) for i in range(n)])
        z3 = jnp.zeros((n, 3), jnp.float32)
        return ControlState(ref=jnp.concatenate([jnp.asarray(pos, jnp.float32), z3], -1), pos_err_i=z3,
                            r_int_error=z3, prev_ang_vel=z3, rotor_vel=jnp.asarray(rpm, jnp.float32),
                            rotor_cmd=jnp.asarray(rpm, jnp.float32))

    @partial(jax.jit, static_argnums=0)
    def step(self, cs: ControlState, pos, quat, vel, ang_vel_world, cmd_vel) -> tuple[ControlState, Array]:
        """One physics step of every drone: state (N, ...) in the world frame, quat xyzw body to
        world, cmd_vel (N, 3) the velocity command of this policy step. Returns the wrench packed
        (N, 10) for one transfer: `wrench_rows`."""
        pos, quat, vel = (jnp.asarray(x, jnp.float32) for x in (pos, quat, vel))
        rot = Rotation.from_quat(quat)
        ang_vel_body = rot.inv().apply(jnp.asarray(ang_vel_world, jnp.float32))
        ref, setpoint = velocity_setpoint(pos, cs.ref, jnp.asarray(cmd_vel, jnp.float32), 1.0 / self.freq)
        chain = jax.vmap(partial(_chain, freq=self.freq))
        new, rotor_force, torque_body = chain(self.params, cs, pos, quat, vel, ang_vel_body, setpoint)
        drag_body = (self.drag @ rot.inv().apply(vel)[..., None])[..., 0]
        packed = jnp.concatenate([rotor_force, rot.apply(torque_body), rot.apply(drag_body)], -1)
        return new.replace(ref=ref), packed
