"""`safeswarm deploy`: fly (or rehearse) a policy on Crazyflies under motion capture."""

from __future__ import annotations

import argparse
import json

from safeswarm.cli.common import _out_folder, _positive_int, _positive_number, _seed
from safeswarm.errors import SafeSwarmError

ABOUT = dict(
    help="fly a policy on Crazyflies tracked by motion capture (or rehearse it: --sim)",
    description="The ground station: checks the swarm file, the policy, the mocap server and "
                "every drone before arming; takes off, streams the policy's filtered velocity "
                "setpoints and the mocap poses, lands each drone on its pad; interlocks land or "
                "stop drones on stale mocap, geofence exit, low battery, estimate/mocap "
                "disagreement, loop overrun, link loss or the operator's key (type e + Enter).",
)
"""The command's line in `safeswarm --help` and the opening of its own."""


def cmd_deploy(args: argparse.Namespace) -> int:
    from safeswarm.deploy.run import deploy

    if args.backend != "jax" and not args.sim:
        raise SafeSwarmError(f"--backend {args.backend}: only for a rehearsal (--sim); real drones fly in the real world")
    if args.episodes is not None:
        return _episodes(args)
    extra = [flag for flag, on in (("--scenario", args.scenario is not None), ("--seed", args.seed != 0),
                                   ("--json", args.json is not None)) if on]
    if extra:
        raise SafeSwarmError(f"{', '.join(extra)}: only with --sim --episodes N (a flight's layout is its swarm file's)")
    args.clock = args.clock or "wall"
    if args.swarm is None:
        raise SafeSwarmError("--swarm: required (the swarm file), unless --sim --episodes N rehearses the "
                             "evaluator's episodes of --scenario")
    if args.sim_link != "direct" and not args.sim:
        raise SafeSwarmError(f"--sim-link {args.sim_link}: only for a rehearsal (--sim); real drones are "
                             "always reached through cflib")
    from safeswarm.deploy.faults import check_faults, parse_fault
    from safeswarm.deploy.run import check_station_policy
    from safeswarm.deploy.swarm import load_swarm

    check_station_policy(args.policy)  # before the simulator is built: seconds, not a compile

    faults = [parse_fault(text) for text in args.fault]
    if args.campaign and not (args.sim and args.sim_link == "direct"):
        raise SafeSwarmError("--campaign: only in a rehearsal with direct links (--sim, --sim-link direct)")
    if faults:
        check_faults(faults, len(load_swarm(args.swarm).drones), args.sim, args.sim_link)
    if args.campaign and faults:
        raise SafeSwarmError("--campaign flies its own faults: give no --fault with it")
    out = _out_folder(args.out, make=False)  # the flight log makes it: a refused flight leaves none
    if args.campaign:
        return _campaign(args, out)
    folder, station, _ = deploy(args.swarm, args.policy, args.sim, args.duration, out, sim_link=args.sim_link,
                                clock=args.clock, faults=faults, drones=_drones(args.backend))
    summary = json.loads((folder / "flight.json").read_text())
    how = f"simulated rehearsal, {'cflib over udp:// to simulated Crazyflies' if args.sim_link == 'crtp' else 'direct'}"
    how += ", simulated clock" if args.clock == "sim" else ""
    print(f"flight log: {folder} ({how if args.sim else 'real flight'})")
    num = lambda v, fmt: "–" if v is None else format(v, fmt)  # noqa: E731  (NaN is written as null)
    for i, d in enumerate(summary["drones"]):
        sp = summary.get("setpoints", [{}] * len(summary["drones"]))[i]
        print(f"  drone {i}: {d['mode']:<8} landing error {num(d['landing_error_cm'], '.2f')} cm at "
              f"{num(d['touchdown_s'], '.2f')} s; setpoints {num(sp.get('rate_hz'), '.1f')} Hz, "
              f"jitter p99 {num(sp.get('jitter_p99_ms'), '.1f')} ms")
    for e in summary["events"]:
        print(f"  {e['t']:7.2f} s  drone {e['drone']}: {e['action']} ({e['cause']})")
    return 0


def _campaign(args: argparse.Namespace, out) -> int:
    from safeswarm.deploy.campaign import run_campaign, table
    from safeswarm.deploy.swarm import load_swarm
    from safeswarm.files import json_safe, write_text_atomic

    load_swarm(args.swarm)  # a bad swarm file is refused before the first flight
    from tqdm import tqdm

    bar = tqdm(desc="fault campaign", unit="flight", leave=False)

    def progress(done, total, row):
        bar.total = total
        bar.set_postfix_str(row["fault"])
        bar.update(1)

    rows = run_campaign(args.swarm, args.policy, out, args.duration, progress=progress)
    bar.close()
    text = table(rows)
    write_text_atomic(out / "campaign.json", json.dumps(json_safe({"swarm": str(args.swarm), "policy": args.policy,
                                                                   "duration_s": args.duration, "rows": rows}), indent=2) + "\n")
    write_text_atomic(out / "campaign.md", text + "\n")
    print(text)
    bad = [r["fault"] for r in rows if r.get("airborne_at_end") or not r["log_readable"]]
    print(f"{len(rows)} flights, logs in {out}; " + (f"NOT SAFE: {', '.join(bad)}" if bad else
                                                       "every flight ended with every drone down or stopped, every log whole"))
    return 0


def _drones(backend: str):
    """What makes the rehearsal's simulated drones for a scenario (`deploy.physics`); None: the
    JAX world, the default."""
    if backend == "pybullet":
        from safeswarm.pybullet.drones import PybulletDrones

        return PybulletDrones
    return None


def _episodes(args: argparse.Namespace) -> int:
    """The station over the evaluator's episodes, and the evaluator on the same ones beside it."""
    from safeswarm.cli.common import _as_flown
    from safeswarm.deploy.episodes import check_rehearsable
    from safeswarm.evaluation.summary import format_table, paired_differences, paired_line, paired_tests, per_episode, summarize
    from safeswarm.files import json_safe
    from safeswarm.policies import kind_of
    from safeswarm.scenario import load
    from safeswarm.world.layout import check_feasible

    if not args.sim:
        raise SafeSwarmError("--episodes: only in a rehearsal (--sim); real drones fly the swarm file's layout")
    given = [flag for flag, on in (("--swarm", args.swarm is not None), ("--fault", bool(args.fault)),
                                   ("--campaign", args.campaign), ("--sim-link crtp", args.sim_link != "direct"),
                                   ("--clock wall", args.clock == "wall")) if on]
    if given:
        raise SafeSwarmError(f"--episodes: not with {', '.join(given)} (the episodes' layouts come from --scenario, "
                             "flown over direct links on the simulated clock)")
    if args.scenario is None:
        args.scenario = "static"
    kind_of(args.policy, "--policy")
    sc = load(args.scenario)
    check_feasible(sc)
    check_rehearsable(sc)
    sc, limit = _as_flown(sc, args.policy)
    from safeswarm.deploy.episodes import rehearse
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve
    from safeswarm.safety import SafetyConfig

    make = _drones(args.backend)
    station = rehearse(sc, args.policy, SafetyConfig(), args.episodes, args.seed,
                       drones=None if make is None else make(sc))
    env = LandingEnv(sc, min(args.episodes, 256), SafetyConfig())
    evaluator = run_episodes(env, resolve(args.policy, env), args.episodes, args.seed)
    a, b = summarize(station, args.seed), summarize(evaluator, args.seed)
    print(f"policy {args.policy} on scenario {sc.name}{limit}, seed {args.seed}: the ground station (simulated "
          f"drones in {args.backend}, motion capture and clock)")
    print(format_table(a))
    print(f"\nthe evaluator on the same {args.episodes} episodes")
    print(format_table(b))
    pa, pb = per_episode(station), per_episode(evaluator)
    p, d = paired_tests(pa, pb, args.seed), paired_differences(pa, pb, args.seed)
    print(f"\npaired, station vs evaluator: {paired_line(a, b, p)}")
    scale = {"success": (100, "pp"), "collision": (100, "pp"), "precision_cm": (1, "cm"), "time_s": (1, "s")}
    print("station − evaluator, 95 % paired interval: " + "; ".join(
        f"{k} {v['mean'] * scale[k][0]:+.2f} {scale[k][1]} [{v['ci95'][0] * scale[k][0]:+.2f}, "
        f"{v['ci95'][1] * scale[k][0]:+.2f}]" for k, v in d.items() if v["mean"] is not None))
    if args.json:
        from safeswarm.cli.common import _write_json

        _write_json(args.json, json_safe({"scenario": sc.name, "policy": args.policy, "seed": args.seed,
                                          "backend": args.backend,
                                          "episodes": args.episodes, "station": a, "evaluator": b, "p_values": p,
                                          "differences": d}))
        print(f"wrote {args.json}")
    return 0


def add_parsers(sub) -> None:
    dp = sub.add_parser("deploy", **ABOUT)
    dp.add_argument("--swarm", help="the swarm file (YAML; see docs/deploy.md); not with --episodes")
    dp.add_argument("--policy", default="pretrained:static", help="pretrained:NAME, a run folder or apf")
    dp.add_argument("--sim", action="store_true", help="rehearse: the same station flying the fast simulator in "
                                                       "real time instead of radios and mocap")
    dp.add_argument("--sim-link", choices=("direct", "crtp"), default="direct",
                    help="rehearsal: talk to the simulated drones directly, or through the real cflib stack over "
                         "udp:// to one simulated Crazyflie (CRTP peer) per drone (default: direct)")
    dp.add_argument("--clock", choices=("wall", "sim"), default=None,
                    help="rehearsal with direct links: run on the wall clock, or on a simulated one — as fast as "
                         "the computer allows, the same flight giving the same log (default: wall)")
    dp.add_argument("--duration", type=_positive_number, default=60.0, help="s of policy flight before every drone lands (default 60)")
    dp.add_argument("--out", default="flight", help="flight log folder (default: flight/)")
    dp.add_argument("--fault", action="append", default=[], metavar="KIND[:DRONE][=VALUE]@T",
                    help="rehearsal: inject a fault T s into the policy flight, on one drone or (no :DRONE) all; "
                         "repeatable. Kinds: mocap-dropout, mocap-freeze, mocap-noise (=m), packet-loss (=share), "
                         "link-loss, latency (=s), battery-sag (=V), estimate-drift (=m), estop")
    dp.add_argument("--campaign", action="store_true",
                    help="rehearsal: fly every fault kind at 1, 3 and 5 s (on the simulated clock), one flight each, "
                         "into --out; writes campaign.json and campaign.md (which interlock acted, how fast, where "
                         "every drone ended)")
    dp.add_argument("--backend", choices=("jax", "pybullet"), default="jax",
                    help="rehearsal: the simulator the drones fly in — the JAX world the evaluator uses, or "
                         "PyBullet's rigid bodies under the same onboard chain (default: jax)")
    dp.add_argument("--episodes", type=_positive_int, metavar="N",
                    help="rehearsal: fly the evaluator's first N episodes of --scenario and --seed (its sampled "
                         "layouts, no swarm file) through the station on the simulated clock, fly them with the "
                         "evaluator too, and test each difference with a paired test")
    dp.add_argument("--scenario", help="with --episodes: built-in name or YAML file (default: static)")
    dp.add_argument("--seed", type=_seed, default=0, help="with --episodes: the evaluator's seed (default 0)")
    dp.add_argument("--json", help="with --episodes: also write both summaries and the paired tests here")
    dp.set_defaults(func=cmd_deploy)
