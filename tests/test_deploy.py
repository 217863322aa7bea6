"""The ground station without hardware: swarm files, interlocks, the mocap client, and the
station flying the simulator in real time (--sim) with faults injected.

What is simulated, exactly: the drones (`deploy.links.SimSwarm`: the fast simulator stepped in
real time with the firmware's rules for commands; takeoff and land are velocity ramps, an
emergency stop freezes the drone), their links — either `SimLink` (direct calls) or the real
cflib stack over its `udp://` link to a simulated Crazyflie speaking CRTP (`crtp_peer.CrtpPeer`)
— and, in the rehearsal, motion capture (`SimMocap`). What is real: the station's loops, the
interlocks, the observation and filter code, cflib (connection set-up, parameters, a log block,
arming, extpos, setpoints, the landing sequence, the watchdog), the `motioncapture` library (its
mock backend, and a connection attempt to a server that does not exist). Not exercised: a
Crazyradio and real firmware.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from safeswarm.deploy.supervisor import LAND, STOP, View, check
from safeswarm.deploy.swarm import Interlocks, load_swarm
from safeswarm.errors import SafeSwarmError

ONE = """
scenario: single
mocap: {system: mock, timeout_s: 2}
max_speed: 0.5
geofence: {low: [-3.0, -3.0, 0.0], high: [3.0, 3.0, 2.0]}
drones:
  - {uri: sim://1, model: cf2x_T350, body: cf1, pad: pad1}
"""

FOUR = """
scenario: static
mocap: {system: mock, timeout_s: 2}
max_speed: 0.5
geofence: {low: [-3.5, -3.5, 0.0], high: [3.5, 3.5, 2.0]}
drones:
  - {uri: sim://1, model: cf2x_L250, body: cf1, pad: pad1}
  - {uri: sim://2, model: cf2x_P250, body: cf2, pad: pad2}
  - {uri: sim://3, model: cf2x_T350, body: cf3, pad: pad3}
  - {uri: sim://4, model: cf21B_500, body: cf4, pad: pad4}
"""


def _file(tmp_path, text, name="lab.yaml") -> Path:
    p = tmp_path / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def _cli(*args, cwd=None):
    code = "import sys; from safeswarm.cli import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300, cwd=cwd)
    return r.returncode, [ln for ln in r.stderr.strip().splitlines() if ln.strip()]


# -- the swarm file ---------------------------------------------------------------------------
@pytest.mark.parametrize("edit, needle", [
    (lambda t: t.replace("max_speed: 0.5", "max_speed: 0.5\nspeed: 1"), "swarm.speed: unknown field"),
    (lambda t: t.replace("body: cf1, ", ""), "drones[0]"),
    (lambda t: t.replace("system: mock", "system: motion"), "mocap.system"),
    (lambda t: t.replace("pad: pad1", "pad: pad1, pad_pose: [1, 1]"), "one of them"),
    (lambda t: t.replace("low: [-3.0, -3.0, 0.0]", "low: [3.0, -3.0, 0.0]"), "geofence"),
    # A malformed value never turns an interlock off, nor takes the drones up to die there.
    (lambda t: t.replace("max_speed: 0.5", "max_speed: 0.5\ninterlocks: {low_battery_v: .nan}"),
     "interlocks.low_battery_v: must be a finite number"),
    (lambda t: t.replace("max_speed: 0.5", "max_speed: 0.5\ntakeoff_s: .nan"), "takeoff_s: must be a finite number"),
    (lambda t: t.replace("max_speed: 0.5", "max_speed: 0.5\ntakeoff_s: -1"), "takeoff_s: must be > 0"),
    (lambda t: t.replace("{system: mock, timeout_s: 2}", "{system: mock, timeout_s: .nan}"), "mocap.timeout_s"),
    (lambda t: FOUR.replace("pad: pad2", "pad: pad1"), "drones[1]: its pad is drones[0]'s"),
    (lambda t: t.replace("pad: pad1", "pad_pose: [2.9, 0.0]"), "drones[0].pad_pose: [2.9, 0.0] is not inside the geofence"),
    # An obstacle the station would not see is refused, never silently left out of the filter.
    (lambda t: t + "obstacles:\n  - {kind: box, body: crate, half_size: [0.3, 0.2], height: 1.0}\n",
     "obstacles[0].body: obstacles tracked by motion capture are not flown yet"),
    (lambda t: t + "obstacles:\n  - {kind: cylinder, radius: 0.2, height: 1.0}\n", "obstacles[0].pose"),
])
def test_bad_swarm_files_are_refused_with_the_field(tmp_path, edit, needle):
    with pytest.raises(SafeSwarmError, match=None) as e:
        load_swarm(_file(tmp_path, edit(ONE)))
    assert needle in str(e.value)


def test_bad_input_is_one_line_exit_2_and_nothing_armed(tmp_path):
    code, lines = _cli("deploy", "--swarm", str(_file(tmp_path, ONE.replace("cf1, pad", "cf1, speed: 2, pad"))),
                       "--policy", "apf", "--sim", "--out", str(tmp_path / "f"))
    assert code == 2 and len(lines) == 1 and "speed" in lines[0], lines
    # A policy made for another observation layout.
    import json
    import shutil

    from safeswarm.policies.pretrained import policy_folder

    other = tmp_path / "other"
    shutil.copytree(policy_folder("pretrained:single"), other)
    meta = json.loads((other / "policy.json").read_text())
    meta["obs_size"] = 99
    (other / "policy.json").write_text(json.dumps(meta))
    here = tmp_path / "here"
    here.mkdir()
    code, lines = _cli("deploy", "--swarm", str(_file(tmp_path, ONE)), "--policy", str(other), "--sim",
                       "--out", str(tmp_path / "f"), cwd=here)
    assert code == 2 and len(lines) == 1 and "observations of size 99" in lines[0], lines
    # The simulator was built (the policy is checked against it): MuJoCo's warnings went to
    # logging, not to a MUJOCO_LOG.TXT in the user's folder.
    assert list(here.iterdir()) == []


def test_a_random_policy_and_a_crtp_link_to_real_drones_are_refused(tmp_path):
    swarm = str(_file(tmp_path, ONE))
    code, lines = _cli("deploy", "--swarm", swarm, "--policy", "random", "--sim", "--out", str(tmp_path / "f"))
    assert code == 2 and len(lines) == 1 and "--policy random: not flown" in lines[0], lines
    code, lines = _cli("deploy", "--swarm", swarm, "--sim-link", "crtp", "--out", str(tmp_path / "g"))
    assert code == 2 and len(lines) == 1 and "only for a rehearsal" in lines[0], lines
    assert not (tmp_path / "f").exists() and not (tmp_path / "g").exists()


def test_mocap_that_never_answers_and_missing_bodies_stop_before_arming(tmp_path):
    from safeswarm.deploy.links import CallLog
    from safeswarm.deploy.run import prepare

    calls = CallLog()
    # A Vicon server that is not there (nothing listens on this port): the connect blocks; the
    # station gives up after the file's timeout, before any link is opened.
    silent = ONE.replace("{system: mock, timeout_s: 2}", "{system: vicon, hostname: '127.0.0.1:1', timeout_s: 1}")
    t = time.monotonic()
    with pytest.raises(SafeSwarmError, match="no frame|vicon"):
        prepare(_file(tmp_path, silent), "apf", False, tmp_path / "f", calls=calls)
    assert time.monotonic() - t < 30
    # motioncapture's real mock backend, streaming a body that is not the drone's.
    wrong = ONE.replace("{system: mock, timeout_s: 2}", "{system: mock, timeout_s: 1, rigid_bodies: 'cfX(0,0,0,1,0,0,0)'}")
    with pytest.raises(SafeSwarmError, match="no rigid body 'cf1'.*cfX"):
        prepare(_file(tmp_path, wrong, "w.yaml"), "apf", False, tmp_path / "f", calls=calls)
    assert calls.calls == []  # no connect, no arm: nothing was sent to any drone


# -- the interlocks (pure) --------------------------------------------------------------------
def _view(**kw):
    n = 2
    base = dict(now=10.0, mocap_time=np.full(n, 9.99), mocap_pos=np.array([[0, 0, 1.0], [1, 1, 1.0]]),
                estimate_pos=np.array([[0, 0, 1.0], [1, 1, 1.0]]), battery_v=np.full(n, 3.9),
                link_time=np.full(n, 9.99), loop_late=0.0, emergency=False)
    base.update(kw)
    return View(**base)


@pytest.mark.parametrize("kw, drone, action, word", [
    (dict(mocap_time=np.array([9.99, 9.7])), 1, LAND, "stale mocap"),
    (dict(mocap_pos=np.array([[0, 0, 1.0], [1, 1, 2.5]]), estimate_pos=np.array([[0, 0, 1.0], [1, 1, 2.5]])),
     1, LAND, "geofence"),
    (dict(battery_v=np.array([3.0, 3.9])), 0, LAND, "battery"),
    (dict(estimate_pos=np.array([[0.3, 0, 1.0], [1, 1, 1.0]])), 0, LAND, "estimate"),
    (dict(link_time=np.array([9.99, 9.0])), 1, STOP, "link lost"),
])
def test_each_interlock_names_its_drone_and_action(kw, drone, action, word):
    trig = check(_view(**kw), Interlocks(), (-2, -2, 0), (2, 2, 2))
    assert [(t.drone, t.action) for t in trig] == [(drone, action)] and word in trig[0].cause


def test_overrun_lands_all_and_the_key_stops_all():
    assert {(t.drone, t.action) for t in check(_view(loop_late=0.3), Interlocks(), (-2, -2, 0), (2, 2, 2))} == \
        {(0, LAND), (1, LAND)}
    assert {(t.drone, t.action) for t in check(_view(emergency=True), Interlocks(), (-2, -2, 0), (2, 2, 2))} == \
        {(0, STOP), (1, STOP)}
    assert check(_view(), Interlocks(), (-2, -2, 0), (2, 2, 2)) == []


# -- the station flying the simulator in real time --------------------------------------------
def _rehearse(tmp_path, text, policy, duration, faults=(), wrap_policy=None, sim_link="direct", after=None):
    """Fly a rehearsal; `faults` are (seconds after the policy loop starts, callable(station, sim));
    `after(station, sim)` runs once the flight is over, before the links close."""
    from safeswarm.deploy.run import prepare

    station, closers, swarm, sim, calls = prepare(_file(tmp_path, text), policy, True, tmp_path / "flight",
                                                  sim_link=sim_link)
    if wrap_policy:
        station.policy = wrap_policy(station.policy)
    fired = {}

    def inject():
        while station.log.t0 == 0.0:
            time.sleep(0.005)
        for at, fault in faults:
            time.sleep(max(0.0, station.log.t0 + at - time.monotonic()))
            fault(station, sim)
            fired[fault] = time.monotonic()

    th = threading.Thread(target=inject, daemon=True)
    th.start()
    try:
        station.take_off()
        station.fly(duration)  # until every drone is down with its motors off, or stopped
        if after:
            after(station, sim)
    finally:
        for close in reversed(closers):
            close()
    station.log.finish(station.state, calls, swarm.policy_hz, swarm.extpos_hz)
    return station, sim, calls, fired


def test_rehearsal_lands_with_the_sequence_in_order_at_the_configured_rates(tmp_path):
    import json

    station, sim, calls, _ = _rehearse(tmp_path, ONE, "pretrained:single", 20.0)
    assert station.state[0].mode == "down"
    assert station.state[0].touchdown_error < 0.1
    names = [n for _, n in calls.of(0)]
    # connect is not in a rehearsal's log (the sim link is up from the start); then arm, takeoff,
    # velocity setpoints, and the landing sequence: notify-setpoint-stop strictly before land,
    # and no setpoint after it.
    assert names.index("arm") < names.index("takeoff") < names.index("velocity")
    stop, land = names.index("notify_setpoint_stop"), names.index("land")
    assert stop < land < names.index("stop_motors") and "velocity" not in names[stop:]
    summary = json.loads((tmp_path / "flight" / "flight.json").read_text())
    assert summary["setpoints"][0]["rate_hz"] == pytest.approx(25.0, rel=0.05)
    assert summary["extpos"][0]["rate_hz"] == pytest.approx(100.0, rel=0.1)
    assert int(sim.status[0]) == 1  # the simulated world agrees: landed on its pad
    # ...by the same rule, at the same place: the station judged mocap poses a tick apart from
    # the world's own step, so the two touchdown errors agree to within a centimetre.
    world_error = float(np.asarray(sim.s.touchdown_error)[0, 0])
    assert abs(station.state[0].touchdown_error - world_error) < 0.01, (station.state[0].touchdown_error, world_error)
    # The flight log draws: 3D trajectories and the landing bars, real PNGs.
    import matplotlib.image as mpimg

    from safeswarm.report.flight import flight_figure

    for png in flight_figure(tmp_path / "flight"):
        assert mpimg.imread(png).shape[0] > 100


def _rate(times):
    from safeswarm.deploy.flightlog import interval_stats

    return interval_stats(times, 1.0)["rate_hz"]


def test_the_station_reads_each_drones_own_velocity_and_fits_mocap_without_it(tmp_path):
    """The policy's velocity of a drone is the drone's own estimate while it comes in (a real
    Crazyflie's `stateEstimate.vx/vy/vz`); without it, the fit through the mocap frames."""
    seen = {}

    def probe(station, sim):
        sim.close()  # the simulator steps no more: what the drone reports is set here
        reported = np.array([0.3, -0.2, 0.1])  # what the drone says, though it sits on its pad
        sim.vel = np.array(sim.vel)
        sim.vel[0] = reported
        station._drones(station.clock.now())
        seen["own"], seen["reported"] = station.state[0].vel.copy(), reported
        sim.link_lost[0] = True  # no more telemetry: the mocap fit of a drone at rest
        station._drones(station.clock.now())
        seen["fitted"] = station.state[0].vel.copy()

    _rehearse(tmp_path, ONE, "pretrained:single", 20.0, after=probe)
    assert np.allclose(seen["own"], seen["reported"], atol=1e-6)
    assert np.abs(seen["fitted"]).max() < 0.02


def test_simulated_firmware_rules():
    from safeswarm.deploy.links import SETPOINT_CUT_S, SETPOINT_LEVEL_S, WATCHDOG_S, SimSwarm
    from safeswarm.scenario import load

    sw = SimSwarm(load("single"))  # not started: the rules alone, on a held clock
    sw.takeoff(0, 1.0, 2.0)
    assert sw.mode[0] == "idle"  # not armed: no takeoff
    sw.arm(0)
    sw.velocity(0, (0.1, 0, 0))
    assert sw.mode[0] == "idle"  # no setpoint is taken before the takeoff
    sw.takeoff(0, 1.0, 2.0)
    sw.velocity(0, (0.1, 0, 0))
    assert sw.mode[0] == "velocity"
    sw.land(0, 0.1, 2.0)
    assert sw.mode[0] == "velocity"  # a land while setpoints are valid is ignored
    sw.notify_stop(0)
    sw.land(0, 0.1, 2.0)
    assert sw.mode[0] == "land"
    # Setpoints stop: hold still after the level-out time, motors cut after the cut time.
    sw.mode[0] = "velocity"
    sw.setpoint_t[0] = time.monotonic() - SETPOINT_LEVEL_S - 0.05
    assert np.all(sw._velocity()[0] == 0.0) and sw.mode[0] == "velocity"
    sw._timeouts(sw.setpoint_t[0] + SETPOINT_CUT_S + 0.01)
    assert sw.mode[0] == "stopped"
    # A fed watchdog that starves cuts the motors; one never fed does not.
    sw.mode[0], sw.setpoint_t[0] = "velocity", time.monotonic()
    sw._timeouts(time.monotonic() + WATCHDOG_S + 0.1)
    assert sw.mode[0] == "velocity"
    sw.watchdog(0)
    sw._timeouts(time.monotonic() + WATCHDOG_S + 0.1)
    assert sw.mode[0] == "stopped"


def test_cflib_over_udp_to_a_simulated_crazyflie_lands_in_order_at_rate(tmp_path):
    """The real cflib stack end to end: connect, parameters, a log block, arming, extpos,
    setpoints, the landing sequence, all as CRTP packets over `udp://`, checked where the drone
    receives them."""
    seen = {}

    def telemetry(station, sim):
        link = station.links[0]
        seen["battery"], seen["estimate"], seen["pos"] = link.battery_v(), link.estimate(), sim.pos[0].copy()
        seen["velocity"], seen["vel"] = link.estimate_velocity().copy(), sim.vel[0].copy()
        # Cut the link: nothing more gets through either way.
        before, heard = len(sim.peers[0].received), link.alive_at()
        sim.link_lost[0] = True
        link.send_velocity_world((0.1, 0.0, 0.0))
        time.sleep(0.3)
        seen["after_cut"] = len(sim.peers[0].received) - before
        seen["heard_after_cut"] = link.alive_at() > heard + 0.01

    station, sim, calls, _ = _rehearse(tmp_path, ONE, "pretrained:single", 20.0, sim_link="crtp", after=telemetry)
    peer = sim.peers[0]
    names = peer.names()
    assert station.state[0].mode == "down" and int(sim.status[0]) == 1  # landed on its pad
    # Kalman estimator on and reset, before arming; then arm, takeoff, setpoints; notify-stop
    # strictly before land, and no setpoint after it.
    assert names.index("param stabilizer.estimator=2") < names.index("arm")
    assert names.index("param kalman.resetEstimation=1") < names.index("arm")
    assert names.index("arm") < names.index("takeoff") < names.index("velocity")
    stop, land = names.index("notify_setpoint_stop"), names.index("land")
    assert stop < land < names.index("stop_motors") and "velocity" not in names[stop:]
    assert sim.mode[0] == "idle"  # motors off after the land, not latched like an emergency stop
    arrived = lambda name: [t for t, n in peer.received if n == name]  # noqa: E731
    assert _rate(arrived("extpos")) == pytest.approx(100.0, rel=0.1)
    velocity = arrived("velocity")
    assert _rate(velocity) == pytest.approx(25.0, rel=0.05)
    assert np.diff(arrived("watchdog")).max() < 1.0  # fed well inside its timeout
    # The log blocks brought the drone's battery and estimate back through cflib, its velocity
    # too (streamed at 50 Hz: at most a period behind the simulator's, slewing at 2 m/s^2).
    assert seen["battery"] == pytest.approx(4.1, abs=0.01)
    assert np.abs(seen["estimate"] - seen["pos"]).max() < 0.05
    assert np.abs(seen["velocity"] - seen["vel"]).max() < 0.1
    assert seen["after_cut"] == 0 and not seen["heard_after_cut"]


def test_link_loss_over_cflib_stops_the_drone_within_its_deadline(tmp_path):
    def cut(st, sim):
        sim.link_lost[0] = True

    station, sim, calls, fired = _rehearse(tmp_path, ONE, "apf", 3.0, [(1.0, cut)], sim_link="crtp")
    # The station hears the silence through cflib's telemetry going quiet, and stops the drone;
    # the drone's own watchdog, starved, cuts its motors too.
    deadline = fired[cut] + Interlocks().link_timeout_s
    assert _first(calls, 0, "emergency_stop", fired[cut]) - deadline <= 0.1
    assert station.state[0].mode == "stopped" and sim.mode[0] == "stopped"
    assert all(t < fired[cut] + 0.01 for t, _ in sim.peers[0].received)


def _first(calls, drone, name, after):
    times = [t for t, n in calls.of(drone, name) if t >= after]
    return times[0] if times else float("inf")


def test_every_interlock_acts_within_100_ms_in_rehearsal(tmp_path):
    il = Interlocks()

    def freeze_mocap(st, sim):
        sim.mocap_frozen[0] = True

    def cut_link(st, sim):
        sim.link_lost[1] = True

    def drain(st, sim):
        sim.battery[2] = 3.0

    def drift(st, sim):
        sim.estimate_offset[3] = (0.3, 0.0, 0.0)

    faults = [(1.0, freeze_mocap), (1.2, cut_link), (1.4, drain), (1.6, drift)]
    station, sim, calls, fired = _rehearse(tmp_path, FOUR, "apf", 4.0, faults)
    events = [(round(e["t"], 3), e["drone"], e["action"], e["cause"]) for e in station.log.events]
    # The condition holds from the fault on (stale: once the last pose is older than the limit;
    # link: once it has been silent for the limit); the action must follow within 100 ms.
    assert _first(calls, 0, "land", fired[freeze_mocap]) - (fired[freeze_mocap] + il.stale_mocap_s) <= 0.1, events
    assert _first(calls, 1, "emergency_stop", fired[cut_link]) - (fired[cut_link] + il.link_timeout_s) <= 0.1, events
    assert _first(calls, 2, "land", fired[drain]) - fired[drain] <= 0.1, events
    assert _first(calls, 3, "land", fired[drift]) - fired[drift] <= 0.1, events
    causes = {}  # each drone's first event: the interlock's (a land not followed is resent later)
    for e in station.log.events:
        if e["drone"] >= 0:
            causes.setdefault(e["drone"], e["cause"])
    assert "stale mocap" in causes[0] and "link lost" in causes[1] and "battery" in causes[2] and "estimate" in causes[3]


def test_a_full_collection_in_flight_does_not_stall_the_loops(tmp_path):
    import gc

    # A grown process (the suite's, or a station that loaded jax, a policy and the simulator):
    # a full cyclic collection walks every tracked object with the GIL held. Before the station
    # froze its heap at take-off, one such walk here stalled the policy loop past the overrun
    # interlock and landed the swarm.
    ballast = [[] for _ in range(1_000_000)]

    def collect(st, sim):
        gc.collect()

    station, sim, calls, fired = _rehearse(tmp_path, FOUR, "apf", 3.0, [(1.0, collect), (1.5, collect)])
    causes = [e["cause"] for e in station.log.events if e["drone"] >= 0]
    assert causes and all(c in ("touchdown", "flight time over") for c in causes), causes
    assert gc.get_freeze_count() == 0  # the heap is handed back to the collector after the flight
    assert len(ballast) == 1_000_000


def test_a_take_off_that_fails_hands_the_heap_back_to_the_collector(tmp_path):
    import gc

    from safeswarm.deploy.run import prepare

    station, closers, *_ = prepare(_file(tmp_path, ONE), "apf", True, tmp_path / "flight")

    def refuse():
        raise RuntimeError("arming refused")

    station.links[0].arm = refuse
    try:
        with pytest.raises(RuntimeError, match="arming refused"):
            station.take_off()
    finally:
        for close in reversed(closers):
            close()
    assert gc.get_freeze_count() == 0


def test_operator_key_and_overrun_in_rehearsal(tmp_path):
    def key(st, sim):
        st.emergency.set()

    station, sim, calls, fired = _rehearse(tmp_path, ONE, "apf", 3.0, [(1.0, key)])
    assert _first(calls, 0, "emergency_stop", fired[key]) - fired[key] <= 0.1
    assert station.state[0].mode == "stopped"

    def slow_once(policy):
        state = {"n": 0}

        def wrapped(obs):
            state["n"] += 1
            if state["n"] == 20:
                time.sleep(0.25)  # one iteration 210 ms past its 40 ms budget
            return policy(obs)
        return wrapped

    station, sim, calls, _ = _rehearse(tmp_path / "b", ONE, "apf", 3.0, wrap_policy=slow_once)
    lands = [e for e in station.log.events if e["action"] == "land"]
    assert lands and "overrun" in lands[0]["cause"]
    late_end = station.log.t0 + 20 / 25 + 0.25  # about when the slow iteration ended
    assert _first(calls, 0, "land", station.log.t0) - late_end <= 0.1 + 0.04 * 2


def test_the_station_gives_the_filter_the_policys_gains_and_the_worlds_reference(tmp_path, monkeypatch):
    """A BarrierNet policy's class-K gains reach the station's filter, and the filter plans from
    the reference velocity the simulator's slew has reached (`world.drones.slew`), as the
    evaluator's does."""
    import safeswarm.safety.filter as filt
    from safeswarm.world.drones import slew

    seen = []
    real = filt.filter_step

    def spy(*args, **kw):
        seen.append((kw["alpha"], kw["u_ref"]))
        return real(*args, **kw)

    monkeypatch.setattr(filt, "filter_step", spy)
    gains = np.array([0.7, 1.3, 2.1])
    wrap = lambda policy: (lambda obs: (policy(obs)[0], np.tile(gains, (len(obs), 1))))  # noqa: E731
    station, sim, calls, _ = _rehearse(tmp_path, ONE, "pretrained:single", 20.0, wrap_policy=wrap)
    assert station.state[0].mode == "down" and len(seen) > 10
    assert all(np.allclose(a, gains) for a, _ in seen)
    sent = [row[4][0] for row in station.log.rows]  # the command each tick sent (flying ticks first)
    ref = np.zeros(3)
    for (_, u_ref), u in zip(seen, sent):  # each tick's reference: the slew toward the command before
        np.testing.assert_allclose(u_ref[0], ref, atol=1e-5)
        ref = slew(np, ref, u, 1.0 / 25)


def test_the_landing_rule_is_the_scenarios():
    """`world.touchdown`, the rule the world and the station share: on the pad's top within the
    tolerance, over the pad, slowly; a touch too fast or over the edge is a hard one."""
    from safeswarm.scenario import load
    from safeswarm.world.touchdown import touchdown

    sc = load("static")
    hd, top = sc.drones.height / 2, np.array([1.0, 2.0, sc.pads.height])
    still = np.zeros(3)

    def judge(dx, dz, vz):
        pos = top + np.array([dx, 0.0, hd + dz])
        return touchdown(np, sc, pos, np.array([0.0, 0.0, vz]), top, still)

    down = judge(0.02, 0.0, -0.2)
    assert down.landed and not down.hard and down.error == pytest.approx(0.02)
    assert judge(0.0, 0.5 * sc.landing.tolerance, -0.1).landed
    assert not judge(0.0, 2 * sc.landing.tolerance, -0.1).touching  # a centimetre up: not yet
    assert judge(0.0, 0.0, -(sc.landing.touchdown_speed + 0.1)).hard  # too fast
    assert judge(sc.pads.radius + 0.5 * sc.drones.radius, 0.0, -0.1).hard  # over the edge


def test_a_rehearsal_on_the_simulated_clock_lands_and_gives_the_same_log_twice(tmp_path):
    """`deploy --sim --clock sim`: the station, the simulated drones and motion capture all run
    on one simulated clock, in time order, in one thread — so the same flight gives the same
    log, to the bit, and the rates are the configured ones exactly (in simulated seconds)."""
    from safeswarm.deploy.flightlog import load_flight
    from safeswarm.deploy.run import deploy

    flights = []
    for k in range(2):
        folder, station, sim = deploy(_file(tmp_path, ONE, f"lab{k}.yaml"), "pretrained:single", True, 20.0,
                                      tmp_path / f"flight{k}", operator_key=False, clock="sim")
        flights.append(load_flight(folder))
        assert station.state[0].mode == "down" and int(sim.status[0]) == 1
    (a0, s0), (a1, s1) = flights
    assert s0["clock"] == "sim" and sorted(a0) == sorted(a1)
    for name in a0:
        np.testing.assert_array_equal(a0[name], a1[name])
    assert s0["events"] == s1["events"] and s0["drones"] == s1["drones"]
    assert s0["setpoints"][0]["rate_hz"] == pytest.approx(25.0, rel=1e-9)
    assert s0["extpos"][0]["rate_hz"] == pytest.approx(100.0, rel=1e-9)


def test_the_simulated_clock_is_refused_where_time_is_real(tmp_path):
    from safeswarm.deploy.run import prepare

    for sim, link in ((False, "direct"), (True, "crtp")):
        with pytest.raises(SafeSwarmError, match="--clock sim: only a rehearsal with direct links"):
            prepare(_file(tmp_path, ONE), "pretrained:single", sim, tmp_path / "flight", sim_link=link, clock="sim")
    assert not (tmp_path / "flight").exists()


# -- injected faults and the campaign ------------------------------------------------------------
@pytest.mark.parametrize("text, needle", [
    ("mocap-freeze", "expected KIND[:DRONE][=VALUE]@T"), ("gremlin@2", "unknown kind 'gremlin'"),
    ("link-loss@nan", "the time must be finite"), ("link-loss@-1", "must be >= 0"),
    ("link-loss=2@1", "link-loss takes no value"), ("packet-loss=1.5@1", "must be > 0 and <= 1"),
    ("latency=60@1", "must be > 0 and <= 5"),
    ("battery-sag=-1@1", "must be > 0"), ("estop:1@2", "stops every drone"), ("latency=x@1", "must be a number"),
])
def test_a_bad_fault_is_refused_by_its_text(text, needle):
    from safeswarm.deploy.faults import parse_fault

    with pytest.raises(SafeSwarmError, match=re.escape(needle)):
        parse_fault(text)


def test_fault_text_round_trips():
    from safeswarm.deploy.faults import Fault, parse_fault

    assert parse_fault("mocap-freeze:0@3") == Fault("mocap-freeze", 3.0, 0, None)
    assert parse_fault("packet-loss@2.5") == Fault("packet-loss", 2.5, None, 0.3)  # the kind's default
    assert str(parse_fault("latency:1=0.3@4")) == "latency:1=0.3@4"


def test_a_bad_fault_on_the_command_line_is_one_line_and_nothing_written(tmp_path, capsys, monkeypatch):
    from safeswarm.cli import main

    monkeypatch.chdir(tmp_path)
    lab = _file(tmp_path, FOUR)
    for argv in (["--sim", "--fault", "gremlin@1"], ["--fault", "estop@1"], ["--sim", "--campaign", "--fault", "estop@1"],
                 ["--sim", "--clock", "sim", "--fault", "link-loss:7@1"]):
        assert main(["deploy", "--swarm", str(lab), "--out", "flight", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ("--fault" in err or "--campaign" in err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab.yaml"]


def test_injected_faults_are_seen_and_answered_within_100_ms_and_every_drone_ends_down_or_stopped(tmp_path):
    """Faults through `--fault` on the simulated clock: mocap frozen on drone 0 (its estimate
    walks off the stuck pose), the link of drone 1 lost, a battery sag on drone 2."""
    from safeswarm.deploy.campaign import judge
    from safeswarm.deploy.faults import parse_fault
    from safeswarm.deploy.flightlog import load_flight
    from safeswarm.deploy.run import deploy

    faults = [parse_fault(t) for t in ("mocap-freeze:0@1", "link-loss:1@1.5", "battery-sag:2@2")]
    folder, station, sim = deploy(_file(tmp_path, FOUR), "pretrained:static", True, 8.0, tmp_path / "flight",
                                  operator_key=False, clock="sim", faults=faults)
    _, summary = load_flight(folder)
    by_fault = {r["fault"]: r for r in summary["faults"]}
    events = [(round(e["t"], 2), e["drone"], e["action"], e["cause"]) for e in summary["events"]]
    rows = [judge(f, {**summary, "faults": [by_fault[str(f)]]}) for f in faults]
    for f, row in zip(faults, rows):
        assert row["applied_s"] >= f.at and row["reaction_s"] is not None, (str(f), events)
        assert 0.0 <= row["reaction_s"] <= 0.1, (str(f), row, events)
    assert "estimate" in rows[0]["interlock"] and "link lost" in rows[1]["interlock"] and "battery" in rows[2]["interlock"]
    assert [st.mode for st in station.state] == ["down", "stopped", "down", "down"], events
    assert all(e["firmware"] in ("idle", "stopped") for e in summary["sim_end"])  # nothing left flying


def test_through_a_lossy_radio_the_drone_still_lands_on_its_pad(tmp_path):
    """A third of the packets lost each way from the start of the flight: no interlock watches loss as
    such (the link is not silent long enough), so the drone flies on what gets through; a lost
    land is sent again once the drone is seen not descending."""
    from safeswarm.deploy.faults import parse_fault
    from safeswarm.deploy.flightlog import load_flight
    from safeswarm.deploy.run import deploy

    folder, station, sim = deploy(_file(tmp_path, ONE), "pretrained:single", True, 12.0, tmp_path / "flight",
                                  operator_key=False, clock="sim", faults=[parse_fault("packet-loss=0.3@0")])
    _, summary = load_flight(folder)
    assert summary["faults"][0]["detectable_s"] is None
    # Motors off either way: by its stop, or (that stop lost) by the watchdog no longer fed.
    assert station.state[0].mode == "down" and summary["sim_end"][0]["status"] == "landed", summary["events"]
    assert summary["sim_end"][0]["firmware"] in ("idle", "stopped")


def test_radio_latency_delivers_commands_late_and_in_order():
    from safeswarm.deploy.clock import SimClock
    from safeswarm.deploy.links import CallLog, SimLink, SimSwarm
    from safeswarm.scenario import load

    sim = SimSwarm(load("single"), CallLog(SimClock()))
    link = SimLink(sim, 0, "sim://1")
    sim.command_delay[0] = 0.2
    link.arm()
    link.takeoff(1.0, 2.0)
    assert not sim.armed[0]  # still on its way
    sim.start()
    sim.clock.sleep(0.1)
    assert not sim.armed[0]
    sim.clock.sleep(0.15)
    assert sim.armed[0] and sim.mode[0] == "takeoff"  # both arrived, arm first
    sim.close()


def test_a_campaign_flies_each_fault_and_tabulates_what_acted(tmp_path):
    from safeswarm.deploy.campaign import plan, run_campaign, table
    from safeswarm.deploy.faults import KINDS

    full = plan()
    assert {f.kind for f in full} == set(KINDS) and len({str(f) for f in full}) == len(full)
    rows = run_campaign(_file(tmp_path, ONE), "pretrained:single", tmp_path / "c", 6.0,
                        faults=plan(times=(1.0,), kinds=("link-loss", "estop")))
    link, key = rows
    assert "link lost" in link["interlock"] and link["action"] == "stop" and link["within_goal"], link
    assert key["interlock"] == "emergency key" and 0 <= key["reaction_s"] <= 0.1, key
    assert all(r["log_readable"] and r["airborne_at_end"] == [] and r["ends"] == {"stopped": 1} for r in rows), rows
    text = table(rows)
    assert text.count("\n") == 3 and "`link-loss:0@1`" in text and "`estop@1`" in text


# -- rehearsal over the evaluator's episodes ----------------------------------------------------
@pytest.mark.slow
def test_the_station_flies_the_evaluators_episodes_and_lands_them_as_it_does():
    # Episodes 0-2 of seed 4 of `static`: the station's simulated world is the evaluator's
    # (same obstacles, starts and pads), and flown by the station through mocap, tracked
    # velocities and the firmware's modes, every drone lands where the evaluator's do, within
    # a few centimetres, most within a second; twice, the same.
    from safeswarm.deploy.episodes import Rehearsal
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import episode_keys, run_episodes
    from safeswarm.policies import resolve
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    sc = load("static")
    rehearsal = Rehearsal(sc, "pretrained:static", SafetyConfig())
    keys = episode_keys(4, 0, 3)
    env = LandingEnv(sc, 3, SafetyConfig())
    s, _ = env.reset_from(keys)
    evaluator = run_episodes(env, resolve("pretrained:static", env), 3, seed=4, progress=False)
    gaps, work = [], np.zeros((2, 2))  # (station, evaluator) x (correction summed, commands changed)
    for k in range(3):
        m = rehearsal.fly(keys[k:k + 1])
        work += [[m["filter_correction"].sum(), m["filter_changed"].sum()],
                 [evaluator["filter_correction"][k].sum(), evaluator["filter_changed"][k].sum()]]
        np.testing.assert_array_equal(np.asarray(rehearsal.mirror.s.layout.cyl)[0], np.asarray(s.layout.cyl)[k])
        assert m["success"].all() and evaluator["success"][k].all(), (m["success"], evaluator["success"][k])
        assert np.all(np.abs(m["error"][0] - evaluator["error"][k]) < 0.03), (m["error"], evaluator["error"][k])
        gaps.extend(np.abs(m["time"][0] - evaluator["time"][k]))
        assert not m["collisions"].any()
        assert 0 < m["filter_changed"].sum() <= m["flown"].sum()
        if k == 0:
            again = rehearsal.fly(keys[:1])
            for name in ("error", "time", "flown"):
                np.testing.assert_array_equal(again[name], m[name], err_msg=name)
    # A drone that meets another by an obstacle may wait there for seconds in one engine and
    # not the other (10.2 against 19.7 s seen): most land within a second of each other.
    assert np.mean(np.asarray(gaps) < 1.0) >= 0.75, gaps
    # The filter's work is counted alike: the mean change against the command the policy asked,
    # within the step's reach (it was ten times the evaluator's, counted against the unslewed one).
    per_change = work[:, 0] / work[:, 1]
    assert 0.7 < per_change[0] / per_change[1] < 1.3, per_change


@pytest.mark.parametrize("argv, needle", [
    (["--episodes", "2"], "--episodes: only in a rehearsal (--sim)"),
    (["--sim", "--episodes", "2", "--swarm", "lab.yaml"], "--episodes: not with --swarm"),
    (["--sim", "--episodes", "2", "--clock", "wall"], "--episodes: not with --clock wall"),
    (["--sim", "--episodes", "2", "--scenario", "crowd"], "has pedestrians"),
    (["--sim", "--episodes", "2", "--scenario", "robust"], "declares sensing noise or latency"),
    (["--sim", "--episodes", "2", "--policy", "random"], "--policy random"),
    (["--sim", "--episodes", "0"], "--episodes"),
    (["--sim", "--scenario", "static", "--swarm", "lab.yaml"], "--scenario: only with --sim --episodes N"),
    (["--sim"], "--swarm: required"),
    (["--backend", "pybullet", "--swarm", "lab.yaml"], "--backend pybullet: only for a rehearsal (--sim)"),
])
def test_a_wrong_episodes_rehearsal_is_one_line_and_nothing_flown(tmp_path, capsys, monkeypatch, argv, needle):
    from safeswarm.cli import main

    monkeypatch.chdir(tmp_path)
    _file(tmp_path, FOUR)
    try:
        code = main(["deploy", *argv])
    except SystemExit as e:  # argparse's own refusals
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab.yaml"]


@pytest.mark.slow
def test_the_rehearsals_drones_can_fly_in_pybullet_behind_the_same_interface():
    # `deploy.physics`: the station, its simulated firmware and mocap unchanged, the drones
    # PyBullet rigid bodies. The evaluator's episode 1 of seed 4 lands through it, the world's
    # rules keeping the book; its layout is the evaluator's.
    from safeswarm.deploy.episodes import Rehearsal
    from safeswarm.evaluation.runner import episode_keys
    from safeswarm.pybullet.drones import PybulletDrones
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    sc = load("static")
    drones = PybulletDrones(sc)
    key = episode_keys(4, 1, 1)
    rehearsal = Rehearsal(sc, "pretrained:static", SafetyConfig(), drones)
    m = rehearsal.fly(key)
    assert m["success"].all() and not m["collisions"].any(), m
    assert np.nanmax(m["error"]) < 0.05 and np.all(m["time"] < sc.time_limit)
    s = drones.env.reset_from(key)[0]
    np.testing.assert_array_equal(np.asarray(rehearsal.mirror.s.layout.box), np.asarray(s.layout.box))


def test_a_station_killed_mid_flight_leaves_a_flight_log_that_loads(tmp_path):
    # SIGKILL once the first interim write is there: the log up to it reads back, marked
    # incomplete; a whole flight's is marked complete.
    import json
    import os
    import signal

    from safeswarm.deploy.flightlog import load_flight

    out = tmp_path / "flight"
    code = "import sys; from safeswarm.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.Popen([sys.executable, "-c", code, "deploy", "--swarm", str(_file(tmp_path, FOUR)), "--sim",
                          "--duration", "60", "--out", str(out)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not (out / "flight.json").exists() and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.05)
        time.sleep(1.5)  # the first write is at the first tick: wait for the next (1 s of flight)
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    arrays, summary = load_flight(out)
    assert summary["complete"] is False and len(arrays["t"]) >= 20, (summary.get("complete"), len(arrays["t"]))
    assert arrays["pos"].shape[1:] == (4, 3) and np.all(np.diff(arrays["t"]) > 0)
    assert json.loads((out / "flight.json").read_text())["policy"] == "pretrained:static"
