"""An automatic curriculum: success-gated stages from an easy flight to the scenario asked for.

The stages are derived from the scenario by one rule, whatever the scenario is:

  solo     one drone, its start near its pad (at most SOLO_START m away, SOLO_HEIGHT m up), nothing
           else in the arena, the pad still — where the paper's dense terms pull toward the pad
           and a landing is found by exploring;
  swarm    every drone, every obstacle, the scenario's own starts; pads still, no pedestrians;
  pads     the scenario's pad motion too (only if its pads move and it has pedestrians to add after);
  NAME     the scenario itself — always the last stage, never exceeded.

A stage equal to the one before it is dropped (`single` has one stage), and so is an easy stage
whose layout cannot be placed. The run moves on when the training success rate, averaged over
`window` updates of the current stage, has reached `gate` and the stage has stopped improving
(`Plateau`: success, touchdown error and landing time), or `STAGE_SETTLE` updates after the gate
was first met: an actor moved on as soon as it first lands is still slow and wobbly, and in the
harder stage it slid back into hovering. A stage whose success stalls below the gate — no new
best for `STAGE_SETTLE` updates — moves on too, if it has reached `STALL_FLOOR` of the gate: what
it teaches is learnt as far as this learner takes it, and a run that never reaches the scenario
asked for never yields a policy for it (MAPPO at lr 3e-4 without the filter sat on its solo
stage at 49 % for 720 updates: docs/learning.md). The actor and its observation normaliser
carry over from stage to stage; the critic and the optimiser start afresh (the global state, and
with it the critic's input, changes size with the drone count).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from safeswarm.errors import SafeSwarmError
from safeswarm.scenario.spec import Scenario

SOLO_START = (1.0, 2.0)
"""m: the solo stage's start distance range (capped by the scenario's own)."""
SOLO_HEIGHT = (0.8, 1.2)
"""m: the solo stage's start height range (capped by the scenario's own)."""
STAGE_PATIENCE = 20
"""Updates without improvement after which a stage past its gate is done."""
STAGE_SETTLE = 100
"""Updates after a stage first meets its gate at which it is done, improving or not."""
STALL_FLOOR = 0.5
"""Share of the gate an earlier stage must reach to move on once its success has stalled."""


@dataclass(frozen=True)
class Stage:
    name: str
    scenario: Scenario


def _capped(own: tuple[float, float], easy: tuple[float, float]) -> tuple[float, float]:
    return (min(own[0], easy[0]), min(own[1], easy[1]))


def _still(sc: Scenario) -> Scenario:
    return replace(sc, pads=replace(sc.pads, motion=("static",), speed=(0.0, 0.0)))


def _no_people(sc: Scenario) -> Scenario:
    return replace(sc, pedestrians=replace(sc.pedestrians, count=0))


def solo(sc: Scenario) -> Scenario:
    d, p, o = sc.drones, sc.pads, sc.obstacles
    drones = replace(d, count=1, models=d.models[:1], starts=d.starts[:1],
                     start_distance=_capped(d.start_distance, SOLO_START),
                     start_height=_capped(d.start_height, SOLO_HEIGHT))
    pads = replace(p, count=None if p.count is None else 1, positions=p.positions[:1])
    obstacles = replace(o, cylinders=0, boxes=0, fixed_cylinders=(), fixed_boxes=())
    return _no_people(_still(replace(sc, drones=drones, pads=pads, obstacles=obstacles)))


def stages(sc: Scenario, feasible=None) -> list[Stage]:
    """The stages toward `sc`, easiest first; the last is `sc` itself. `feasible(scenario)` says
    whether an easy stage's layouts can be placed (default: `world.layout.check_feasible`)."""
    if feasible is None:
        from safeswarm.world.layout import check_feasible

        def feasible(s: Scenario) -> bool:
            try:
                check_feasible(s)
            except SafeSwarmError:
                return False
            return True

    candidates = [("solo", solo(sc)), ("swarm", _no_people(_still(sc))), ("pads", _no_people(sc))]
    out: list[Stage] = []
    for name, s in candidates:
        s = replace(s, name=f"{sc.name}/{name}").validate()
        if _same(s, sc) or (out and _same(s, out[-1].scenario)) or not feasible(s):
            continue
        out.append(Stage(name, s))
    return out + [Stage(sc.name, sc)]


def _same(a: Scenario, b: Scenario) -> bool:
    return replace(a, name="") == replace(b, name="")


def smoothed(values: list[float], window: int) -> float:
    """Mean of the last `window` values (of fewer, if there are fewer)."""
    tail = values[-window:]
    return sum(tail) / max(len(tail), 1)


def gate_met(stage_success: list[float], gate: float, window: int) -> bool:
    """The stage's training success, over its last `window` updates, has reached `gate`."""
    return len(stage_success) >= window and smoothed(stage_success, window) >= gate


def stalled(stage_success: list[float], window: int, patience: int, min_gain: float = 0.01) -> bool:
    """No new best smoothed success (by `min_gain`) in the last `patience` updates of the stage."""
    best, best_at = -1.0, 0
    for i in range(1, len(stage_success) + 1):
        s = smoothed(stage_success[max(0, i - window):i], window)  # the prefix's tail, not a copy of it
        if s >= best + min_gain:
            best, best_at = s, i
    return len(stage_success) - best_at >= patience


def landed_mean(values: list[float], window: int) -> float:
    """Mean of the last `window` values that are not NaN (inf if none: nothing landed)."""
    landed = [v for v in values[-window:] if v == v]  # NaN: nothing landed that update
    return sum(landed) / len(landed) if landed else float("inf")


@dataclass
class Plateau:
    """Whether a stage still improves: a new best smoothed training success (by `min_gain`), or a
    new best smoothed touchdown error or landing time (by a `min_gain` fraction), within
    `patience` updates. Plain numbers, so it rebuilds from `metrics.jsonl` on resume."""

    patience: int
    window: int
    min_gain: float = 0.01
    best_success: float = -1.0
    best_error: float = float("inf")
    best_time: float = float("inf")
    since: int = 0

    def update(self, success: list[float], error: list[float], time: list[float]) -> bool:
        """Feed the stage's histories so far; True once `patience` updates brought nothing new."""
        s, e, t = smoothed(success, self.window), landed_mean(error, self.window), landed_mean(time, self.window)
        improved = False
        if s >= self.best_success + self.min_gain or (s >= 1.0 > self.best_success):
            self.best_success, improved = s, True
        if e < self.best_error * (1 - self.min_gain):
            self.best_error, improved = e, True
        if t < self.best_time * (1 - self.min_gain):
            self.best_time, improved = t, True
        self.since = 0 if improved else self.since + 1
        return self.since >= self.patience

    def reset(self) -> None:
        self.best_success, self.best_error, self.best_time, self.since = -1.0, float("inf"), float("inf"), 0


def replay(plateau: Plateau, history: list[dict]) -> bool:
    """`plateau` fed every prefix of `history` (a stage's metrics lines) in turn: its state
    after them, as the run that logged them had it. Returns its last answer."""
    answer = False
    for i in range(1, len(history) + 1):
        seen = history[:i]
        answer = plateau.update([h["success_rate"] for h in seen], [h.get("precision_cm", math.nan) for h in seen],
                                [h.get("time_s", math.nan) for h in seen])
    return answer


@dataclass
class Course:
    """Where a run stands on its stages, and what comes next. Fed each scored metrics line
    (`observe`), it says whether the line's policy is the best yet on the last stage (the one to
    keep: smoothed training success, then touchdown error) and whether the run moves to the next
    stage, drops its learning rate to a third, or ends (on the last stage, once it has met the
    gate and then stopped improving). Built from a run's `history` of metrics
    lines, so a resumed run decides exactly as the uninterrupted one would have.

    Counts are in updates; a learner scored only every `every` updates (rejax's, at its
    evaluations) has them divided by `every` (rounded up; a window of at least one)."""

    stages: int
    gate: float
    window: int
    patience: int
    lr_drops: int
    every: int = 1
    history: list = field(default_factory=list)
    index: int = 0
    lr_scale: float = 1.0
    best: tuple | None = None
    finished: str | None = None

    def __post_init__(self) -> None:
        self.history = [h for h in self.history if "success_rate" in h]
        self.index = min(self.index, self.stages - 1)
        self._restart()

    def _n(self, updates: int) -> int:
        return math.ceil(updates / self.every)

    @property
    def _window(self) -> int:
        return max(1, self._n(self.window))

    @property
    def last(self) -> bool:
        return self.index == self.stages - 1

    def _lines(self) -> list[dict]:
        """This stage's lines (on the last stage, those at the current learning rate)."""
        return [h for h in self.history if h.get("stage", 0) == self.index
                and (not self.last or h.get("lr_scale", 1.0) == self.lr_scale)]

    def _of_stage(self, key: str) -> list[float]:
        return [h.get(key, math.nan) for h in self.history if h.get("stage", 0) == self.index]

    def _restart(self) -> None:
        """The stage's plateau tracker and first gate, as the run had them after its lines."""
        self.plateau = Plateau(self._n(self.patience if self.last else STAGE_PATIENCE), self._window)
        replay(self.plateau, self._lines())
        success = self._of_stage("success_rate")
        self.gate_at = next((i for i in range(1, len(success) + 1)
                             if gate_met(success[:i], self.gate, self._window)), None)

    def score(self) -> tuple[float, float]:
        return (round(smoothed(self._of_stage("success_rate"), self._window), 2),
                -landed_mean(self._of_stage("precision_cm"), self._window))

    def observe(self, line: dict) -> tuple[bool, str]:
        """(keep, event): keep — the policy of this line is the best so far on the last stage (a
        tie: the later, more trained); event — "advance", "drop", "finish" or ""."""
        self.history.append(line)
        keep = False
        if self.last and (self.best is None or self.score() >= self.best):
            self.best, keep = self.score(), True
        flat = self.plateau.update(*([h.get(k, math.nan) for h in self._lines()]
                                     for k in ("success_rate", "precision_cm", "time_s")))
        success = self._of_stage("success_rate")
        met = gate_met(success, self.gate, self._window)
        self.gate_at = self.gate_at or (len(success) if met else None)
        if not self.last:
            settled = met and (flat or len(success) - self.gate_at >= self._n(STAGE_SETTLE))
            stuck = (not met and smoothed(success, self._window) >= STALL_FLOOR * self.gate
                     and stalled(success, self._window, self._n(STAGE_SETTLE)))
            if settled or stuck:
                self.index += 1
                self._restart()
                return keep, "advance"
        elif self.patience and flat and self.gate_at is not None:
            # Before the gate a lower learning rate only stalls a policy still finding its way.
            if round(-math.log(self.lr_scale, 3)) < self.lr_drops:
                self.lr_scale /= 3
                self.plateau.reset()
                return keep, "drop"
            self.finished = "plateau"
            return keep, "finish"
        return keep, ""
