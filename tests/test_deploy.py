"""The ground station without hardware: swarm files, interlocks, the mocap client, and the
station flying the simulator in real time (--sim) with faults injected.

What is simulated, exactly: the drones and their radio links (`deploy.links.SimSwarm` /
`SimLink`: the fast simulator stepped in real time; takeoff and land are velocity ramps, an
emergency stop freezes the drone) and, in the rehearsal, motion capture (`SimMocap`). What is
real: the station's loops, the interlocks, the observation and filter code, the `motioncapture`
library (its mock backend, and a connection attempt to a server that does not exist). Not
exercised: cflib over a radio or a UDP CRTP peer (`CflibLink`).
"""

from __future__ import annotations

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


def _cli(*args):
    code = "import sys; from safeswarm.cli import main; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300)
    return r.returncode, [ln for ln in r.stderr.strip().splitlines() if ln.strip()]


# -- the swarm file ---------------------------------------------------------------------------
@pytest.mark.parametrize("edit, needle", [
    (lambda t: t.replace("max_speed: 0.5", "max_speed: 0.5\nspeed: 1"), "swarm.speed: unknown field"),
    (lambda t: t.replace("body: cf1, ", ""), "drones[0]"),
    (lambda t: t.replace("system: mock", "system: motion"), "mocap.system"),
    (lambda t: t.replace("pad: pad1", "pad: pad1, pad_pose: [1, 1]"), "one of them"),
    (lambda t: t.replace("low: [-3.0, -3.0, 0.0]", "low: [3.0, -3.0, 0.0]"), "geofence"),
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
    code, lines = _cli("deploy", "--swarm", str(_file(tmp_path, ONE)), "--policy", str(other), "--sim",
                       "--out", str(tmp_path / "f"))
    assert code == 2 and len(lines) == 1 and "observations of size 99" in lines[0], lines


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
def _rehearse(tmp_path, text, policy, duration, faults=(), wrap_policy=None):
    """Fly a rehearsal; `faults` are (seconds after the policy loop starts, callable(station, sim))."""
    from safeswarm.deploy.run import prepare

    station, closers, swarm, sim, calls = prepare(_file(tmp_path, text), policy, True, tmp_path / "flight")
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
        station.fly(duration)
        time.sleep(2.5)  # the high-level land runs on the drone after the station's last call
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
    assert stop < land and "velocity" not in names[stop:]
    summary = json.loads((tmp_path / "flight" / "flight.json").read_text())
    assert summary["setpoints"][0]["rate_hz"] == pytest.approx(25.0, rel=0.05)
    assert summary["extpos"][0]["rate_hz"] == pytest.approx(100.0, rel=0.1)
    assert int(sim.status[0]) == 1  # the simulated world agrees: landed on its pad
    # The flight log draws: 3D trajectories and the landing bars, real PNGs.
    import matplotlib.image as mpimg

    from safeswarm.report.flight import flight_figure

    for png in flight_figure(tmp_path / "flight"):
        assert mpimg.imread(png).shape[0] > 100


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
    # The condition holds from the fault on (stale: once the last pose is older than the limit;
    # link: once it has been silent for the limit); the action must follow within 100 ms.
    assert _first(calls, 0, "land", fired[freeze_mocap]) - (fired[freeze_mocap] + il.stale_mocap_s) <= 0.1
    assert _first(calls, 1, "emergency_stop", fired[cut_link]) - (fired[cut_link] + il.link_timeout_s) <= 0.1
    assert _first(calls, 2, "land", fired[drain]) - fired[drain] <= 0.1
    assert _first(calls, 3, "land", fired[drift]) - fired[drift] <= 0.1
    causes = {e["drone"]: e["cause"] for e in station.log.events if e["drone"] >= 0}
    assert "stale mocap" in causes[0] and "link lost" in causes[1] and "battery" in causes[2] and "estimate" in causes[3]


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
