"""Typed training configuration (what `safeswarm train` resolves and stores in the run folder)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from safeswarm.errors import SafeSwarmError

ALGOS = ("mappo", "ippo", "marlander", "ppo", "td3")
SINGLE_AGENT = ("ppo", "td3")
"""rejax's single-agent learners (`train.baselines`); the others are MAPPO's (`train.mappo`)."""
ALGO_DEFAULTS = {"td3": {"worlds": 64, "rollout": 64, "epochs": 64},
                 "marlander": {"critic": "specific", "noise_correlation": 0.9, "time_limit": "end"}}
"""Where a learner's own defaults differ from `TrainConfig`'s. TD3 (rejax's `num_epochs`: gradient
steps per batch of `worlds` transitions) at one gradient step per transition: at the shared
defaults (1,024 worlds, 4 steps per 1,024 transitions) it landed nothing in 930 updates and
15 M environment steps on `obstacles`' solo stage. MARLander-style MARL (no safety layer) with
the agent-specific critic, exploration noise correlated over about ten steps and the time limit
as the episode's end: the only setting tried whose success among obstacles kept rising instead
of sliding; its agent-id critic could not tell which drones would crash (docs/learning.md)."""
CRITICS = ("agent", "world", "specific")
TIME_LIMITS = ("bootstrap", "end")
MAX_WIDTH = 4096
"""Widest hidden layer taken: a typo's billion-unit layer is refused, not allocated."""
MARLANDER_MAX_SPEED = 3.0
"""m/s: MARLander's swarm flies at up to 3 m/s, with no safety layer between policy and drone."""


@dataclass(frozen=True)
class TrainConfig:
    algo: str = "mappo"
    """mappo: centralised critic on the global state; ippo: each drone's critic on its own
    observation; marlander: MAPPO as MARLander flies it (no safety layer, up to 3 m/s:
    `train_variant`); ppo, td3: rejax's single-agent learners on a one-drone scenario (`train.baselines`)."""
    critic: str = "agent"
    """mappo and marlander: agent — the critic reads the global state with the drone's one-hot
    id, one pass per drone (MAPPO's agent-specific state); world — one pass per world on the
    global state with one value out per drone (a quarter of the critic's work with 4 drones).
    Minibatches then hold whole world-steps, every drone of each. specific — the global state with
    the drone's own observation beside it (Yu et al.'s agent-specific state, MAPPO 2022), so the
    critic reads the drone's neighbours relative to it, as its actor does."""
    worlds: int = 1024
    """Environments stepped at once."""
    rollout: int = 16
    """Policy steps per world between updates."""
    updates: int = 2000
    """The budget: rollout + update iterations in all, over every curriculum stage. A run
    usually ends earlier, once its last stage stops improving (`patience`)."""
    epochs: int = 4
    minibatches: int = 4
    lr: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy: float = 0.0
    """Weight of the entropy bonus in the PPO loss: MAPPO's is the entropy of the squashed action
    (`policies.networks.squashed_entropy`); rejax's PPO uses its own."""
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (128, 128)
    actor: str = "mlp"
    """mlp: the actor reads its observation as one vector; attention: its neighbours as sets,
    pooled by attention (`policies.networks.NeighbourAttention`) — the same whatever their
    order. MAPPO, IPPO and marlander; stored with the policy."""
    init_log_std: float = -0.5
    noise_correlation: float = 0.0
    """mappo, ippo and marlander: correlation from one policy step to the next of the actor's
    exploration noise, an AR(1) process of unit variance (0: white noise, as PPO has it; 0.9: a
    deviation lasts about ten steps). Log-probabilities are the Gaussian's as ever, as gSDE's
    correlated exploration is used with PPO (Raffin et al., 2022)."""
    action_frame: str = "pad"
    """pad: the actor's velocity is relative to its pad's (the drone is sent pad velocity +
    action), so it keeps up with a moving pad without having to learn to; world: the action is
    the velocity. The same on static pads. heading: the pad's frame, turned so that +x points
    at the pad (`env.observation.in_frame`). Stored with the policy (`env.observation.velocity_command`)."""
    time_limit: str = "bootstrap"
    """What the episode's time limit is to the learner (MAPPO's): bootstrap — a cut-off, the
    return goes on from the value of the state it was cut off in; end — the end of the episode,
    nothing follows (as rejax's learners treat it). Without a safety layer, bootstrapping makes
    hovering by the pad (paid r_encourage every step, for ever) worth more than a risky approach
    (docs/learning.md)."""
    correction_penalty: float = 1.0
    """Weight of −‖u_safe − u_nominal‖² in the reward: the policy learns not to lean on the filter.
    MAPPO, IPPO and marlander only: rejax's PPO and TD3 learn from the environment's reward as it
    is (their shipped policies were trained so)."""
    barriernet: bool = False
    """The actor also emits the safety filter's class-K gains (BarrierNet)."""
    checkpoint_every: int = 10
    """Updates between checkpoints."""
    devices: int = 1
    """XLA host devices sharing the worlds (data parallel; 2 uses both cores of a 2-core CPU)."""
    seed: int = 0
    curriculum: bool = True
    """Success-gated stages from a solo flight near the pad to the scenario (`train.curriculum`);
    off: the scenario from the first update."""
    gate: float = 0.9
    """Training success rate, averaged over `gate_window` updates, that moves to the next stage."""
    gate_window: int = 5
    patience: int = 40
    """Updates of the last stage without a new best training success or touchdown error before
    the learning rate drops to a third (`lr_drops` times) and then the run ends; 0: run the
    whole budget."""
    lr_drops: int = 3
    init_actor: str = ""
    """A policy folder (a run, or a shipped policy's) whose actor and observation normaliser this
    run starts from — a curriculum: learn `single`, then start `static` from it. The critic
    starts fresh. Empty: a fresh actor."""

    def validate(self) -> "TrainConfig":
        if self.algo not in ALGOS:
            raise SafeSwarmError(f"algo: unknown {self.algo!r}; known: {', '.join(ALGOS)}")
        for f in ("worlds", "rollout", "updates", "epochs", "minibatches", "checkpoint_every", "devices"):
            if getattr(self, f) < 1:
                raise SafeSwarmError(f"{f}: must be >= 1 (got {getattr(self, f)})")
        if self.worlds % self.devices:
            raise SafeSwarmError(f"devices: must divide worlds ({self.worlds})")
        if (self.worlds // self.devices * self.rollout) % self.minibatches:
            raise SafeSwarmError(f"minibatches: must divide worlds / devices x rollout "
                                 f"({self.worlds // self.devices * self.rollout})")
        if not 0 < self.gate <= 1:
            raise SafeSwarmError(f"gate: must be in (0, 1] (got {self.gate})")
        if self.gate_window < 1:
            raise SafeSwarmError(f"gate_window: must be >= 1 (got {self.gate_window})")
        for f in ("patience", "lr_drops"):
            if getattr(self, f) < 0:
                raise SafeSwarmError(f"{f}: must be >= 0 (got {getattr(self, f)})")
        if not self.entropy >= 0:
            raise SafeSwarmError(f"entropy: must be >= 0 (got {self.entropy})")
        for f in ("lr", "clip", "max_grad_norm"):
            if not getattr(self, f) > 0:
                raise SafeSwarmError(f"{f}: must be > 0 (got {getattr(self, f)})")
        if not 0 < self.gamma <= 1:
            raise SafeSwarmError(f"discount (gamma): must be in (0, 1] (got {self.gamma})")
        if not 0 <= self.noise_correlation < 1:
            raise SafeSwarmError(f"noise_correlation: must be in [0, 1) (got {self.noise_correlation})")
        if self.noise_correlation and self.algo in SINGLE_AGENT:
            raise SafeSwarmError(f"noise_correlation: MAPPO's; rejax's --algo {self.algo} draws its own noise")
        if not 0 <= self.gae_lambda <= 1:
            raise SafeSwarmError(f"gae_lambda: must be in [0, 1] (got {self.gae_lambda})")
        if self.critic not in CRITICS:
            raise SafeSwarmError(f"critic: unknown {self.critic!r}; known: {', '.join(CRITICS)}")
        if self.critic != "agent" and self.algo not in ("mappo", "marlander"):
            raise SafeSwarmError(f"critic: {self.critic!r} is a centralised critic; --algo {self.algo} has none")
        if self.time_limit not in TIME_LIMITS:
            raise SafeSwarmError(f"time_limit: {self.time_limit!r}; known: {', '.join(TIME_LIMITS)}")
        from safeswarm.policies.networks import ACTION_FRAMES  # the policy file's own list; JAX only when checked

        if self.action_frame not in ACTION_FRAMES:
            raise SafeSwarmError(f"action_frame: {self.action_frame!r}; known: {', '.join(ACTION_FRAMES)}")
        from safeswarm.policies.networks import ACTORS

        if self.actor not in ACTORS:
            raise SafeSwarmError(f"actor: {self.actor!r}; known: {', '.join(ACTORS)}")
        if self.actor != "mlp" and self.algo in SINGLE_AGENT:
            raise SafeSwarmError(f"actor: {self.actor!r} is MAPPO's; rejax's --algo {self.algo} has an MLP actor")
        if not self.hidden or min(self.hidden) < 1 or max(self.hidden) > MAX_WIDTH:
            raise SafeSwarmError(f"hidden: layer sizes must be in 1..{MAX_WIDTH} (got {list(self.hidden)})")
        if self.algo == "td3" and self.gae_lambda != TrainConfig.gae_lambda:
            raise SafeSwarmError("gae_lambda: an advantage estimate of policy-gradient learners; --algo td3 has none")
        if self.algo == "td3" and tuple(self.hidden) != TrainConfig.hidden:
            raise SafeSwarmError(f"hidden: rejax's TD3 fixes its networks at 64 x 64 (got {list(self.hidden)})")
        return self

    @property
    def frame(self) -> tuple[float, float]:
        """(pad, heading) of the actor's frame (`env.observation.in_frame`)."""
        from safeswarm.env.observation import frame_of

        return frame_of(self.action_frame)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        for k in d:
            if k not in known:
                raise SafeSwarmError(f"train config: unknown field {k!r}")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d).validate()


def train_variant(sc, algo: str, safety: str | None):
    """The scenario and safety layer ("cbf" | "none") a run of `algo` trains on: `safety` None
    is the algorithm's default. MARLander-style MARL has no safety layer and its own speed limit;
    asking it for the barrier is refused rather than silently ignored."""
    from dataclasses import replace

    if algo != "marlander":
        return sc, safety or "cbf"
    if safety == "cbf":
        raise SafeSwarmError("--algo marlander: MARLander-style MARL has no safety layer; "
                             "use --safety none (or leave --safety out)")
    return replace(sc, max_speed=MARLANDER_MAX_SPEED).validate(), "none"
