"""The swarm file: which drones fly, where their pads and obstacles are, and the lab's limits.

    scenario: static          # the built-in (or YAML) scenario the policy was trained on
    mocap: {system: vicon, hostname: 192.168.1.10, timeout_s: 5}
    policy_hz: 25
    max_speed: 0.5            # m/s, at most the scenario's
    geofence: {low: [-2.5, -2.5, 0.0], high: [2.5, 2.5, 2.0]}
    drones:
      - {uri: radio://0/80/2M/E7E7E7E701, model: cf2x_T350, body: cf1, pad: pad1}
      - {uri: radio://0/80/2M/E7E7E7E702, model: cf2x_T350, body: cf2, pad_pose: [1.0, -1.0]}
    obstacles:
      - {kind: cylinder, pose: [0.0, 0.5], radius: 0.2, height: 2.0}
      - {kind: box, pose: [-1.0, 0.0], half_size: [0.3, 0.2], height: 1.0}

Pads are mocap rigid bodies (`pad`) or fixed poses (`pad_pose`); obstacles are fixed poses
(`pose`: a tracked obstacle, `body`, is refused — the station does not follow one yet, and one
it silently left out would be flown into); drones are always mocap bodies. Every field is
checked by name, type and range; a file that is wrong is refused with one line naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from safeswarm.errors import SafeSwarmError
from safeswarm.scenario.io import from_dict, read_yaml

MOCAP_SYSTEMS = ("vicon", "optitrack", "qualisys", "mock")
FENCE_MARGIN = 0.3  # m between the filter's walls and the geofence


@dataclass(frozen=True)
class Mocap:
    system: str = "vicon"
    hostname: str = ""
    timeout_s: float = 5.0
    """Seconds to wait for the server's first frame before giving up (motors never armed)."""
    rigid_bodies: str = ""
    """mock system only: fixed poses, `name(x,y,z,qw,qx,qy,qz);…` (motioncapture's mock format)."""


@dataclass(frozen=True)
class Geofence:
    low: tuple[float, float, float] = (-2.5, -2.5, 0.0)
    high: tuple[float, float, float] = (2.5, 2.5, 2.0)


@dataclass(frozen=True)
class Interlocks:
    """What makes the station land or stop a drone: each a threshold, and none can be switched
    off (a NaN or infinite one is refused)."""

    stale_mocap_s: float = 0.15
    """A drone whose mocap pose is older than this lands (its extpos feed has stopped)."""
    disagreement_m: float = 0.15
    """The drone's own position estimate this far from mocap: it lands (its estimator has diverged)."""
    low_battery_v: float = 3.1
    """Battery below this: land."""
    overrun_s: float = 0.1
    """A policy-loop iteration this late: every drone lands (the commands are no longer fresh)."""
    link_timeout_s: float = 0.5
    """No answer from a drone's link for this long: stop it (the firmware levels out, then cuts)."""


@dataclass(frozen=True)
class DroneSpec:
    uri: str = ""
    body: str = ""
    model: str = "cf2x_T350"
    pad: str = ""
    pad_pose: tuple[float, ...] = ()


@dataclass(frozen=True)
class ObstacleSpec:
    kind: str = "cylinder"
    body: str = ""
    pose: tuple[float, ...] = ()
    radius: float = 0.2
    half_size: tuple[float, float] = (0.2, 0.2)
    height: float = 2.0


@dataclass(frozen=True)
class SwarmFile:
    drones: tuple[DroneSpec, ...] = ()
    scenario: str = "static"
    mocap: Mocap = field(default_factory=Mocap)
    policy_hz: int = 25
    extpos_hz: int = 100
    max_speed: float = 0.5
    takeoff_height: float = 1.0
    takeoff_s: float = 2.0
    geofence: Geofence = field(default_factory=Geofence)
    interlocks: Interlocks = field(default_factory=Interlocks)
    obstacles: tuple[ObstacleSpec, ...] = ()

    def validate(self) -> "SwarmFile":
        from safeswarm.scenario.spec import DRONE_MODELS, finite_everywhere

        finite_everywhere(self, "")  # a NaN threshold would silently turn its interlock off
        if not self.drones:
            raise SafeSwarmError("drones: the swarm file names no drones")
        if self.mocap.system not in MOCAP_SYSTEMS:
            raise SafeSwarmError(f"mocap.system: unknown {self.mocap.system!r}; known: {', '.join(MOCAP_SYSTEMS)}")
        if self.mocap.system != "mock" and not self.mocap.hostname:
            raise SafeSwarmError(f"mocap.hostname: required for {self.mocap.system}")
        seen_uri, seen_body = set(), set()
        for i, d in enumerate(self.drones):
            where = f"drones[{i}]"
            if not d.body:
                raise SafeSwarmError(f"{where}.body: every drone needs its mocap rigid body")
            if not d.uri.startswith(("radio://", "udp://", "usb://", "sim://")):
                raise SafeSwarmError(f"{where}.uri: expected radio://, udp://, usb:// or sim:// (got {d.uri!r})")
            if d.uri in seen_uri or d.body in seen_body:
                raise SafeSwarmError(f"{where}: uri or body used twice")
            seen_uri.add(d.uri)
            seen_body.add(d.body)
            if d.model not in DRONE_MODELS:
                raise SafeSwarmError(f"{where}.model: unknown {d.model!r}; known: {', '.join(DRONE_MODELS)}")
            if bool(d.pad) == bool(d.pad_pose):
                raise SafeSwarmError(f"{where}: give its pad as a mocap body (pad) or a fixed pose (pad_pose), one of them")
            if d.pad_pose and len(d.pad_pose) != 2:
                raise SafeSwarmError(f"{where}.pad_pose: expected [x, y] (got {list(d.pad_pose)})")
        for i, o in enumerate(self.obstacles):
            where = f"obstacles[{i}]"
            if o.kind not in ("cylinder", "box"):
                raise SafeSwarmError(f"{where}.kind: cylinder or box (got {o.kind!r})")
            if o.body:
                raise SafeSwarmError(f"{where}.body: obstacles tracked by motion capture are not flown yet "
                                     "(the filter would not know where it is); give its fixed pose [x, y]")
            if not o.pose:
                raise SafeSwarmError(f"{where}.pose: give its fixed pose [x, y]")
            if o.pose and len(o.pose) != 2:
                raise SafeSwarmError(f"{where}.pose: expected [x, y] (got {list(o.pose)})")
            for name in ("radius", "height"):
                if not getattr(o, name) > 0:
                    raise SafeSwarmError(f"{where}.{name}: must be > 0")
        lo, hi = self.geofence.low, self.geofence.high
        if not all(a < b for a, b in zip(lo, hi)):
            raise SafeSwarmError("geofence: every low must be below its high")
        for name in ("policy_hz", "extpos_hz"):
            if not 1 <= getattr(self, name) <= 500:
                raise SafeSwarmError(f"{name}: must be in [1, 500] (got {getattr(self, name)})")
        if not 0 < self.max_speed <= 3.0:
            raise SafeSwarmError(f"max_speed: must be in (0, 3] m/s (got {self.max_speed})")
        if not lo[2] < self.takeoff_height < hi[2]:
            raise SafeSwarmError("takeoff_height: must lie inside the geofence")
        for f in ("stale_mocap_s", "disagreement_m", "overrun_s", "link_timeout_s", "low_battery_v"):
            if not getattr(self.interlocks, f) > 0:
                raise SafeSwarmError(f"interlocks.{f}: must be > 0")
        if not self.takeoff_s > 0:
            raise SafeSwarmError(f"takeoff_s: must be > 0 (got {self.takeoff_s})")
        if not self.mocap.timeout_s > 0:
            raise SafeSwarmError(f"mocap.timeout_s: must be > 0 (got {self.mocap.timeout_s})")
        size = self.arena_size()
        for i, d in enumerate(self.drones):
            if d.pad_pose and any(abs(d.pad_pose[k]) >= size[k] / 2 for k in (0, 1)):
                raise SafeSwarmError(f"drones[{i}].pad_pose: {list(d.pad_pose)} is not inside the geofence by its "
                                     f"{FENCE_MARGIN} m margin (the drone could not reach it)")
        pads = [d.pad or tuple(d.pad_pose) for d in self.drones]
        for i, p in enumerate(pads):
            if p in pads[:i]:
                raise SafeSwarmError(f"drones[{i}]: its pad is drones[{pads.index(p)}]'s too (one drone a pad)")
        return self

    def arena_size(self) -> tuple[float, float]:
        """The flight's arena (the filter's walls, where a rehearsal places pads and starts): centred
        on the origin, inside the geofence by FENCE_MARGIN, so the filter keeps drones from the fence."""
        lo, hi = self.geofence.low, self.geofence.high
        return tuple(2 * min(abs(lo[k]), abs(hi[k])) - 2 * FENCE_MARGIN for k in (0, 1))

    def scenario_for(self, base):
        """The scenario the flight is: the policy's scenario with this swarm's drones, rates,
        speed limit and fixed obstacles, no pedestrians (a lab has none in the mocap volume)."""
        from safeswarm.scenario.spec import Obstacles

        n = len(self.drones)
        if base.n_drones != n:
            raise SafeSwarmError(f"drones: the swarm has {n} drones, scenario {base.name} {base.n_drones} "
                                 f"(the policy's critic and observation layout were made for that count)")
        if base.physics_hz % self.policy_hz:
            raise SafeSwarmError(f"policy_hz: {self.policy_hz} does not divide the physics rate ({base.physics_hz} Hz)")
        if self.max_speed > base.max_speed:
            raise SafeSwarmError(f"max_speed: {self.max_speed} m/s is above the policy's ({base.max_speed})")
        cyl = tuple((o.pose[0], o.pose[1], o.radius, o.height) for o in self.obstacles if o.kind == "cylinder" and o.pose)
        box = tuple((o.pose[0], o.pose[1], o.half_size[0], o.half_size[1], o.height)
                    for o in self.obstacles if o.kind == "box" and o.pose)
        size = self.arena_size()
        if min(size) <= 0.5:
            raise SafeSwarmError("geofence: too small for a flight (under 0.5 m inside its margin)")
        pads = base.pads
        if all(d.pad_pose for d in self.drones):
            pads = replace(pads, positions=tuple(tuple(d.pad_pose) for d in self.drones), motion=("static",))
        return replace(base, max_speed=self.max_speed, pads=pads,
                       arena=replace(base.arena, size=size, ceiling=self.geofence.high[2] + 0.5),
                       drones=replace(base.drones, models=tuple(d.model for d in self.drones), mass_jitter=0.0),
                       obstacles=Obstacles(cylinders=len(cyl), boxes=len(box), fixed_cylinders=cyl, fixed_boxes=box),
                       pedestrians=replace(base.pedestrians, count=0),
                       # Real sensing: the lab's own noise and radio delay, nothing simulated on top.
                       sensing=replace(base.sensing, observation_noise=0.0, action_latency=0))


def load_swarm(path: str | Path) -> SwarmFile:
    path = Path(path)
    return from_dict(SwarmFile, read_yaml(path, f"--swarm {path}"), "swarm").validate()
