"""A trained policy from its run folder (`policy.json` and the arrays it names), as a plain function.

Deterministic: the actor's mean velocity, squashed to the speed limit (tanh; a policy whose
metadata says `squash: clip` — rejax's PPO — is clipped to it instead), relative to the drone's
pad where its metadata says `action_frame: pad` (policies from before it have none: world). The
file is checked against the environment it is asked to fly: a policy trained for another observation layout is
refused with one line, not run on the wrong inputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp

from safeswarm.env.landing_env import LandingEnv
from safeswarm.env.observation import frame_of, in_frame, velocity_command
from safeswarm.errors import SafeSwarmError
from safeswarm.policies import checkpoint
from safeswarm.policies.networks import (
    ACTION_FRAMES,
    ACTOR_INPUT,
    ACTORS,
    EMBED,
    Actor,
    actor_input,
    actor_input_size,
    attention_pool,
    groups,
    shared_row_stats,
    shared_rows,
)
from safeswarm.policies.normalize import RunningStats
from safeswarm.safety.barriers import N_GAINS
from safeswarm.scenario.spec import MAX_SPEED_LIMIT

SQUASH = ("tanh", "clip")


def action_frame(meta: dict) -> str:
    return meta.get("action_frame", "world")  # policies from before the frame was recorded


def actor_kind(meta: dict) -> str:
    return meta.get("actor", "mlp")  # policies from before the attention actor


def frame(meta: dict) -> tuple[float, float]:
    return frame_of(action_frame(meta))


def read_policy(folder: str | Path, env: LandingEnv) -> tuple[dict, dict]:
    """The actor parameters and observation normaliser of a policy folder, and its metadata,
    checked against the environment it is for."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SafeSwarmError(f"--policy {folder}: no such run folder (or name a built-in: apf, random, hover)")
    meta = checkpoint.read_meta(folder, "policy")
    check_meta(folder, meta)
    if meta.get("obs_size") != env.obs_size:
        raise SafeSwarmError(f"--policy {folder}: trained on observations of size {meta.get('obs_size')} "
                             f"(k_obstacles {meta.get('k_obstacles')}, k_drones {meta.get('k_drones')}); "
                             f"scenario {env.scenario.name} gives {env.obs_size}")
    if meta.get("squash", "tanh") not in SQUASH:
        raise SafeSwarmError(f"--policy {folder}: unknown output squash {meta.get('squash')!r}")
    if action_frame(meta) not in ACTION_FRAMES:
        raise SafeSwarmError(f"--policy {folder}: unknown action frame {action_frame(meta)!r}")
    if meta.get("actor_input") != ACTOR_INPUT:
        raise SafeSwarmError(f"--policy {folder}: its actor reads {meta.get('actor_input', 'an older input')!r}, "
                             f"this version feeds {ACTOR_INPUT!r}; retrain it")
    if actor_kind(meta) == "attention" and meta.get("k_obstacles") != env.scenario.sensing.k_obstacles:
        raise SafeSwarmError(f"--policy {folder}: its attention actor reads {meta.get('k_obstacles')} solids; "
                             f"scenario {env.scenario.name} senses {env.scenario.sensing.k_obstacles}")
    # Shapes only: building the template's arrays would compile a few hundred tiny programs.
    like = jax.eval_shape(lambda: {
        "actor": LearnedActor.of(meta).network().init(jax.random.key(0), jnp.zeros((1, actor_input_size(env.obs_size)))),
        "obs_stats": RunningStats.create(env.obs_size)})
    tree, _ = checkpoint.load(folder, "policy", like)
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree)):
        raise SafeSwarmError(f"--policy {folder}: its arrays hold NaN or infinite values (a diverged run?)")
    return tree, meta


def check_meta(folder: Path, meta: dict) -> None:
    """The fields a policy's actor is built from, of the types it needs."""
    import math

    def bad(field: str, wanted: str):
        raise SafeSwarmError(f"--policy {folder}: policy.json {field}: expected {wanted}, got {meta.get(field)!r}")

    hidden = meta.get("hidden")
    if not (isinstance(hidden, list) and hidden and all(type(h) is int and h > 0 for h in hidden)):
        bad("hidden", "a list of positive whole numbers")
    speed = meta.get("max_speed")
    if type(speed) not in (int, float) or not math.isfinite(speed) or speed <= 0:
        bad("max_speed", "a finite number > 0")
    if type(meta.get("barriernet")) is not bool:
        bad("barriernet", "true or false")
    if type(meta.get("obs_size")) is not int:
        bad("obs_size", "a whole number")
    if speed > MAX_SPEED_LIMIT:
        bad("max_speed", f"at most {MAX_SPEED_LIMIT} m/s")
    for field in ("k_obstacles", "k_drones"):  # recorded with the policy; checked if there
        if field in meta and not (type(meta[field]) is int and meta[field] >= 1):
            bad(field, "a whole number >= 1")
    for field in ("algo", "scenario", "actor_input", "kind"):
        if field in meta and not (isinstance(meta[field], str) and meta[field].isprintable()):
            bad(field, "a name")
    if meta.get("kind", "policy") != "policy":
        bad("kind", '"policy"')
    if actor_kind(meta) not in ACTORS:
        bad("actor", " or ".join(ACTORS))
    if actor_kind(meta) == "attention" and "k_obstacles" not in meta:
        bad("k_obstacles", "a whole number >= 1 (an attention actor's groups)")


@dataclass(frozen=True)
class LearnedActor:
    """What a trained actor of one architecture computes: its deterministic velocity, the mean
    squashed to the speed limit. Whether the squash is tanh or a clip (rejax's PPO), and the
    action's frame, are parameters, not part of the program, so actors of every kind share a
    compiled program."""

    hidden: tuple[int, ...]
    barriernet: bool
    max_speed: float
    encoder: str = "mlp"
    k_obstacles: int = 0

    @classmethod
    def of(cls, meta: dict) -> "LearnedActor":
        attention = actor_kind(meta) == "attention"
        return cls(tuple(meta["hidden"]), bool(meta["barriernet"]), float(meta["max_speed"]),
                   actor_kind(meta), int(meta["k_obstacles"]) if attention else 0)

    @property
    def shared_rows(self) -> int | None:
        return shared_rows(self.encoder, self.k_obstacles)

    def network(self) -> Actor:
        return Actor(self.hidden, extra=N_GAINS if self.barriernet else 0, encoder=self.encoder,
                     k_obstacles=self.k_obstacles)

    def __call__(self, params: dict, key, obs):
        x = in_frame(jnp, obs, params["frame"])
        mean, _, logits = self.network().apply(params["actor"], actor_input(params["obs_stats"], x, self.shared_rows))
        scale = self.max_speed
        v = jnp.where(params["clip"], jnp.clip(mean, -scale, scale), scale * jnp.tanh(mean))
        command = velocity_command(jnp, v, obs, params["frame"], scale)
        # A BarrierNet actor's gain logits ride behind the velocity (`policies.command_and_gains`).
        return jnp.concatenate([command, logits], -1) if self.barriernet else command


def learned_policy(meta: dict, tree: dict):
    """The policy `tree` ({"actor", "obs_stats"}) that `meta` describes (hidden sizes,
    BarrierNet, speed limit, squash, action frame), as a program and its parameters: the tree
    may change (a learner's) without recompiling what flies it."""
    from safeswarm.policies import Bound

    return Bound(LearnedActor.of(meta), {**tree, "clip": jnp.asarray(meta.get("squash", "tanh") == "clip"),
                                         "frame": jnp.asarray(frame(meta))})


def load_policy(folder: str | Path, env: LandingEnv):
    tree, meta = read_policy(folder, env)
    return learned_policy(meta, tree)


def numpy_policy(folder: str | Path, env: LandingEnv):
    """The same policy as plain numpy: act(obs (N, obs_size)) -> velocity (N, 3), or with
    BarrierNet (N, 3 + its gain logits) as the JAX form. For engines and ground stations that do
    not run JAX programs."""
    import numpy as np

    from safeswarm.env.observation import FINE, SOLID, ObsLayout

    tree, meta = read_policy(folder, env)
    dense = lambda p: (np.asarray(p["kernel"], np.float64), np.asarray(p["bias"], np.float64))
    mlp = tree["actor"]["params"]["MLP_0"]
    layers = [dense(mlp[f"Dense_{i}"]) for i in range(len(mlp))]
    stats = tree["obs_stats"]
    mean, var = np.asarray(stats.mean, np.float64), np.asarray(stats.var, np.float64)
    attention = actor_kind(meta) == "attention"
    if attention:
        k_obstacles = int(meta["k_obstacles"])
        mean, var = shared_row_stats(np, mean, var, mean.shape[0], k_obstacles)
        enc = tree["actor"]["params"]["NeighbourAttention_0"]
        own_layer = dense(enc["Dense_0"])
        group_layers = [(dense(enc[f"Dense_{1 + 2 * g}"]), dense(enc[f"Dense_{2 + 2 * g}"])) for g in range(2)]
    std = np.sqrt(var + 1e-8)

    def encode(x):
        """`networks.NeighbourAttention` in numpy."""
        size = x.shape[-1] - 3
        e_own = np.tanh(np.concatenate([x[..., :ObsLayout.own], x[..., size:]], -1) @ own_layer[0] + own_layer[1])
        parts = [e_own]
        for (start, k), ((w_h, b_h), (w_s, b_s)) in zip(groups(size, k_obstacles), group_layers):
            rows = x[..., start:start + SOLID * k].reshape(x.shape[:-1] + (k, SOLID))
            pair = np.concatenate([rows, np.broadcast_to(e_own[..., None, :], rows.shape[:-1] + (EMBED,))], -1)
            h = np.tanh(pair @ w_h + b_h)
            parts.append(attention_pool(np, (h @ w_s + b_s)[..., 0], rows[..., -1] > 0.5, h))
        return np.concatenate(parts, -1)
    scale = float(meta["max_speed"])
    gains = bool(meta["barriernet"])
    clip = meta.get("squash", "tanh") == "clip"
    seen_frame = frame(meta)

    def act(obs):
        obs = np.asarray(obs, np.float64)
        seen = in_frame(np, obs, seen_frame)
        x = np.concatenate([np.clip((seen - mean) / std, -10.0, 10.0), np.tanh(seen[..., ObsLayout.pad] / FINE)], -1)
        if attention:
            x = encode(x)
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i < len(layers) - 1:
                x = np.tanh(x)
        v = np.clip(x[..., :3], -scale, scale) if clip else scale * np.tanh(x[..., :3])
        command = velocity_command(np, v, obs, seen_frame, scale)
        return np.concatenate([command, x[..., 3:]], -1) if gains else command

    return act
