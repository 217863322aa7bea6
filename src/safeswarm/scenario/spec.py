"""The typed, validated description of a landing scenario.

Every backend (the JAX world, PyBullet, real flights) is built from one `Scenario`. Ranges are
``(low, high)`` pairs sampled uniformly per episode; a fixed value is a range with low == high.
Lengths are metres, speeds m/s, times seconds, angles radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from safeswarm.errors import SafeSwarmError

Range = tuple[float, float]

DRONE_MODELS = ("cf2x_L250", "cf2x_P250", "cf2x_T350", "cf21B_500")
DYNAMICS = ("first_principles", "so_rpy", "so_rpy_rotor", "so_rpy_rotor_drag")
PAD_MOTIONS = ("static", "linear", "circular")
MAX_SPEED_LIMIT = 10.0
"""m/s: the highest speed limit a scenario or policy may ask for; a sanity bound well above what a
Crazyflie 2.x flies (the baselines' 3 m/s is MARLander's), so a typo or a corrupt file is refused."""


def _fail(path: str, reason: str) -> None:
    raise SafeSwarmError(f"{path}: {reason}")


def _positive(path: str, value: float) -> None:
    if not value > 0:
        _fail(path, f"must be > 0 (got {value})")


def _non_negative(path: str, value: float) -> None:
    if not value >= 0:
        _fail(path, f"must be >= 0 (got {value})")


def _penalty(path: str, value: float) -> None:
    if not value <= 0:
        _fail(path, f"must be <= 0, it is a penalty (got {value})")


def _each(path: str, obj, check, names: tuple[str, ...]) -> None:
    """`check(path.name, value)` on each named field of `obj`."""
    for name in names:
        check(f"{path}.{name}", getattr(obj, name))


def finite_everywhere(value, path: str) -> None:
    """Every number in a scenario is finite: an infinite speed limit or a NaN reward weight is
    refused by its field's path, before any range check can be fooled by it (NaN compares false
    with everything) or a backend meets it."""
    import dataclasses
    import math

    if isinstance(value, bool) or isinstance(value, str) or value is None:
        return
    if isinstance(value, (int, float)):
        if not math.isfinite(value):
            _fail(path, f"must be a finite number (got {value})")
    elif dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            finite_everywhere(getattr(value, f.name), f"{path}.{f.name}" if path else f.name)
    elif isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            finite_everywhere(v, f"{path}[{i}]")


def _range(path: str, value: Range, positive: bool = False) -> None:
    low, high = value
    if low > high:
        _fail(path, f"low must not exceed high (got {list(value)})")
    (_positive if positive else _non_negative)(path, low)


@dataclass(frozen=True)
class Arena:
    size: tuple[float, float] = (8.0, 8.0)
    """Width (x) and depth (y) of the flying area, centred on the origin."""
    ceiling: float = 3.0
    """Drones above this height are out of bounds."""

    def validate(self, path: str) -> None:
        _positive(f"{path}.size[0]", self.size[0])
        _positive(f"{path}.size[1]", self.size[1])
        _positive(f"{path}.ceiling", self.ceiling)


@dataclass(frozen=True)
class Drones:
    count: int = 4
    models: tuple[str, ...] = ("cf2x_L250",)
    """crazyflow models: one for the whole swarm, or one per drone (a mixed swarm)."""
    dynamics: str = "first_principles"
    """crazyflow dynamics model shared by all drones."""
    radius: float = 0.06
    """Collision body: a vertical cylinder of this radius and `height` (Crazyflie 2.x)."""
    height: float = 0.025
    start_distance: Range = (2.5, 3.5)
    """Horizontal distance from each drone's start to its pad."""
    start_height: Range = (1.0, 1.5)
    mass_jitter: float = 0.0
    """Per-episode relative mass change, uniform in [-jitter, +jitter] (the controller is not told)."""
    min_start_separation: float = 0.5
    """Centre-to-centre distance between any two starts."""
    starts: tuple[tuple[float, float, float], ...] = ()
    """Fixed starts [x, y, z], one per drone; empty: sampled each episode."""

    def model_of(self, i: int) -> str:
        return self.models[0] if len(self.models) == 1 else self.models[i]

    def validate(self, path: str) -> None:
        if self.count < 1:
            _fail(f"{path}.count", f"must be >= 1 (got {self.count})")
        if len(self.models) not in (1, self.count):
            _fail(
                f"{path}.models",
                f"give one model or one per drone ({self.count}), got {len(self.models)}",
            )
        for j, name in enumerate(self.models):
            if name not in DRONE_MODELS:
                _fail(f"{path}.models[{j}]", f"unknown model {name!r}; known: {', '.join(DRONE_MODELS)}")
        if self.dynamics not in DYNAMICS:
            _fail(f"{path}.dynamics", f"unknown dynamics {self.dynamics!r}; known: {', '.join(DYNAMICS)}")
        _positive(f"{path}.radius", self.radius)
        _positive(f"{path}.height", self.height)
        _range(f"{path}.start_distance", self.start_distance)
        _range(f"{path}.start_height", self.start_height, positive=True)
        if not 0 <= self.mass_jitter < 0.5:
            _fail(f"{path}.mass_jitter", f"must be in [0, 0.5) (got {self.mass_jitter})")
        if self.starts and len(self.starts) != self.count:
            _fail(f"{path}.starts", f"give one start per drone ({self.count}), got {len(self.starts)}")
        if self.min_start_separation < 2 * self.radius:
            _fail(
                f"{path}.min_start_separation",
                f"must be >= two drone radii ({2 * self.radius}) so drones do not start in contact",
            )


@dataclass(frozen=True)
class Pads:
    count: int | None = None
    """Number of pads; defaults to one per drone. Must equal the number of drones."""
    radius: float = 0.15
    height: float = 0.1
    """Pads are platforms (vertical cylinders) this tall; drones land on their top."""
    motion: tuple[str, ...] = ("static",)
    """Motion kinds sampled per pad and episode: static, linear (back and forth), circular."""
    speed: Range = (0.0, 0.0)
    amplitude: Range = (0.5, 0.8)
    """Half-length of a linear path, or the radius of a circular one."""
    min_separation: float = 0.6
    """Gap between the swept areas of any two pads."""
    positions: tuple[tuple[float, float], ...] = ()
    """Fixed pad centres [x, y] (path centres for moving pads); empty: sampled each episode."""

    def validate(self, path: str, n_drones: int) -> None:
        if self.count is not None and self.count != n_drones:
            _fail(f"{path}.count", f"each drone needs its own pad: {self.count} pads for {n_drones} drones")
        _positive(f"{path}.radius", self.radius)
        _positive(f"{path}.height", self.height)
        if not self.motion:
            _fail(f"{path}.motion", "must list at least one motion kind")
        for j, kind in enumerate(self.motion):
            if kind not in PAD_MOTIONS:
                _fail(f"{path}.motion[{j}]", f"unknown motion {kind!r}; known: {', '.join(PAD_MOTIONS)}")
        _range(f"{path}.speed", self.speed)
        _range(f"{path}.amplitude", self.amplitude)
        moving = any(kind != "static" for kind in self.motion)
        if moving and self.speed[1] <= 0:
            _fail(f"{path}.speed", "moving pads need a speed > 0")
        if moving and self.amplitude[0] <= 0:
            _fail(f"{path}.amplitude", "moving pads need an amplitude > 0")
        _non_negative(f"{path}.min_separation", self.min_separation)
        if self.positions and len(self.positions) != n_drones:
            _fail(f"{path}.positions", f"give one pad per drone ({n_drones}), got {len(self.positions)}")

    @property
    def moving(self) -> bool:
        return any(kind != "static" for kind in self.motion)

    @property
    def sweep_radius(self) -> float:
        """Radius of the disc that contains a pad's whole path."""
        return self.radius + (self.amplitude[1] if self.moving else 0.0)


@dataclass(frozen=True)
class Obstacles:
    cylinders: int = 2
    boxes: int = 1
    radius: Range = (0.15, 0.3)
    """Cylinder radius."""
    half_size: Range = (0.15, 0.3)
    """Box half-extent along x and along y (sampled separately)."""
    height: Range = (1.8, 2.5)
    placement: Literal["between", "uniform"] = "between"
    """between: near the line from a drone's start to its pad; uniform: anywhere in the arena."""
    clearance: float = 0.3
    """Free gap kept between an obstacle and any pad path, start or other obstacle."""
    fixed_cylinders: tuple[tuple[float, float, float, float], ...] = ()
    """Cylinders [x, y, radius, height] placed every episode, replacing the sampled ones."""
    fixed_boxes: tuple[tuple[float, float, float, float, float], ...] = ()
    """Boxes [x, y, half_x, half_y, height] placed every episode, replacing the sampled ones."""

    def validate(self, path: str) -> None:
        if self.cylinders < 0 or self.boxes < 0:
            _fail(path, "obstacle counts must be >= 0")
        _range(f"{path}.radius", self.radius, positive=True)
        _range(f"{path}.half_size", self.half_size, positive=True)
        _range(f"{path}.height", self.height, positive=True)
        if self.placement not in ("between", "uniform"):
            _fail(f"{path}.placement", f"must be 'between' or 'uniform' (got {self.placement!r})")
        _non_negative(f"{path}.clearance", self.clearance)
        if self.fixed_cylinders and len(self.fixed_cylinders) != self.cylinders:
            _fail(f"{path}.fixed_cylinders", f"expected {self.cylinders} (obstacles.cylinders), got {len(self.fixed_cylinders)}")
        if self.fixed_boxes and len(self.fixed_boxes) != self.boxes:
            _fail(f"{path}.fixed_boxes", f"expected {self.boxes} (obstacles.boxes), got {len(self.fixed_boxes)}")
        for j, (_, _, r, h) in enumerate(self.fixed_cylinders):
            _positive(f"{path}.fixed_cylinders[{j}].radius", r)
            _positive(f"{path}.fixed_cylinders[{j}].height", h)
        for j, (_, _, hx, hy, h) in enumerate(self.fixed_boxes):
            _positive(f"{path}.fixed_boxes[{j}].half_x", hx)
            _positive(f"{path}.fixed_boxes[{j}].half_y", hy)
            _positive(f"{path}.fixed_boxes[{j}].height", h)

    @property
    def count(self) -> int:
        return self.cylinders + self.boxes


@dataclass(frozen=True)
class Pedestrians:
    count: int = 0
    radius: float = 0.3
    height: float = 1.75
    preferred_speed: Range = (0.8, 1.2)
    relaxation_time: float = 1.0
    """Social force: time to reach the preferred velocity (CrowdNav: 1 s)."""
    repulsion_strength: float = 2.0
    """Social force A (m/s^2): push at contact, A * exp(-gap / B)."""
    repulsion_range: float = 0.3
    """Social force B (m). Longer ranges jam a dense crowd in a small arena: with CrowdNav's
    A = 2, B = 1 the 12 pedestrians of `crowd` mostly stand still, pushed apart by each other,
    the walls and the pads."""
    goal_tolerance: float = 0.3
    goal_timeout: float = 15.0
    """A pedestrian picks a new goal when it reaches its goal or after this many seconds."""

    def validate(self, path: str) -> None:
        _each(path, self, _non_negative, ("count", "repulsion_strength"))
        _each(path, self, _positive, ("radius", "height", "relaxation_time", "repulsion_range", "goal_tolerance",
                                      "goal_timeout"))
        _range(f"{path}.preferred_speed", self.preferred_speed)


@dataclass(frozen=True)
class Reward:
    """The paper's four terms (eq. 1-6) and a landing bonus (ours; 0 gives the paper's reward)."""

    lam: float = 0.02
    """lambda of r_encourage = lam / (|P_pad|^2 + eps)."""
    eps: float = 0.1
    collision_penalty: float = -10.0
    edge_penalty: float = -0.05
    """Per step while the drone is below its landing height and not landed."""
    gamma: float = -0.01
    """gamma of r_velocity = gamma * |v|^2 * (alpha + beta); negative: a penalty."""
    landing_bonus: float = 50.0
    """Once, at touchdown. The paper's reward has none; landing ends the drone's episode, so
    without it hovering at the pad would pay more than landing."""
    precision_bonus: float = 50.0
    """Once, at touchdown, times exp(-e / precision_scale) for a touchdown error e (ours): the
    paper's r_encourage is nearly flat within eps of the pad, so it barely pulls to the centre.
    Pointed at 0, so it pulls toward the centre from anywhere on the pad."""
    precision_scale: float = 0.05
    """Metres; the touchdown error at which the precision bonus has fallen to 1/e."""
    progress: float = 0.0
    """Per metre the drone comes closer to its landing point along the approach funnel in a step
    (ours; potential-based shaping, Ng et al. 1999). Off by default: it made MAPPO's training
    unstable (docs/notes.md). 0 with the two bonuses at 0 gives the paper's reward."""
    approach_slope: float = 1.0
    """The funnel the progress term measures distance along: the height above the landing point
    it wants is approach_slope x the horizontal distance, capped at approach_height — from
    above, as a pilot lands, instead of low and into the pad's side."""
    approach_height: float = 0.8
    proximity_penalty: float = 0.0
    """Per step, times (1 - d / proximity_range)^2 for the distance d from the drone's centre to
    the nearest solid's closest point (ours; a soft collision penalty, as Wang et al. 2024 price
    nearness before contact): a learner without a safety layer is told an obstacle is near
    before it hits it. Off by default; <= 0."""
    proximity_range: float = 0.4
    """Metres from the drone's centre at which the proximity penalty starts."""

    def validate(self, path: str) -> None:
        _each(path, self, _positive, ("eps", "proximity_range", "precision_scale"))
        _each(path, self, _penalty, ("collision_penalty", "edge_penalty", "gamma", "proximity_penalty"))
        _each(path, self, _non_negative, ("landing_bonus", "precision_bonus", "progress", "approach_slope",
                                          "approach_height"))


@dataclass(frozen=True)
class Landing:
    touchdown_speed: float = 0.5
    """Largest speed relative to the pad at touchdown; faster is a crash onto the pad."""
    tolerance: float = 0.005
    """A drone's bottom within this height above its pad's top counts as touching it."""

    def validate(self, path: str) -> None:
        _positive(f"{path}.touchdown_speed", self.touchdown_speed)
        _positive(f"{path}.tolerance", self.tolerance)


@dataclass(frozen=True)
class Sensing:
    k_obstacles: int = 4
    """Nearest obstacles, pedestrians and other pads in each drone's observation."""
    k_drones: int = 3
    observation_noise: Range = (0.0, 0.0)
    """Std of Gaussian noise on observed positions (m) and velocities (m/s): one value, or a
    range from which each world draws its own per episode (a motion-capture system's quality)."""
    action_latency: tuple[int, int] = (0, 0)
    """Policy steps between a command and its effect: one value, or a range from which each
    drone draws its own per episode (its radio link)."""

    def __post_init__(self) -> None:
        # A plain number from Python code is a fixed value, as it is in a scenario file.
        for name in ("observation_noise", "action_latency"):
            value = getattr(self, name)
            if not isinstance(value, (tuple, list)):
                object.__setattr__(self, name, (value, value))
            elif isinstance(value, list):
                object.__setattr__(self, name, tuple(value))

    @property
    def noise(self) -> float:
        """The largest noise std a world may draw: what a filter must be declared against."""
        return float(self.observation_noise[1])

    @property
    def latency(self) -> int:
        """The largest latency a drone may draw (policy steps): the command queue's length."""
        return int(self.action_latency[1])

    @property
    def varied_noise(self) -> bool:
        return self.observation_noise[0] != self.observation_noise[1]

    @property
    def varied_latency(self) -> bool:
        return self.action_latency[0] != self.action_latency[1]

    def validate(self, path: str) -> None:
        if self.k_obstacles < 1:
            _fail(f"{path}.k_obstacles", f"must be >= 1 (got {self.k_obstacles})")
        if self.k_drones < 1:
            _fail(f"{path}.k_drones", f"must be >= 1 (got {self.k_drones})")
        _range(f"{path}.observation_noise", self.observation_noise)
        _range(f"{path}.action_latency", self.action_latency)


@dataclass(frozen=True)
class Aerodynamics:
    """Forces the rotors' air puts on the drones (`world.aero`: gym-pybullet-drones' models)."""
    ground_effect: bool = False
    """More thrust near the surface beneath (floor or pad): +27 % at 3.8 cm and below, +15 % at
    5 cm, +4 % at 10 cm."""
    downwash: bool = False
    """A drone below another is pushed down by the upper one's rotor wash."""


@dataclass(frozen=True)
class Scenario:
    name: str = "custom"
    arena: Arena = field(default_factory=Arena)
    drones: Drones = field(default_factory=Drones)
    pads: Pads = field(default_factory=Pads)
    obstacles: Obstacles = field(default_factory=Obstacles)
    pedestrians: Pedestrians = field(default_factory=Pedestrians)
    reward: Reward = field(default_factory=Reward)
    landing: Landing = field(default_factory=Landing)
    sensing: Sensing = field(default_factory=Sensing)
    aerodynamics: Aerodynamics = field(default_factory=Aerodynamics)
    policy_hz: int = 25
    physics_hz: int = 250
    time_limit: float = 30.0
    max_speed: float = 1.0
    """Bound on each component of the commanded velocity."""

    def validate(self) -> Scenario:
        finite_everywhere(self, "")
        self.arena.validate("arena")
        self.drones.validate("drones")
        self.pads.validate("pads", self.drones.count)
        self.obstacles.validate("obstacles")
        self.pedestrians.validate("pedestrians")
        self.reward.validate("reward")
        self.landing.validate("landing")
        self.sensing.validate("sensing")
        if self.policy_hz < 1:
            _fail("policy_hz", f"must be >= 1 (got {self.policy_hz})")
        if self.physics_hz < 250:
            _fail("physics_hz", f"must be >= 250 for the controller to be stable (got {self.physics_hz})")
        if self.physics_hz % self.policy_hz:
            _fail("physics_hz", f"must be a multiple of policy_hz ({self.policy_hz})")
        _positive("time_limit", self.time_limit)
        steps = int(self.time_limit * self.policy_hz)
        if self.sensing.latency >= steps:
            _fail("sensing.action_latency", f"must be shorter than the episode ({steps} policy steps of "
                  f"{self.time_limit:g} s; got {self.sensing.latency})")
        _positive("max_speed", self.max_speed)
        if self.max_speed > MAX_SPEED_LIMIT:
            _fail("max_speed", f"must be at most {MAX_SPEED_LIMIT} m/s, above what a Crazyflie 2.x can fly (got {self.max_speed})")
        if self.drones.start_height[1] >= self.arena.ceiling:
            _fail("drones.start_height", f"must be below arena.ceiling ({self.arena.ceiling})")
        if self.pads.height + self.drones.height >= self.arena.ceiling:
            _fail("pads.height", "pads must be lower than the ceiling")
        self._validate_fixed_geometry()
        return self

    def _validate_fixed_geometry(self) -> None:
        """Impossible fixed placements: a pad or start inside an obstacle or outside the arena."""
        hx, hy = self.arena.size[0] / 2, self.arena.size[1] / 2
        sweep = self.pads.sweep_radius
        for j, (x, y) in enumerate(self.pads.positions):
            if abs(x) > hx - sweep or abs(y) > hy - sweep:
                _fail(f"pads.positions[{j}]", f"pad path leaves the {self.arena.size[0]}x{self.arena.size[1]} m arena")
            for k, (cx, cy, r, _) in enumerate(self.obstacles.fixed_cylinders):
                if ((x - cx) ** 2 + (y - cy) ** 2) ** 0.5 < r + sweep:
                    _fail(f"pads.positions[{j}]", f"pad inside obstacle obstacles.fixed_cylinders[{k}]")
            for k, (cx, cy, bx, by, _) in enumerate(self.obstacles.fixed_boxes):
                dx, dy = max(abs(x - cx) - bx, 0.0), max(abs(y - cy) - by, 0.0)
                if (dx * dx + dy * dy) ** 0.5 < sweep:
                    _fail(f"pads.positions[{j}]", f"pad inside obstacle obstacles.fixed_boxes[{k}]")
        r_d = self.drones.radius
        for j, (x, y, z) in enumerate(self.drones.starts):
            if abs(x) > hx - r_d or abs(y) > hy - r_d or not 0 < z < self.arena.ceiling:
                _fail(f"drones.starts[{j}]", "start outside the arena")
            for k, (cx, cy, r, h) in enumerate(self.obstacles.fixed_cylinders):
                if ((x - cx) ** 2 + (y - cy) ** 2) ** 0.5 < r + r_d and z < h + self.drones.height:
                    _fail(f"drones.starts[{j}]", f"drone starts inside obstacle obstacles.fixed_cylinders[{k}]")
            for k in range(j):
                ox, oy, oz = self.drones.starts[k]
                if ((x - ox) ** 2 + (y - oy) ** 2 + (z - oz) ** 2) ** 0.5 < self.drones.min_start_separation:
                    _fail(f"drones.starts[{j}]", f"closer than drones.min_start_separation to drones.starts[{k}]")

    @property
    def n_drones(self) -> int:
        return self.drones.count

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_hz

    @property
    def substeps(self) -> int:
        return self.physics_hz // self.policy_hz

    @property
    def max_steps(self) -> int:
        return int(round(self.time_limit * self.policy_hz))
