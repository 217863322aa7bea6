"""Policies: anything that maps local observations to velocity commands.

A policy is a pure function ``act(key, obs) -> action`` over a batch: obs (B, N, obs_size),
action (B, N, 3) in m/s. `resolve` builds one from its command-line name.
"""

from __future__ import annotations

from typing import Callable

import jax
from jax import Array

from safeswarm.env.landing_env import LandingEnv
from safeswarm.errors import SafeSwarmError
from safeswarm.policies.apf import apf_action

Policy = Callable[[Array, Array], Array]
NAMES = ("apf", "random", "hover")


def resolve(name: str, env: LandingEnv) -> Policy:
    sc = env.scenario
    if name == "apf":
        return lambda key, obs: apf_action(obs, env.layout, sc.drones.radius, sc.max_speed)
    if name == "random":
        return lambda key, obs: jax.random.uniform(key, obs.shape[:-1] + (3,), minval=-sc.max_speed,
                                                   maxval=sc.max_speed)
    if name == "hover":
        return lambda key, obs: 0.0 * obs[..., :3]
    from pathlib import Path

    from safeswarm.policies.pretrained import PREFIX, policy_folder

    if name.startswith(PREFIX) or "/" in name or Path(name).is_dir():
        from safeswarm.policies.learned import load_policy

        return load_policy(policy_folder(name), env)
    raise SafeSwarmError(f"--policy {name!r}: unknown policy; known: {', '.join(NAMES)}, pretrained:NAME, or a run folder")
