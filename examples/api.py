"""SafeSwarm from Python: a scenario, the batched environment, a shipped policy, the evaluator.

    python examples/api.py [--episodes 20]

Builds the `static` scenario with four worlds, flies SafeSwarm's shipped policy through the
safety filter step by step for a few seconds (printing each drone's distance to its pad), then
evaluates it on held-out episodes, as `safeswarm eval` does.
"""

from __future__ import annotations

import argparse

from safeswarm.runtime import configure_jax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    configure_jax()  # the persistent compilation cache (and crazyflow before scipy)

    import jax
    import numpy as np

    from safeswarm.env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.evaluation.summary import format_table, summarize
    from safeswarm.policies import resolve
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    scenario = load("static")  # or load("my-scenario.yaml")
    env = LandingEnv(scenario, n_worlds=4, safety=SafetyConfig())
    policy = resolve("pretrained:static", env)  # a run folder, "apf", "hover" or "random" work too

    # Step by step: observations are per drone (worlds, drones, features); actions are velocity
    # commands (worlds, drones, 3) in m/s, which the safety filter corrects before the drones fly.
    state, obs = env.reset(jax.random.key(0))
    key = jax.random.key(1)
    for step in range(3 * scenario.policy_hz):
        key, sub = jax.random.split(key)
        action = policy(sub, obs.local)
        state, obs, reward, done, info = env.step_once(state, action)
        if step % scenario.policy_hz == 0:
            to_pad = np.linalg.norm(np.asarray(env.world.drone_pos(state)[0] - state.pad_pos[0]), axis=-1)
            print(f"t = {step / scenario.policy_hz:.0f} s, world 0: distance to pad "
                  f"{np.array2string(to_pad, precision=2)} m, reward {np.array2string(np.asarray(reward[0]), precision=3)}")

    # Whole episodes, as `safeswarm eval` flies them (seed 0: held out from training).
    metrics = run_episodes(env, policy, args.episodes, seed=0, progress=False)
    print(format_table(summarize(metrics)))


if __name__ == "__main__":
    main()
