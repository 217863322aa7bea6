"""What the sparse filter's skip rules buy: the rollout of a trained policy on `static` (1,024
worlds, the safety filter on) with the filter's QP solved as shipped, against the rule before —
solve every drone whose nominal command leaves the box or breaks a barrier row, in one full
pass — timed in turns in one process.

    python bench/filter_skip.py [--policy pretrained:static] [--repeats 3] [--seconds 10]

As shipped: a command that the box's clip brings within every barrier row is that clip (the
optimum over the box alone, inside the smaller feasible set), drones that no longer fly are not
solved, and the rest are solved first over the active sets with at most one barrier row, in
full only where that finds no KKT point. A fresh policy's hovering drones leave the filter
idle either way; a trained one's drones descend onto the landing floor and brush obstacles.
"""

from __future__ import annotations

import argparse
import sys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default="pretrained:static", help="the actor flown (pretrained:NAME or a run folder)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    if args.repeats < 1 or args.seconds <= 0:
        ap.error("--repeats must be >= 1 and --seconds > 0")
    from safeswarm.errors import SafeSwarmError

    try:
        run(args)
    except SafeSwarmError as err:  # one line and status 2, as the CLI answers bad input
        print(f"filter_skip.py: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run(args) -> None:
    from safeswarm.runtime import configure_jax

    configure_jax(1)
    from safeswarm.policies.pretrained import policy_folder
    from safeswarm.train.config import TrainConfig
    from safeswarm.train.folder import check_init_actor

    folder = policy_folder(args.policy, "--policy")
    cfg = TrainConfig(worlds=1024, critic="world", init_actor=str(folder)).validate()
    check_init_actor(cfg)

    import jax
    import jax.numpy as jnp

    import safeswarm.safety.filter as filt
    from safeswarm.bench.timing import StepTimer, ab_lines, in_turns
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.safety import qp
    from safeswarm.safety.barriers import SafetyConfig
    from safeswarm.scenario.builtins import BUILTINS
    from safeswarm.train.mappo import MAPPO
    from safeswarm.train.run import start_actor_from

    def before(xp, u_nom, a, b, valid, lo, hi, brake=None, yielding=None, skip=None, capacity=0.09, tol=1e-6,
               dual_tol=1e-5, slack_weight=1e4, newton_iters=16):
        args_t = qp._layout(xp, u_nom, a, b, valid, lo, hi, brake, yielding)
        u0, a_t, b_t, live_t, lo_t, hi_t = args_t[:6]
        margin = xp.where(live_t, qp._dot(a_t, u0) - b_t, 0.0)
        need = ~(xp.all((u0 >= lo_t) & (u0 <= hi_t), axis=0) & xp.all(margin >= 0.0, axis=0))
        rest = (tol, dual_tol, slack_weight, newton_iters)
        full = lambda sub: (qp._core(xp, *[None if x is None else sub(x) for x in args_t], *rest), None)  # noqa: E731
        n = u0.shape[-1]
        carry, _ = qp._gathered(xp, need, capacity, full, (u0, xp.zeros((n,), bool), xp.zeros((n,), u0.dtype)))
        return qp._result(xp, *carry, u_nom)

    sc = BUILTINS["static"]()
    shipped = filt.solve_sparse
    timers, outs = {}, {}
    try:
        for name, solver in (("as shipped", shipped), ("before", before)):
            filt.solve_sparse = solver  # read when the rollout is traced, just below
            env = LandingEnv(sc, cfg.worlds, SafetyConfig(), final_obs=True)
            algo = MAPPO(env, cfg)
            rs = algo.init(jax.random.key(cfg.seed))
            lr = start_actor_from(folder, rs.learner, env, cfg)
            rollout = jax.jit(lambda lr, s, o, k, a=algo: (a.rollout(lr, s, o, k), jax.random.split(k)[0]))

            def roll(lr, s, o, k, rollout=rollout):
                ((s, o, _), _), k = rollout(lr, s, o, k)
                return lr, s, o, k

            outs[name] = rollout(lr, rs.env_state, rs.obs, rs.key)[0][1]["reward"]
            timers[name] = StepTimer(roll, (lr, rs.env_state, rs.obs, rs.key), thread=True)
    finally:
        filt.solve_sparse = shipped
    times = in_turns(timers, {name: args.seconds for name in timers}, args.repeats)
    n = cfg.worlds * cfg.rollout * sc.n_drones
    gap = float(jnp.max(jnp.abs(outs["as shipped"] - outs["before"])))
    print(f"one rollout ({cfg.rollout} steps x {cfg.worlds} worlds), static, actor {args.policy}, filter on, "
          f"1 device; largest reward difference between the two in the first rollout: {gap:.1e}")
    print("\n".join(ab_lines(times, n, "as shipped", "before")))


if __name__ == "__main__":
    main()
