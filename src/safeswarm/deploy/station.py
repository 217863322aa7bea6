"""The ground station: connect, take off, fly the policy through the safety filter, land.

Two loops, on the flight's clock (`deploy.clock`: the wall clock, or a simulated one for a
rehearsal that runs as fast as it can). The extpos loop (swarm file's `extpos_hz`) forwards each
drone's latest mocap pose to it, and the emergency-stop watchdog at 10 Hz, so a drone's motors
stop if the station dies.
The policy loop (`policy_hz`) reads mocap, asks the interlocks, builds every flying drone's
observation with the simulator's own code (`Mirror`), runs the policy (numpy) and the safety
filter (its numpy twin, with the policy's BarrierNet gains and the slewed reference the world's
filter uses), and streams world-frame velocity setpoints. A drone that has landed by the
world's rule (`world.touchdown`: on its pad's top, centred, slowly enough) gets the landing
sequence: notify-setpoint-stop, then the high-level land, and once that has run its course,
motors off; one that touches its pad too fast or off its edge is stopped, as the world counts
it a crash.
Landing drones stay under the interlocks until then (a lost link stops one). Every iteration is
logged (`FlightLog`).

From take-off to the end of the flight the objects that exist are frozen out of the cyclic
garbage collector (`gc.freeze`): a full collection walks every tracked object with the GIL held,
and with jax loaded that is 0.2 s or more, which stalls both loops past the overrun interlock
(in the test suite's grown process it landed the whole swarm).
"""

from __future__ import annotations

import gc
import threading
from dataclasses import dataclass, field

import numpy as np

from safeswarm.deploy.flightlog import FlightLog
from safeswarm.deploy.mirror import Mirror
from safeswarm.deploy.supervisor import STOP, View, check
from safeswarm.world.drones import slew
from safeswarm.world.touchdown import touchdown
from safeswarm.world.world import FLYING, LANDED

FLY, LANDING, DOWN, STOPPED = "flying", "landing", "down", "stopped"


TRACK_PERIODS = 2.5
"""Policy periods of mocap frames a velocity is fitted over: three frames of a rehearsal's
simulator (which makes one a period), about ten of 100 Hz motion capture."""


def _track(history: list, t: float, p: np.ndarray, span: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the newest mocap frame, from a quadratic fitted through the
    frames of the last TRACK_PERIODS × `span` seconds; `history` holds recent (time, position)
    and is updated in place. It gives the pads' motion, and a drone's velocity while its own
    estimate is not coming in. The difference of the two newest frames is the average over the
    last period, half a period late: through the station, `static`'s precision was 0.35 cm worse
    than the evaluator's with it (docs/deploy.md)."""
    if not history or t > history[-1][0]:
        history.append((t, p.copy()))
    while len(history) > 3 and history[1][0] <= t - TRACK_PERIODS * span:
        history.pop(0)
    if len(history) < 2:
        return np.zeros(3), np.zeros(3)
    tau = np.array([h[0] for h in history]) - history[-1][0]
    pos = np.stack([h[1] for h in history])
    if len(history) == 2:
        return (pos[1] - pos[0]) / (tau[1] - tau[0]), np.zeros(3)
    coef = np.linalg.lstsq(np.stack([np.ones_like(tau), tau, tau * tau], 1), pos, rcond=None)[0]
    return coef[1], 2 * coef[2]


def _hold_collector() -> None:
    """Collect once, then freeze what is left: later collections walk only what the flight
    itself allocates (mostly freed by reference counting), so they stay short."""
    gc.collect()
    gc.freeze()


LAND_S = 2.0  # s the high-level land takes to come down to the pad's top
WATCHDOG_FEED_S = 0.1  # s between watchdog feeds: ten chances a second against the firmware's 1 s
RESEND_S = 0.5  # s after which a land the drone has not begun to follow is sent again
DESCENT_M = 0.02  # m of descent that shows a drone follows its land
RESENDS = 4  # at most this many times (a drone already low may not descend that far)


@dataclass
class DroneState:
    mode: str = FLY
    history: list = field(default_factory=list)  # recent (time, position) from mocap
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ref: np.ndarray = field(default_factory=lambda: np.zeros(3))  # where the world's slew has taken the setpoints sent
    touchdown_t: float = float("nan")
    touchdown_error: float = float("nan")
    land_t: float = float("inf")  # when the high-level land was last sent (again if not followed)
    land_sent_z: float = float("nan")  # the drone's highest point since
    descending: bool = False  # the drone has been seen to follow its land
    resends: int = 0
    motors_off: bool = False  # the land has run its course and the motors were turned off


class GroundStation:
    def __init__(self, swarm, mirror: Mirror, policy, links, mocap, log: FlightLog, clock=None):
        from safeswarm.deploy.clock import WallClock
        from safeswarm.safety.filter import Limits

        scenario = mirror.env.scenario
        self.swarm, self.sc, self.policy, self.safety = swarm, scenario, policy, mirror.env.safety
        self.links, self.mocap, self.log = links, mocap, log
        self.n = len(links)
        self.mirror = mirror
        self.limits = Limits.of(scenario)
        self.state = [DroneState() for _ in range(self.n)]
        self.clock = clock or WallClock()
        self.emergency = threading.Event()
        self._last_watchdog = -float("inf")
        self.pad_top = scenario.pads.height
        self.fixed_pads = [np.array([*d.pad_pose, self.pad_top]) if d.pad_pose else None for d in swarm.drones]
        self.pad_history = [[] for _ in range(self.n)]
        # Compile the observation program and touch the policy now: a first iteration that
        # compiles would overrun the loop's deadline (and the interlock would land everyone).
        z = np.zeros((self.n, 3))
        obs, _, _ = self.mirror.perceive(z, z, np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1)), z, z, z, np.zeros(self.n))
        self.policy(obs)

    # -- what the station knows ---------------------------------------------------------------
    def _pads(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each drone's pad's top centre, velocity and acceleration (mocap-tracked pads may move)."""
        out, vel, acc = np.zeros((self.n, 3)), np.zeros((self.n, 3)), np.zeros((self.n, 3))
        for i, d in enumerate(self.swarm.drones):
            if self.fixed_pads[i] is not None:
                out[i] = self.fixed_pads[i]
                continue
            p = self.mocap.poses.get(d.pad)
            if p is None:
                out[i] = np.nan
                continue
            out[i] = (p[0][0], p[0][1], self.pad_top)
            v, a = _track(self.pad_history[i], p[2], p[0], 1.0 / self.swarm.policy_hz)
            vel[i], acc[i] = v * (1.0, 1.0, 0.0), a * (1.0, 1.0, 0.0)
        return out, vel, acc

    def _drones(self, now: float):
        pos, quat, t = np.zeros((self.n, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1)), np.full(self.n, -np.inf)
        for i, d in enumerate(self.swarm.drones):
            p = self.mocap.poses.get(d.body)
            if p is not None:
                pos[i], quat[i], t[i] = p
                fitted, _ = _track(self.state[i].history, p[2], p[0], 1.0 / self.swarm.policy_hz)
                own = np.asarray(self.links[i].estimate_velocity(), float)
                self.state[i].vel = own if np.all(np.isfinite(own)) else fitted
        return pos, quat, t

    # -- sequences ------------------------------------------------------------------------------
    def _land(self, i: int, cause: str, now: float):
        st = self.state[i]
        if st.mode in (LANDING, DOWN, STOPPED):
            return
        self.links[i].notify_setpoint_stop()  # before the land, or the firmware ignores it
        self.links[i].land(self.pad_top, LAND_S)
        st.mode = DOWN if cause == "touchdown" else LANDING
        st.land_t = now
        self.log.event(now, i, "land", cause)

    def _resend_landings(self, now: float, pos: np.ndarray):
        """A land lost on its way (a lossy radio) leaves the drone on its last setpoint, which
        the firmware levels out and then cuts after 2 s: in the air. So a landing drone that has
        not begun to descend RESEND_S after its land gets the sequence again (at most RESENDS
        times)."""
        for i, st in enumerate(self.state):
            if (st.mode != LANDING or st.motors_off or st.descending or st.resends >= RESENDS
                    or not np.isfinite(pos[i, 2])):
                continue
            # Measured from its highest point since: a drone climbing when told to land takes a
            # moment to turn down (the setpoint slews).
            st.land_sent_z = np.fmax(st.land_sent_z, pos[i, 2])
            if pos[i, 2] < st.land_sent_z - DESCENT_M:
                st.descending = True
            elif now - st.land_t >= RESEND_S:
                st.resends += 1
                self.links[i].notify_setpoint_stop()
                self.links[i].land(self.pad_top, LAND_S)
                st.land_t, st.land_sent_z = now, pos[i, 2]  # its course runs from the land it follows
                self.log.event(now, i, "land", "land resent: not descending")

    def _finish_landings(self, now: float):
        """A land that has run its course: motors off (the firmware would hover at the land's
        height otherwise), and a drone that was landing is down."""
        for i, st in enumerate(self.state):
            if st.mode in (LANDING, DOWN) and not st.motors_off and now - st.land_t >= LAND_S + 0.5:
                self.links[i].stop_motors()
                st.motors_off = True
                st.mode = DOWN

    def _stop_drone(self, i: int, cause: str, now: float):
        if self.state[i].mode == STOPPED or self.state[i].motors_off:
            return
        self.links[i].emergency_stop()
        self.state[i].mode = STOPPED
        self.log.event(now, i, "stop", cause)

    def _extpos_tick(self, now: float):
        for i, d in enumerate(self.swarm.drones):
            p = self.mocap.poses.get(d.body)
            if p is not None and now - p[2] <= self.swarm.interlocks.stale_mocap_s:
                self.links[i].send_extpos(p[0])
        if now - self._last_watchdog >= WATCHDOG_FEED_S:
            # Not for a drone that should be off: if its stop was lost, the watchdog cuts it.
            for link, st in zip(self.links, self.state):
                if not (st.mode == STOPPED or st.motors_off):
                    link.watchdog()
            self._last_watchdog = now

    def take_off(self):
        _hold_collector()
        try:
            for link in self.links:
                link.arm()
            for link in self.links:
                link.takeoff(self.swarm.takeoff_height, self.swarm.takeoff_s)
            self.log.event(self.clock.now(), -1, "takeoff", f"to {self.swarm.takeoff_height} m")
            self.clock.sleep(self.swarm.takeoff_s + 0.5)
        except BaseException:
            gc.unfreeze()  # no flight follows: the heap goes back to the collector
            raise

    # -- the policy loop ----------------------------------------------------------------------
    def fly(self, duration_s: float) -> None:
        from safeswarm.safety.filter import Sensed, filter_step

        sw, il = self.swarm, self.swarm.interlocks
        period = 1.0 / sw.policy_hz
        _hold_collector()
        clock = self.clock
        extpos = clock.every(1.0 / sw.extpos_hz, self._extpos_tick, "extpos")
        start = clock.now()
        deadline = start
        late = 0.0
        self.log.start(start)
        try:
            # The flight time, then as long as a land takes; a land that cannot finish (its
            # drone never answers) ends with the loop.
            while clock.now() - start < duration_s + LAND_S + 1.0:
                now = clock.now()
                pos, quat, mocap_t = self._drones(now)
                pads, pad_vel, pad_acc = self._pads()
                view = View(now=now, mocap_time=mocap_t, mocap_pos=pos,
                            estimate_pos=np.stack([np.asarray(l.estimate(), float) for l in self.links]),
                            battery_v=np.array([l.battery_v() for l in self.links], float),
                            link_time=np.array([l.alive_at() for l in self.links], float),
                            loop_late=late, emergency=self.emergency.is_set())
                # Landing drones are still watched: a stop (link lost, the key) overrides a land.
                for trig in check(view, il, sw.geofence.low, sw.geofence.high):
                    (self._stop_drone if trig.action == STOP else self._land)(trig.drone, trig.cause, now)
                if now - start >= duration_s:
                    for i in range(self.n):
                        self._land(i, "flight time over", now)
                fresh = (now - mocap_t <= il.stale_mocap_s)[:, None]
                self._resend_landings(now, np.where(fresh, pos, np.nan))  # judged on what mocap sees now
                self._finish_landings(now)
                # Touch-down by the world's own rule: on the pad's top, centred, slowly enough.
                vel = np.stack([st.vel for st in self.state])
                down = touchdown(np, self.sc, pos, vel, pads, pad_vel)
                for i, st in enumerate(self.state):
                    if st.mode != FLY or not down.touching[i]:
                        continue
                    if down.gentle[i]:
                        st.touchdown_t, st.touchdown_error = now - start, float(down.error[i])
                        self._land(i, "touchdown", now)
                    else:  # the world's crash onto the pad: nothing left to steer, motors off
                        speed = float(np.linalg.norm(vel[i] - pad_vel[i]))
                        self._stop_drone(i, f"hard touchdown ({speed:.2f} m/s, {down.error[i] * 100:.1f} cm off centre)", now)
                flying = np.array([st.mode == FLY for st in self.state])
                u_nom = np.zeros((self.n, 3))
                u = np.zeros((self.n, 3))
                changed, correction, slack = np.zeros(self.n, bool), np.zeros(self.n), np.zeros(self.n, bool)
                if flying.any():
                    status = np.where(flying, FLYING, LANDED)
                    obs, solids, drones = self.mirror.perceive(pos, vel, quat, pads, pad_vel, pad_acc, status)
                    u_nom, alpha = self.policy(obs)
                    f = filter_step(np, self.safety, self.limits, pos.astype(np.float32), u_nom.astype(np.float32),
                                    Sensed(*(np.asarray(x) for x in solids)), Sensed(*(np.asarray(x) for x in drones)),
                                    step=int((now - start) / period), policy_hz=sw.policy_hz,
                                    u_ref=np.stack([st.ref for st in self.state]).astype(np.float32),
                                    pad=pads.astype(np.float32), pad_vel=pad_vel.astype(np.float32), flying=flying,
                                    alpha=None if alpha is None else np.asarray(alpha, np.float32))
                    u, changed = np.asarray(f.u, float), np.asarray(f.changed)
                    correction, slack = np.asarray(f.correction, float), np.asarray(f.slack_event)
                    for i in np.flatnonzero(flying):
                        self.links[i].send_velocity_world(u[i])
                        # The reference the world's filter would plan from next step.
                        self.state[i].ref = slew(np, self.state[i].ref, u[i], period)
                self.log.tick(now, pos, pads, u_nom, u, changed, [st.mode for st in self.state], correction, slack)
                self.log.snapshot(now, self.state)
                if all(st.mode == STOPPED or st.motors_off for st in self.state):
                    break
                deadline += period
                sleep = deadline - clock.now()
                if sleep > 0:
                    clock.sleep(sleep)
                    late = 0.0
                else:
                    late = -sleep
        finally:
            extpos.stop()
            gc.unfreeze()

