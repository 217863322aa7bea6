"""`safeswarm deploy`: one flight, from the swarm file to the flight log.

Everything that can be refused is refused before a motor is armed: the swarm file, the policy
(made for this observation layout?), the mocap server (answers within its timeout? sees every
drone's body?), each drone's link.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np

from safeswarm.errors import SafeSwarmError
from safeswarm.world.world import CRASHED, FLYING, KINDS, LANDED

STATUS_NAMES = {FLYING: "flying", LANDED: "landed", CRASHED: "crashed"}


def check_station_policy(name: str) -> None:
    """Refuse a policy the station never flies, before anything is built."""
    if name == "random":
        raise SafeSwarmError("--policy random: not flown by the ground station (uniform random velocities are a "
                             "simulator baseline); use pretrained:NAME, a run folder, apf or hover")


def _station_policy(name: str, env):
    from safeswarm.policies import resolve_numpy

    check_station_policy(name)
    act = resolve_numpy(name, env)
    rng = np.random.default_rng(0)
    return lambda obs: act(rng, obs)


def _operator_key(station):
    """Enter `e` (or `stop`) on the terminal: every drone stops."""
    def read():
        for line in sys.stdin:
            if line.strip().lower() in ("e", "stop", "q"):
                station.emergency.set()
                return
    if sys.stdin is not None and sys.stdin.isatty():
        threading.Thread(target=read, name="operator-key", daemon=True).start()


SIM_LINKS = ("direct", "crtp")


def prepare(swarm_path, policy: str, sim: bool, out: Path, calls=None, sim_link: str = "direct", clock: str = "wall",
            drones=None):
    """Everything up to arming: (station, closers, swarm, sim) or one clear error.

    In a rehearsal (`sim`) the station talks to the simulated drones either directly
    (`SimLink`) or, with `sim_link="crtp"`, through the real cflib stack over `udp://` to one
    simulated Crazyflie per drone (`crtp_peer.CrtpPeer`), so the code that would fly the real
    drones is the code that flies the rehearsal. `clock="sim"` runs a direct-link rehearsal on a
    simulated clock (`deploy.clock.SimClock`): as fast as the computer allows, and the same
    flight gives the same log. `drones(scenario)` makes the simulator the rehearsal's drones fly
    in (`deploy.physics`; default the JAX world)."""
    from safeswarm.deploy.clock import CLOCKS
    from safeswarm.deploy.flightlog import FlightLog
    from safeswarm.deploy.links import CallLog, CflibLink, SimLink, SimSwarm
    from safeswarm.deploy.mirror import Mirror
    from safeswarm.deploy.mocap import MotionCaptureThread, SimMocap
    from safeswarm.deploy.station import GroundStation
    from safeswarm.deploy.swarm import load_swarm
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load
    from safeswarm.world.layout import check_feasible

    if clock not in CLOCKS:
        raise SafeSwarmError(f"--clock {clock!r}: unknown; known: {', '.join(CLOCKS)}")
    if clock == "sim" and not (sim and sim_link == "direct"):
        raise SafeSwarmError("--clock sim: only a rehearsal with direct links (--sim, --sim-link direct) runs on a "
                             "simulated clock; real drones and CRTP links live in real time")
    swarm = load_swarm(swarm_path) if not hasattr(swarm_path, "drones") else swarm_path
    sc = swarm.scenario_for(load(swarm.scenario)).validate()
    check_feasible(sc)
    mirror = Mirror(sc, SafetyConfig())
    policy_fn = _station_policy(policy, mirror.env)  # a wrong policy file stops here
    calls = calls or CallLog(CLOCKS[clock]())
    closers = []
    sim_swarm, links = None, None
    if sim_link not in SIM_LINKS:
        raise SafeSwarmError(f"--sim-link {sim_link!r}: unknown; known: {', '.join(SIM_LINKS)}")
    uris = [d.uri for d in swarm.drones]
    if sim:
        sim_swarm = SimSwarm(sc, calls, drones=None if drones is None else drones(sc))
        if sim_link == "crtp":  # cflib links to these peers are made below, as for real drones
            from safeswarm.deploy.crtp_peer import peers_for

            sim_swarm.peers = peers_for(sim_swarm)
            closers.extend(p.close for p in sim_swarm.peers)
            uris = [p.uri for p in sim_swarm.peers]
        else:
            links = [SimLink(sim_swarm, i, d.uri) for i, d in enumerate(swarm.drones)]
        mocap = SimMocap(sim_swarm, [d.body for d in swarm.drones], [d.pad for d in swarm.drones], swarm.extpos_hz)
        sim_swarm.start()
        closers.append(sim_swarm.close)
    else:
        mocap = MotionCaptureThread(swarm.mocap)
    mocap.start()
    closers.append(mocap.close)
    wait = calls.clock.now() + swarm.mocap.timeout_s
    while calls.clock.now() < wait and not all(mocap.poses.get(d.body) for d in swarm.drones):
        calls.clock.sleep(0.02)
    for i, d in enumerate(swarm.drones):
        if mocap.poses.get(d.body) is None:
            raise SafeSwarmError(f"drones[{i}].body: mocap has no rigid body {d.body!r} "
                                 f"(it sees: {', '.join(sorted(mocap.poses.names())) or 'none'}; motors not armed)")
        if d.pad and mocap.poses.get(d.pad) is None:
            raise SafeSwarmError(f"drones[{i}].pad: mocap has no rigid body {d.pad!r} (motors not armed)")
    if links is None:  # real drones, or the rehearsal's CRTP peers
        cache = Path(out) / "cflib-cache"  # cflib keeps each drone's tables of contents here
        cache.mkdir(parents=True, exist_ok=True)
        links = [CflibLink(uri, i, calls, cache=str(cache)) for i, uri in enumerate(uris)]
        for link in links:
            link.connect(timeout_s=swarm.mocap.timeout_s)
            closers.append(link.close)
    meta = {"swarm": str(swarm_path), "policy": policy, "sim": sim, "sim_link": sim_link if sim else None, "scenario": sc.name,
            "policy_hz": swarm.policy_hz, "extpos_hz": swarm.extpos_hz, "pad_radius": sc.pads.radius,
            "pad_height": sc.pads.height, "geofence": [list(swarm.geofence.low), list(swarm.geofence.high)],
            "obstacles": {"cyl": [list(c) for c in sc.obstacles.fixed_cylinders],
                          "box": [list(b) for b in sc.obstacles.fixed_boxes]}}
    meta["clock"] = clock
    station = GroundStation(swarm, mirror, policy_fn, links, mocap, FlightLog(out, meta), clock=calls.clock)
    return station, closers, swarm, sim_swarm, calls


def _firmware_after(sim) -> None:
    """Once the station is done, the simulated drones' firmware goes on: a drone the station
    could not reach (its link lost) is cut by its own setpoint timeout or watchdog. Watch that
    happen, so the rehearsal's end is where each drone would be."""
    from safeswarm.deploy.links import SETPOINT_CUT_S

    end = sim.clock.now() + SETPOINT_CUT_S + 0.5
    while sim.clock.now() < end and any(m not in ("idle", "stopped") for m in sim.mode):
        sim.clock.sleep(0.1)


def deploy(swarm_path, policy: str, sim: bool, duration_s: float, out: Path, operator_key: bool = True,
           sim_link: str = "direct", clock: str = "wall", faults=(), drones=None):
    """Fly (or rehearse) and write the flight log. `faults` (`deploy.faults.Fault`) are injected
    into a direct-link rehearsal; flight.json records when each was applied and became
    detectable, and where every simulated drone ended (`sim_end`)."""
    if faults:
        from safeswarm.deploy.faults import check_faults
        from safeswarm.deploy.swarm import load_swarm

        swarm = swarm_path if hasattr(swarm_path, "drones") else load_swarm(swarm_path)
        check_faults(faults, len(swarm.drones), sim, sim_link)  # before anything is built
    station, closers, swarm, sim_swarm, calls = prepare(swarm_path, policy, sim, out, sim_link=sim_link, clock=clock,
                                                        drones=drones)
    injector = None
    try:
        if faults:
            from safeswarm.deploy.faults import Injector

            injector = Injector(faults, station, sim_swarm, swarm.interlocks)
            injector.start(swarm.extpos_hz)
            closers.append(injector.stop)
        if operator_key:
            _operator_key(station)
        station.take_off()
        station.fly(duration_s)
        if sim_swarm is not None:
            _firmware_after(sim_swarm)
    finally:
        for close in reversed(closers):
            close()
    station.log.meta["duration_s"] = duration_s
    if injector is not None:
        station.log.meta["faults"] = [{"fault": str(f), "kind": f.kind, "drone": f.drone, "value": f.value, "at": f.at,
                                       "applied_s": injector.applied.get(k), "detectable_s": injector.detectable.get(k)}
                                      for k, f in enumerate(faults)]
    if sim_swarm is not None:
        events = np.asarray(sim_swarm.s.events)[0]
        station.log.meta["sim_end"] = [{"firmware": m, "status": STATUS_NAMES.get(int(st), str(int(st))),
                                        "contacts": [k for k, bit in KINDS.items() if int(ev) & bit]}
                                       for m, st, ev in zip(sim_swarm.mode, sim_swarm.status, events)]
    return station.log.finish(station.state, calls, swarm.policy_hz, swarm.extpos_hz), station, sim_swarm
