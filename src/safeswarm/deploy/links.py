"""A drone as the ground station sees it: the real one over cflib, or the simulator's.

Both give the station the same calls: connect, arm, takeoff, velocity setpoints, extpos, the
landing sequence (notify-setpoint-stop, then high-level land: the Crazyflie ignores a land while
low-level setpoints are still valid), emergency stop and its watchdog, and the telemetry the
interlocks and the policy read (battery, the drone's own position and velocity estimate, when it
last answered). Every call
is recorded with its time, so the tests can check order and rates.

`SimSwarm` is the rehearsal: the fast simulator (one world of the flight's scenario) stepped on
its clock (`deploy.clock`), and the firmware's rules for what a command does (`arm`, `takeoff`,
`velocity`, `notify_stop`, `land`, `stop_motors`, `emergency_stop`, `watchdog`): velocity setpoints only once
flying; a high-level land ignored while low-level setpoints are valid; 0.5 s without a setpoint
→ hover in place, 2 s → motors cut; an emergency-stop watchdog that, once fed, cuts the motors
when it goes 1 s unfed. Faults can be injected (`deploy.faults`): mocap dropout, freeze and
noise; radio packet loss, latency and link loss; battery sag; a drifting estimate. Two ways in:
`SimLink` calls those rules directly; `crtp_peer.CrtpPeer` decodes them from CRTP packets that
the real cflib sends over its `udp://` link. What it does not model: the radio's own latency and
loss (only as injected faults), the firmware's high-level planner (a takeoff or land here is a
velocity ramp), and an emergency stop (a real drone falls; here it freezes where it is).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from safeswarm.deploy.clock import WallClock
from safeswarm.errors import SafeSwarmError

SETPOINT_LEVEL_S = 0.5  # firmware: this long without a setpoint, it levels out (here: holds still)
SETPOINT_CUT_S = 2.0  # and this long, the motors are cut
ESTIMATE_VARIABLES = tuple(f"stateEstimate.{n}" for n in ("x", "y", "z", "vx", "vy", "vz"))
"""What the station logs of each drone's own state estimate (its Kalman filter's)."""
WATCHDOG_S = 1.0  # the emergency-stop watchdog, once fed, cuts the motors after this long unfed


class CallLog:
    def __init__(self, clock=None):
        self.calls: list[tuple[float, int, str]] = []
        self._lock = threading.Lock()
        self.clock = clock or WallClock()

    def add(self, drone: int, name: str):
        with self._lock:
            self.calls.append((self.clock.now(), drone, name))

    def of(self, drone: int, name: str | None = None) -> list[tuple[float, str]]:
        with self._lock:
            return [(t, n) for t, d, n in self.calls if d == drone and (name is None or n == name)]


class SimSwarm:
    """The flight's scenario in the fast simulator, stepped at its policy rate on the flight's
    clock (in real time, or as fast as it goes on a `SimClock`)."""

    def __init__(self, scenario, log: CallLog | None = None, *, drones=None, key=None, airborne: bool = False):
        """`drones` (`deploy.physics`): the simulator the drones fly in (default the JAX world);
        one can serve many rehearsals, its program compiled once. `key` (1,) is the episode's
        key (default the evaluator's first of seed 0); `airborne`: the drones start armed and
        hovering where the episode puts them, as the evaluator's do, instead of idle."""
        from safeswarm.deploy.physics import JaxDrones
        from safeswarm.evaluation.runner import episode_keys

        self.sc = scenario
        self.drones = drones or JaxDrones(scenario)
        self.env = self.drones.env
        self.world = self.env.world
        self.s = self.drones.reset(episode_keys(0, 0, 1) if key is None else key)
        self.n = scenario.n_drones
        self.dt = 1.0 / scenario.policy_hz
        self.log = log or CallLog()
        self.clock = self.log.clock
        self.lock = threading.Lock()
        self.mode = ["hover_hl" if airborne else "idle"] * self.n
        self.cmd = np.zeros((self.n, 3))
        self.target_z = np.zeros(self.n)
        self.ramp = np.ones(self.n)
        self.pos, self.vel, self.quat = self._read(self.s)
        self.pad_pos = np.asarray(self.s.pad_pos)[0]
        self.status = np.asarray(self.s.status)[0]
        self.t0 = self.clock.now()
        # Faults (the tests and the operator's rehearsal inject them)
        self.mocap_frozen = np.zeros(self.n, bool)
        self.link_lost = np.zeros(self.n, bool)
        self.battery = np.full(self.n, 4.1)
        self.drain_v_per_s = 0.0
        self.estimate_offset = np.zeros((self.n, 3))
        self.mocap_stuck = np.full((self.n, 3), np.nan)  # a frozen feed's pose (NaN: live)
        self.mocap_noise = np.zeros(self.n)  # m, standard deviation added to each pose
        self.mocap_error = np.zeros(self.n)  # m, the last pose's error (the noise drawn)
        self.packet_loss = np.zeros(self.n)  # share of radio packets lost, each way
        self.command_delay = np.zeros(self.n)  # s a command takes to reach the drone
        self._delayed: list[tuple[float, int, Callable]] = []  # commands on their way: (due, order, call)
        self.rng = np.random.default_rng(0)  # the faults' draws: the same flight, the same log
        self.peers = []  # the CRTP peers speaking for these drones, if the rehearsal uses them
        self.armed = np.full(self.n, airborne)
        self.setpoint_t = np.full(self.n, np.inf)  # when the last low-level setpoint came
        self.watchdog_t = np.full(self.n, np.inf)  # when the watchdog was last fed (inf: never)
        self._loop = None
        self.frame_t = self.clock.now()  # when the simulator produced its latest state

    def _read(self, s):
        w = self.world
        return (np.asarray(w.drone_pos(s))[0], np.asarray(w.drone_vel(s))[0], np.asarray(w.drone_quat(s))[0])

    def start(self):
        self.drones.warm_up(self.s)  # compile before the clock matters
        self.t0 = self.clock.now()
        self._loop = self.clock.every(self.dt, self._tick, "sim-swarm")

    def close(self):
        if self._loop is not None:
            self._loop.stop()

    # -- the firmware's rules (the caller holds no lock) ----------------------------------------
    def arm(self, i: int):
        with self.lock:
            self.armed[i] = True

    def takeoff(self, i: int, height: float, duration: float):
        with self.lock:
            if self.armed[i] and self.mode[i] in ("idle", "takeoff", "hover_hl"):
                self.mode[i], self.target_z[i], self.ramp[i] = "takeoff", height, duration

    def velocity(self, i: int, v):
        with self.lock:
            if self.mode[i] in ("takeoff", "velocity", "hover_hl"):
                self.mode[i] = "velocity"
                self.cmd[i] = np.asarray(v, float)
                self.setpoint_t[i] = self.clock.now()

    def notify_stop(self, i: int):
        with self.lock:
            if self.mode[i] == "velocity":
                self.mode[i] = "hover_hl"

    def land(self, i: int, height: float, duration: float):
        with self.lock:
            # The firmware ignores a land while low-level setpoints are valid: so does this.
            if self.mode[i] in ("hover_hl", "takeoff"):
                self.mode[i], self.target_z[i], self.ramp[i] = "land", height, duration

    def emergency_stop(self, i: int):
        with self.lock:
            self.mode[i] = "stopped"

    def stop_motors(self, i: int):
        """The high-level stop: motors off, not latched (the drone may take off again)."""
        with self.lock:
            if self.mode[i] != "stopped":
                self.mode[i] = "idle"

    def watchdog(self, i: int):
        with self.lock:
            self.watchdog_t[i] = self.clock.now()

    def _timeouts(self, now: float):
        """The firmware's own safety nets, with the lock held."""
        for i, m in enumerate(self.mode):
            if m not in ("idle", "stopped") and now - self.watchdog_t[i] > WATCHDOG_S:
                self.mode[i] = "stopped"
            elif m == "velocity" and now - self.setpoint_t[i] > SETPOINT_CUT_S:
                self.mode[i] = "stopped"

    def _velocity(self) -> np.ndarray:
        v = np.zeros((self.n, 3))
        now = self.clock.now()
        for i, m in enumerate(self.mode):
            if m == "velocity":
                # A setpoint older than the level-out time: the firmware holds still.
                v[i] = self.cmd[i] if now - self.setpoint_t[i] <= SETPOINT_LEVEL_S else 0.0
            elif m in ("takeoff", "land"):
                dz = self.target_z[i] - self.pos[i, 2]
                v[i, 2] = np.clip(dz / max(self.ramp[i], 0.2) * 2.0, -0.5, 0.5)
        return v

    def deliver(self, call: Callable, delay: float) -> None:
        """A command reaching the drone `delay` s from now (at once if 0), in the order sent."""
        if delay <= 0 and not self._delayed:
            call()
            return
        with self.lock:
            due = self.clock.now() + delay
            if self._delayed:  # a radio keeps its packets in order
                due = max(due, self._delayed[-1][0])
            self._delayed.append((due, len(self._delayed), call))

    def _arrivals(self, now: float) -> None:
        with self.lock:
            due = [c for c in self._delayed if c[0] <= now]
            self._delayed = [c for c in self._delayed if c[0] > now]
        for _, _, call in due:
            call()

    def _tick(self, now: float):
        """One policy period of the simulated drones under the firmware's rules."""
        self._arrivals(now)
        with self.lock:
            self._timeouts(now)
            v = self._velocity()
            frozen = np.array([m in ("idle", "stopped") for m in self.mode])
        s = self.s
        # Drones that are idle or stopped do not move: hold them with a zero command.
        v[frozen] = 0.0
        s = self.drones.step(s, jnp.asarray(v, jnp.float32)[None])
        pos, vel, quat = self._read(s)
        with self.lock:
            self.s = s
            self.pos, self.vel, self.quat = pos, vel, quat
            self.pad_pos = np.asarray(s.pad_pos)[0]
            self.status = np.asarray(s.status)[0]
            self.battery -= self.drain_v_per_s * self.dt
            self.frame_t = self.clock.now()

    # -- what motion capture sees ---------------------------------------------------------
    def mocap_poses(self) -> tuple[float, dict[int, tuple[np.ndarray, np.ndarray]]]:
        """The latest simulated state's time and the poses a mocap system would see in it."""
        with self.lock:
            poses = {}
            for i in range(self.n):
                if self.mocap_frozen[i]:  # dropped out: no frame of this body
                    continue
                pos = self.pos[i].copy() if np.isnan(self.mocap_stuck[i, 0]) else self.mocap_stuck[i].copy()
                if self.mocap_noise[i] > 0:
                    error = self.rng.normal(0.0, self.mocap_noise[i], 3)
                    self.mocap_error[i] = float(np.linalg.norm(error))
                    pos = pos + error
                poses[i] = (pos, self.quat[i].copy())
            return self.frame_t, poses


class SimLink:
    """One simulated drone's link: the calls a `CflibLink` takes, acting on `SimSwarm`."""

    def __init__(self, swarm: SimSwarm, index: int, uri: str):
        self.swarm, self.i, self.uri = swarm, index, uri
        self.log = swarm.log
        self.clock = swarm.clock
        self.last_packet = self.clock.now()

    def _through(self) -> bool:
        """Whether a packet gets through now (the link is up, and packet loss spares it)."""
        sw = self.swarm
        return not sw.link_lost[self.i] and not (sw.packet_loss[self.i] > 0 and sw.rng.random() < sw.packet_loss[self.i])

    def _call(self, name: str, action: Callable | None = None) -> None:
        """Send one command: logged as sent; if it gets through, `action` acts on the drone once
        the radio's delay has passed, and the drone's answer counts as a packet heard."""
        self.log.add(self.i, name)
        if not self._through():
            return
        self.last_packet = self.clock.now()
        if action is not None:
            self.swarm.deliver(action, float(self.swarm.command_delay[self.i]))

    def connect(self, timeout_s: float = 5.0):
        self._call("connect")

    def arm(self):
        self._call("arm", lambda: self.swarm.arm(self.i))

    def takeoff(self, height: float, duration: float):
        self._call("takeoff", lambda: self.swarm.takeoff(self.i, height, duration))

    def send_velocity_world(self, v):
        self._call("velocity", lambda: self.swarm.velocity(self.i, v))

    def send_extpos(self, p):
        self._call("extpos")

    def notify_setpoint_stop(self):
        self._call("notify_setpoint_stop", lambda: self.swarm.notify_stop(self.i))

    def land(self, height: float, duration: float):
        self._call("land", lambda: self.swarm.land(self.i, height, duration))

    def emergency_stop(self):
        self._call("emergency_stop", lambda: self.swarm.emergency_stop(self.i))

    def stop_motors(self):
        self._call("stop_motors", lambda: self.swarm.stop_motors(self.i))

    def watchdog(self):
        self._call("watchdog", lambda: self.swarm.watchdog(self.i))

    # -- telemetry ----------------------------------------------------------------------------
    def battery_v(self) -> float:
        return float(self.swarm.battery[self.i])

    def estimate(self) -> np.ndarray:
        with self.swarm.lock:
            return self.swarm.pos[self.i] + self.swarm.estimate_offset[self.i]

    def estimate_velocity(self) -> np.ndarray:
        """The drone's own velocity estimate: the simulator's velocity (a real Crazyflie's Kalman
        filter fuses its 1 kHz IMU with extpos; the drift fault shifts the position only)."""
        with self.swarm.lock:
            return np.full(3, np.nan) if self.swarm.link_lost[self.i] else self.swarm.vel[self.i].copy()

    def alive_at(self) -> float:
        if self._through():
            self.last_packet = max(self.last_packet, self.clock.now() - 0.02)  # telemetry at 50 Hz
        return self.last_packet


class CflibLink:
    """A Crazyflie over cflib: radio, USB, or a UDP peer. Over `udp://` to `crtp_peer.CrtpPeer`
    every call here is exercised in the tests; over a Crazyradio it has not flown here."""

    def __init__(self, uri: str, index: int, log: CallLog, cache: str | None = None):
        import cflib.crtp
        from cflib.crazyflie import Crazyflie

        if not cflib.crtp.CLASSES:  # each call would add every driver once more
            cflib.crtp.init_drivers()
        self.uri, self.i, self.log = uri, index, log
        self.cf = Crazyflie(rw_cache=cache)
        self._battery = float("nan")
        self._estimate = np.full(3, np.nan)
        self._velocity = np.full(3, np.nan)
        self.last_packet = float("-inf")
        self._connected = threading.Event()
        self.cf.connected.add_callback(lambda uri: self._connected.set())
        self.cf.connection_lost.add_callback(self._lost)

    def _lost(self, uri, msg):
        self.last_packet = float("-inf")
        self._velocity = np.full(3, np.nan)

    def connect(self, timeout_s: float = 5.0):
        self.log.add(self.i, "connect")
        self.cf.open_link(self.uri)
        if not self._connected.wait(timeout_s):
            self.cf.close_link()
            raise SafeSwarmError(f"{self.uri}: no answer within {timeout_s:g} s (motors not armed)")
        from cflib.crazyflie.log import LogConfig

        self.cf.param.set_value("stabilizer.estimator", "2")  # Kalman: fuses extpos
        self.cf.param.set_value("kalman.resetEstimation", "1")
        time.sleep(0.1)
        self.cf.param.set_value("kalman.resetEstimation", "0")
        # A log block holds at most 26 bytes: the estimate (six floats) in one at 50 Hz, twice
        # the policy's rate, the battery in another.
        state = LogConfig(name="safeswarm-state", period_in_ms=20)
        for v in ESTIMATE_VARIABLES:
            state.add_variable(v, "float")
        power = LogConfig(name="safeswarm-power", period_in_ms=100)
        power.add_variable("pm.vbat", "float")
        for conf, cb in ((state, self._state), (power, self._power)):
            self.cf.log.add_config(conf)
            conf.data_received_cb.add_callback(cb)
            conf.start()

    def _state(self, timestamp, data, conf):
        self.last_packet = time.monotonic()
        values = np.array([data[v] for v in ESTIMATE_VARIABLES])
        self._estimate, self._velocity = values[:3], values[3:]

    def _power(self, timestamp, data, conf):
        self.last_packet = time.monotonic()
        self._battery = float(data["pm.vbat"])

    def arm(self):
        self.log.add(self.i, "arm")
        self.cf.supervisor.send_arming_request(True)

    def takeoff(self, height: float, duration: float):
        self.log.add(self.i, "takeoff")
        self.cf.high_level_commander.takeoff(height, duration)

    def send_velocity_world(self, v):
        self.log.add(self.i, "velocity")
        self.cf.commander.send_velocity_world_setpoint(float(v[0]), float(v[1]), float(v[2]), 0.0)

    def send_extpos(self, p):
        self.log.add(self.i, "extpos")
        self.cf.extpos.send_extpos(float(p[0]), float(p[1]), float(p[2]))

    def notify_setpoint_stop(self):
        self.log.add(self.i, "notify_setpoint_stop")
        self.cf.commander.send_notify_setpoint_stop()

    def land(self, height: float, duration: float):
        self.log.add(self.i, "land")
        self.cf.high_level_commander.land(height, duration)

    def emergency_stop(self):
        self.log.add(self.i, "emergency_stop")
        self.cf.supervisor.send_emergency_stop()

    def stop_motors(self):
        self.log.add(self.i, "stop_motors")
        self.cf.high_level_commander.stop()

    def watchdog(self):
        self.cf.supervisor.send_emergency_stop_watchdog()

    def battery_v(self) -> float:
        return self._battery

    def estimate(self) -> np.ndarray:
        return self._estimate

    def estimate_velocity(self) -> np.ndarray:
        return self._velocity

    def alive_at(self) -> float:
        return self.last_packet

    def close(self):
        self.cf.close_link()
