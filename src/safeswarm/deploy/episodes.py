"""Rehearsal over the evaluator's episodes: the ground station flying the layouts `safeswarm
eval` samples.

Episode k of seed K is the evaluator's own (`evaluation.runner.episode_keys`): the simulated
drones start where its drones start, hovering, among its obstacles, over its pads moving as
they move. The station then flies it as it would fly real drones — motion capture at the swarm
rate, velocities tracked from poses, the policy and the filter in numpy, the firmware's modes
and the landing sequence — on a simulated clock, as fast as the computer allows. What happened
is read from the simulated world (`env.metrics.episode_metrics`: its landing rule, its
contacts), in the evaluator's format, so the two can be set beside each other episode by
episode (`evaluation.summary.paired_tests`).
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from safeswarm.errors import SafeSwarmError


def swarm_for(sc):
    """A swarm file for flying scenario `sc` as it is: one mocap body per drone and per pad (the
    pads may move), a geofence its arena's walls plus the fence margin, the scenario's rates
    and speed limit, the default interlocks."""
    from safeswarm.deploy.swarm import FENCE_MARGIN, DroneSpec, Geofence, Mocap, SwarmFile

    hx, hy = sc.arena.size[0] / 2 + FENCE_MARGIN, sc.arena.size[1] / 2 + FENCE_MARGIN
    models = sc.drones.models
    drones = tuple(DroneSpec(uri=f"sim://{i}", body=f"cf{i + 1}", model=models[i % len(models)], pad=f"pad{i + 1}")
                   for i in range(sc.n_drones))
    return SwarmFile(drones=drones, scenario=sc.name, mocap=Mocap(system="mock"), policy_hz=sc.policy_hz,
                     max_speed=min(sc.max_speed, 3.0), geofence=Geofence(low=(-hx, -hy, 0.0),
                                                                          high=(hx, hy, sc.arena.ceiling)),
                     takeoff_height=min(1.0, sc.arena.ceiling / 2)).validate()


def check_rehearsable(sc) -> None:
    """A scenario the station can fly as the evaluator does, or one line saying why not."""
    if sc.pedestrians.count:
        raise SafeSwarmError(f"--scenario {sc.name}: has pedestrians, which the ground station does not track "
                             "(motion capture follows drones and pads); rehearse a scenario without them")
    if sc.sensing.latency or sc.sensing.noise:
        raise SafeSwarmError(f"--scenario {sc.name}: declares sensing noise or latency, which a rehearsal gets from "
                             "its own station and links; rehearse the scenario with exact sensing")


class Rehearsal:
    """One compiled station program for scenario `sc` flown by policy `policy` (a name), and
    each episode flown in turn by `fly(key)`."""

    def __init__(self, sc, policy: str, safety, drones=None):
        """`drones`: the simulator the drones fly in (`deploy.physics`; default the JAX world)."""
        from safeswarm.deploy.mirror import Mirror
        from safeswarm.deploy.physics import JaxDrones
        from safeswarm.deploy.run import _station_policy

        check_rehearsable(sc)
        self.sc, self.swarm = sc, swarm_for(sc)
        self.mirror = Mirror(sc, safety)
        self.policy = _station_policy(policy, self.mirror.env)  # a wrong policy file stops here
        self.drones = drones or JaxDrones(sc)

    def fly(self, key) -> dict[str, np.ndarray]:
        """Episode `key` (1,) flown by the station: the evaluator's per-episode metrics (leading
        axis 1), landing time counted from the station's first command, a drone landed after
        the time limit (by the station's closing land) not counted as landed."""
        from safeswarm.deploy.clock import SimClock
        from safeswarm.deploy.flightlog import MODES, FlightLog, columns
        from safeswarm.deploy.links import CallLog, SimLink, SimSwarm
        from safeswarm.deploy.mocap import SimMocap
        from safeswarm.deploy.station import FLY, GroundStation
        from safeswarm.env.metrics import episode_metrics
        from safeswarm.world.world import LANDED

        sc, swarm = self.sc, self.swarm
        calls = CallLog(SimClock())
        sim = SimSwarm(sc, calls, drones=self.drones, key=key, airborne=True)
        self.mirror.start_episode(key)
        links = [SimLink(sim, i, d.uri) for i, d in enumerate(swarm.drones)]
        mocap = SimMocap(sim, [d.body for d in swarm.drones], [d.pad for d in swarm.drones], swarm.extpos_hz)
        sim.start()
        mocap.start()
        try:
            wait = calls.clock.now() + swarm.mocap.timeout_s
            while not all(mocap.poses.get(d.body) and mocap.poses.get(d.pad) for d in swarm.drones):
                if calls.clock.now() > wait:
                    raise SafeSwarmError("rehearsal: the simulated motion capture never saw every drone and pad")
                calls.clock.sleep(1.0 / swarm.extpos_hz)
            station = GroundStation(swarm, self.mirror, self.policy, links, mocap, FlightLog(None, {}),
                                    clock=calls.clock)
            first = int(sim.s.step[0])
            station.fly(sc.time_limit)
        finally:
            mocap.close()
            sim.close()
        end = episode_metrics(sim.s, sc.policy_hz, sc.pads.radius)
        m = {f.name: np.asarray(getattr(end, f.name)) for f in fields(end)}
        late = np.asarray(sim.s.touchdown_step) - first > sc.max_steps
        landed = (np.asarray(sim.s.status) == LANDED) & ~late
        m["landed"], m["success"] = landed, m["success"] & landed
        m["error"] = np.where(landed, m["error"], np.nan)
        m["time"] = np.where(landed, (np.asarray(sim.s.touchdown_step) - first) / sc.policy_hz, np.nan)
        # The filter's work is the station's (the simulated world flies what it is sent).
        log = columns(station.log.rows)
        flying = log["mode"] == MODES.index(FLY)
        changed = log["filter_changed"] & flying
        m["flown"], m["filter_changed"] = flying.sum(0)[None], changed.sum(0)[None]
        m["filter_correction"] = np.where(changed, log["filter_correction"], 0.0).sum(0)[None]
        m["slack_events"] = (log["filter_slack_event"] & flying).sum(0)[None]
        return m


def rehearse(sc, policy: str, safety, episodes: int, seed: int, progress: bool = True,
             drones=None) -> dict[str, np.ndarray]:
    """The evaluator's episodes 0..episodes-1 of `seed` flown by the ground station, their
    metrics stacked as `evaluation.runner.run_episodes` gives them."""
    from tqdm import tqdm

    from safeswarm.evaluation.runner import episode_keys

    rehearsal = Rehearsal(sc, policy, safety, drones)
    keys = episode_keys(seed, 0, episodes)
    rows = [rehearsal.fly(keys[k:k + 1]) for k in tqdm(range(episodes), desc="station episodes", unit="ep",
                                                     disable=not progress, leave=False)]
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}

