"""`safeswarm reproduce`: the paper's experiment suite — every method on the same held-out
episodes of `static`, `moving` (3 obstacles each) and `crowd` — written as a report folder:
index.md and a self-contained index.html (tables beside the paper's published numbers, training
curves, 3D trajectories, a top-down animation), results.json, and the command and versions.

A method without a shipped policy is listed as such, never filled in. Every row flies the same
episodes, so a difference from SafeSwarm is marked only by a paired test (`paired_tests`).
"""

from __future__ import annotations

import base64
import html
import json
import platform
import sys
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from pathlib import Path

from safeswarm.evaluation.summary import paired_tests
from safeswarm.files import json_safe, write_text_atomic

SCENARIOS = ("static", "moving", "crowd")
# The SafeSwarm paper's table of simulated results: 30 runs each, 3 obstacles.
PAPER = {
    ("safeswarm", "static"): (95.0, 2.25, 17.0), ("safeswarm", "moving"): (80.0, 3.04, 21.0),
    ("marlander", "static"): (91.67, 2.26, 12.0), ("marlander", "moving"): (75.0, 3.93, 17.0),
}


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    policy: str  # policy name; {scenario} is replaced by the scenario's name
    safety: str  # cbf | none
    scenarios: tuple[str, ...] = SCENARIOS


METHODS = (
    Method("safeswarm", "SafeSwarm (MAPPO + safety layer)", "pretrained:{scenario}", "cbf"),
    # Flown at the speed limit it learned (3 m/s, in its policy.json), as `eval` flies it.
    Method("marlander", "MARLander-style MARL (no safety layer, 3 m/s)", "pretrained:marlander-{scenario}", "none"),
    # Single-agent learners (rejax), trained on one drone among obstacles (`obstacles`), one
    # copy per drone; "+ barrier" trained and flown through the safety layer.
    Method("ppo", "PPO (single-agent, per drone)", "pretrained:ppo", "none"),
    Method("ppo_cbf", "PPO + barrier", "pretrained:ppo-cbf", "cbf"),
    Method("td3", "TD3 (single-agent, per drone)", "pretrained:td3", "none"),
    Method("td3_cbf", "TD3 + barrier", "pretrained:td3-cbf", "cbf"),
    Method("apf", "PID + potential field", "apf", "none"),
    Method("apf_cbf", "PID + potential field + safety layer", "apf", "cbf"),
)


@dataclass
class Row:
    method: Method
    scenario: str
    summary: dict | None = None  # None: no policy for it
    note: str = ""
    significant: dict = field(default_factory=dict)  # column (interval key) -> different from SafeSwarm
    p_values: dict = field(default_factory=dict)  # column -> the paired test's p-value against SafeSwarm
    outcomes: dict | None = field(default=None, repr=False)  # per-episode outcomes (not written out)


def _available(policy: str) -> bool:
    from safeswarm.policies.pretrained import PREFIX, available

    return not policy.startswith(PREFIX) or policy[len(PREFIX):] in available()


def shipped_names(methods=METHODS, scenarios=SCENARIOS) -> list[str]:
    """The shipped policies the suite flies (what `reproduce --train` retrains)."""
    from safeswarm.policies.pretrained import PREFIX

    specs = [m.policy.format(scenario=s) for s in scenarios for m in methods if s in m.scenarios]
    specs += [f"pretrained:{s}" for s in ENGINE_SCENARIOS]
    return list(dict.fromkeys(p[len(PREFIX):] for p in specs if p.startswith(PREFIX) and _available(p)))


@dataclass(frozen=True)
class Plan:
    """What every task of a suite needs, as plain data: tasks may run in worker processes."""

    episodes: int
    seed: int
    batch: int
    devices: int = 1  # XLA host devices sharing each batch, in whichever process runs it
    trained: tuple[tuple[str, str], ...] = ()  # (pretrained:NAME, run folder): fly these instead

    def policy(self, spec: str) -> str:
        return dict(self.trained).get(spec, spec)


def _flown(name: str, policy: str):
    """Scenario `name` as `policy` flies it (`policies.as_flown`: a learned policy at the speed
    limit it trained with, as `eval` flies it; others at the scenario's)."""
    from safeswarm.policies import as_flown
    from safeswarm.scenario import load

    return as_flown(load(name), policy)


def _method_env(safety: str, sc, worlds: int):
    """Scenario `sc` with the safety layer (`safety` cbf) or without, `worlds` at once."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.safety import SafetyConfig

    return LandingEnv(sc, worlds, SafetyConfig() if safety == "cbf" else None)


def _rows_task(name: str, members: tuple[tuple[Method, str], ...], plan: Plan, keep: int = 0,
               progress: bool = False) -> list[tuple[dict, dict, object]]:
    """Each (method, policy) of `members` flown on `plan.episodes` of `name`: its summary, its
    per-episode metrics and, with `keep`, the recording of its first `keep` episodes (else None).

    The members share one speed limit and safety setting, hence one environment, and are flown
    by one compiled program (`policies.one_program`): on a first run, compiling is most of the
    time a row takes."""
    from safeswarm.evaluation.record import recording_of
    from safeswarm.evaluation.runner import run_recorded, worlds_per_device
    from safeswarm.evaluation.summary import summarize
    from safeswarm.policies import one_program, resolve
    from safeswarm.runtime import release_compiled_programs_if_crowded

    release_compiled_programs_if_crowded()
    env = _method_env(members[0][0].safety, _flown(name, members[0][1]),
                      worlds_per_device(min(plan.batch, plan.episodes), plan.devices))
    out = []
    for (_, policy), act in zip(members, one_program([resolve(policy, env) for _, policy in members])):
        metrics, frames = run_recorded(env, act, plan.episodes, plan.seed, keep, progress, plan.devices)
        rec = None if frames is None else recording_of(frames, metrics["steps"][:keep], env.scenario, plan.seed,
                                                       {"policy": policy})
        out.append((summarize(metrics, plan.seed), metrics, rec))
    return out


def _pybullet_task(name: str, policy: str, plan: Plan, episodes: int, workers: int, progress: bool = False) -> dict:
    """SafeSwarm's policy on the first `episodes` held-out episodes of `name`, flown in PyBullet."""
    from safeswarm.evaluation.summary import summarize
    from safeswarm.pybullet.parallel import run_pybullet
    from safeswarm.runtime import release_compiled_programs_if_crowded
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    release_compiled_programs_if_crowded()
    return summarize(run_pybullet(load(name), policy, SafetyConfig(), episodes, plan.seed, workers=workers,
                                  progress=progress), plan.seed)


def _figure_task(label: str, name: str, rec, img: str, animate: bool) -> list[tuple[str, str]]:
    """The recording of a row's evaluation episode 0 drawn: its 3D trajectory plot and, with
    `animate`, its top-down animation (captions and paths)."""
    from safeswarm.report.trajectories import animate_top_down, plot_3d

    out = [(f"{name}: 3D trajectories of evaluation episode 0, {label}",
            str(plot_3d(rec, 0, Path(img) / f"trajectory-{name}.png")))]
    if animate:
        out.append((f"{name}: top-down animation of the same episode, {label}",
                    str(animate_top_down(rec, 0, Path(img) / f"landing-{name}.gif"))))
    return out


def _start_worker(devices: int) -> None:
    """A worker process's JAX: its own host devices (not the parent's, whose XLA_FLAGS it
    inherits) and the shared persistent compilation cache."""
    import os
    import re

    os.environ["XLA_FLAGS"] = re.sub(r"--xla_force_host_platform_device_count=\d+", "",
                                     os.environ.get("XLA_FLAGS", "")).strip()
    from safeswarm.runtime import configure_jax

    configure_jax(devices)


def _timed(fn, *args):
    """fn(*args) and the seconds it took, where it ran."""
    import time

    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


class _Inline:
    """The executor of `jobs=1`: each task runs in this process when submitted."""

    def submit(self, fn, *args, **kwargs) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 (re-raised by result(), as a pool's would be)
            f.set_exception(e)
        return f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _executor(jobs: int, devices: int):
    if jobs <= 1:
        return _Inline()
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    # The pool's queues register their semaphores with multiprocessing's resource tracker, a
    # process the pool starts (with this environment) as it makes them. Ctrl-C ends this
    # process without releasing them (`cli.app`: a prompt exit); the tracker then unlinks them
    # itself, and its warning that it did would follow the command's one line. The filter is
    # the tracker's only: the environment is restored once the pool is made.
    before = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = ",".join(w for w in (before, "ignore:resource_tracker:UserWarning") if w)
    try:
        # spawn: a fresh interpreter, so each worker's JAX starts with its own device count (a
        # forked JAX runtime is not safe to use).
        return ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_start_worker, initargs=(devices,))
    finally:
        if before is None:
            del os.environ["PYTHONWARNINGS"]
        else:
            os.environ["PYTHONWARNINGS"] = before


ENGINE_SCENARIOS = ("static", "moving")


def _animated(scenarios) -> str | None:
    """The scenario whose recording is also animated: `crowd`, or the first."""
    return "crowd" if "crowd" in scenarios else next(iter(scenarios), None)


def run_suite(plan: Plan, methods=METHODS, scenarios=SCENARIOS, pybullet_episodes: int = 0, workers: int = 1,
              out: Path | None = None, animate: bool = True, jobs: int = 1, progress: bool = True
              ) -> tuple[list[Row], list[dict], list[tuple[str, Path]]]:
    """Every method on every scenario it is for (the rows), SafeSwarm's shipped policy in both
    engines on the first `pybullet_episodes` of `static` and `moving` (the engines), and with
    `out` the figures in `out/img`: training curves, a 3D trajectory per scenario, one animation,
    each of the episode 0 that SafeSwarm's row (or the best row) flew.

    Rows of one scenario, safety setting and speed limit run as one task: one environment, and
    one compiled program for all the learned policies among them. `jobs` > 1 spreads the tasks
    over that many worker processes: XLA compiles a program on one core, and this suite is
    mostly compiling on a first run, so two processes use both cores where one process with two
    devices would leave one idle. Every episode depends only on its key and every process
    compiles the same programs, so the results are the same for any `jobs`. (Not quite for any
    `devices`: a device's share of the batch changes the compiled program's shapes, hence its
    float rounding, which a closed-loop flight can grow.)"""
    from concurrent.futures import FIRST_COMPLETED, wait

    from tqdm import tqdm

    from safeswarm.evaluation.summary import summarize

    slots: list[Row] = []
    groups: dict[tuple, list[int]] = {}  # (scenario, safety, speed limit) -> the slots flown there
    for name in scenarios:
        for m in methods:
            if name not in m.scenarios:
                continue
            policy = plan.policy(m.policy.format(scenario=name))
            slots.append(Row(m, name, note=policy if _available(policy) else f"not shipped ({policy})"))
            if _available(policy):
                groups.setdefault((name, m.safety, _flown(name, policy).max_speed), []).append(len(slots) - 1)
    cost = {"static": 1.0, "moving": 1.0, "crowd": 2.0}
    tasks: list[tuple[float, str, tuple]] = []  # (estimated cost, label, (kind, argument)): longest first
    for key, members in groups.items():
        name, safety = key[0], key[1]
        tasks.append((cost.get(name, 1.0) * (2.0 if safety == "cbf" else 1.0) * (0.5 + 0.5 * len(members)),
                      f"{name}: " + ", ".join(slots[i].method.label for i in members), ("rows", key)))
    engine_policy = ({n: plan.policy(f"pretrained:{n}") for n in ENGINE_SCENARIOS if n in scenarios}
                     if pybullet_episodes > 0 else {})
    in_pool = workers <= 1  # Ray workers are started from this process, not from a worker's
    for name, policy in engine_policy.items():
        if _available(policy) and in_pool:
            tasks.append((1.0, f"{name} SafeSwarm in PyBullet", ("pybullet", name)))
    img = None if out is None else out / "img"  # made with its first picture
    animated = _animated(scenarios)
    ours = {slots[i].scenario: i for members in groups.values() for i in members
            if slots[i].method.key == "safeswarm"}  # the rows the figures show, where shipped

    def call(kind, arg):
        if kind == "rows":
            members = tuple((slots[i].method, slots[i].note) for i in groups[arg])
            return _rows_task, (arg[0], members, plan, 0 if img is None else 1, jobs <= 1 and progress)
        if kind == "pybullet":
            return _pybullet_task, (arg, engine_policy[arg], plan, pybullet_episodes, 1, jobs <= 1 and progress)
        i = shown[arg]
        return _figure_task, (slots[i].method.label, arg, flown[i][2], str(img), animate and arg == animated)

    results: dict[tuple, object] = {}
    flown: dict[int, tuple] = {}  # slot -> (summary, per-episode metrics, recording or None)
    shown: dict[str, int] = {}  # scenario -> the slot whose recording its figures draw
    tasks.sort(key=lambda t: -t[0])
    with _executor(jobs, plan.devices) as pool, \
            tqdm(total=len(tasks), unit="task", disable=not progress or jobs <= 1, desc="reproduce") as bar:
        pending = {}

        def submit(label, what):
            if progress and jobs <= 1:
                print(f"  {label} ...", flush=True)
            fn, args = call(*what)
            pending[pool.submit(_timed, fn, *args)] = (label, what)

        def figure(name, i):
            shown[name] = i
            bar.total += 1
            bar.refresh()
            submit(f"drawing {name}", ("figure", name))

        for _, label, what in tasks:
            submit(label, what)
        rows_left = len(groups)
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    label, what = pending.pop(f)
                    seconds, results[what] = f.result()
                    bar.update(1)
                    if progress and jobs > 1:
                        bar.write(f"  done: {label} ({seconds:.0f} s)")
                    if what[0] != "rows":
                        continue
                    for i, flight in zip(groups[what[1]], results[what]):
                        flown[i] = flight
                        slots[i].summary = flight[0]
                    rows_left -= 1
                    if img is None:
                        continue
                    for i in groups[what[1]]:
                        if ours.get(slots[i].scenario) == i:
                            figure(slots[i].scenario, i)
                    if rows_left == 0:  # scenarios without SafeSwarm: their figures show the best row
                        for name in scenarios:
                            best = None if name in ours else _showcase(slots, name)
                            if best is not None:
                                figure(name, slots.index(best))
        except BaseException:  # a failed task (or Ctrl-C): the queued ones are not started
            for f in pending:
                f.cancel()
            raise
    rows = slots
    from safeswarm.evaluation.summary import per_episode

    for i, f in flown.items():
        rows[i].outcomes = per_episode(f[1])
    _mark_significance(rows, plan.seed)

    engines: list[dict] = []
    for name, policy in engine_policy.items():
        if not _available(policy):
            engines.append({"scenario": name, "engine": "–", "policy": policy, "summary": None,
                            "note": f"not shipped ({policy})"})
            continue
        if name in ours and pybullet_episodes <= plan.episodes:
            # The first episodes of the row already flown are those episodes: each depends on its key only.
            fast = summarize({k: v[:pybullet_episodes] for k, v in flown[ours[name]][1].items()}, plan.seed)
        else:
            fast = _rows_task(name, ((METHODS[0], policy),), replace(plan, episodes=pybullet_episodes),
                              progress=progress)[0][0]
        if ("pybullet", name) in results:
            bullet = results[("pybullet", name)]
        else:  # over Ray, from this process
            if progress:
                print(f"  {name} SafeSwarm in PyBullet ({pybullet_episodes} episodes, {workers} Ray workers) ...",
                      flush=True)
            bullet = _pybullet_task(name, policy, plan, pybullet_episodes, workers, progress)
        engines.append({"scenario": name, "engine": "fast simulator (JAX, crazyflow)", "policy": policy,
                        "summary": fast})
        engines.append({"scenario": name, "engine": "PyBullet", "policy": policy, "summary": bullet,
                        "workers": workers})

    images: list[tuple[str, Path]] = []
    if img is not None:
        images = _training_figures(img, rows)
        for name in scenarios:
            images += [(caption, Path(path)) for caption, path in results.get(("figure", name), [])]
    return rows, engines, images


def evaluate_suite(episodes: int, seed: int, batch: int, progress: bool = True, methods=METHODS,
                   scenarios=SCENARIOS, trained: dict[str, str] | None = None, devices: int = 1,
                   jobs: int = 1) -> list[Row]:
    """The rows alone (`run_suite` without engines or figures)."""
    plan = Plan(episodes, seed, batch, devices, tuple((trained or {}).items()))
    return run_suite(plan, methods, scenarios, jobs=jobs, progress=progress)[0]


ENGINE_HEAD = ("scenario", "engine", "episode success %", "drone success %", "precision cm", "landing time s",
               "collision %", "drone–drone", "drone–obstacle")


def engine_rows(engines: list[dict]) -> list[list[str]]:
    body = []
    for e in engines:
        s = e["summary"]
        if s is None:
            body.append([e["scenario"], e["note"]] + [""] * (len(ENGINE_HEAD) - 2))
            continue
        c = s["collisions"]
        body.append([e["scenario"], e["engine"], _pct(s, "success_rate"), _pct(s, "drone_success_rate"),
                     _mean(s, "precision_cm", "precision_ci95"), _mean(s, "time_s", "time_ci95"),
                     _pct(s, "collision_rate"), str(c["drone_drone"]), str(c["drone_obstacle"])])
    return body


LEVEL = 0.05
"""A paired test's p-value below which a row is marked different from SafeSwarm's."""
def _mark_significance(rows: list[Row], seed: int = 0) -> None:
    """Against SafeSwarm on the same scenario — the same episodes, so a paired test on the
    rows' per-episode outcomes: a difference counts where its p-value is below LEVEL."""
    ref = {r.scenario: r for r in rows if r.method.key == "safeswarm" and r.outcomes is not None}
    for r in rows:
        base = ref.get(r.scenario)
        if r.outcomes is None or base is None or r.method.key == "safeswarm":
            continue
        r.p_values = paired_tests(r.outcomes, base.outcomes, seed)
        r.significant = {key: bool(p < LEVEL) for key, p in r.p_values.items()}


def retrained_methods(plan: Plan, methods=METHODS) -> list[Method]:
    """The methods with a policy `plan` retrained on some scenario: the only rows `reproduce
    --train` must fly again with the shipped policies to compare (the others are the same)."""
    trained = dict(plan.trained)
    return [m for m in methods if any(m.policy.format(scenario=s) in trained for s in m.scenarios)]


def against_shipped(retrained: list[Row], shipped: list[Row], seed: int = 0) -> list[dict]:
    """`reproduce --train`: each retrained row against the shipped policy's row on the same
    episodes. A row differs from the shipped figure only where a paired test says so (p <
    LEVEL: McNemar's exact test on success, a sign-flip test on touchdown error); else it agrees."""
    by_key = {(r.method.key, r.scenario): r for r in shipped if r.outcomes is not None}
    out = []
    for r in retrained:
        base = by_key.get((r.method.key, r.scenario))
        if r.outcomes is None or base is None:
            continue
        p = paired_tests(r.outcomes, base.outcomes, seed)
        differs = [name for key, name in (("success_ci95", "success"), ("precision_ci95", "precision"))
                   if p[key] < LEVEL]
        out.append({"scenario": r.scenario, "method": r.method.key, "label": r.method.label,
                    "retrained_success": r.summary["success_rate"], "shipped_success": base.summary["success_rate"],
                    "retrained_precision_cm": r.summary["precision_cm"],
                    "shipped_precision_cm": base.summary["precision_cm"],
                    "p_success": p["success_ci95"], "p_precision": p["precision_ci95"], "differs": differs})
    return out


AGREE_HEAD = ("scenario", "method", "retrained success %", "shipped success %", "McNemar p",
              "retrained cm", "shipped cm", "sign-flip p", "verdict")


def agreement_rows(agreement: list[dict]) -> list[list[str]]:
    cm = lambda v: "–" if v is None else f"{v:.2f}"
    p = lambda v: "–" if v != v else f"{v:.3g}"  # NaN: nothing to compare
    return [[a["scenario"], a["label"], f"{a['retrained_success'] * 100:.1f}", f"{a['shipped_success'] * 100:.1f}",
             p(a["p_success"]), cm(a["retrained_precision_cm"]), cm(a["shipped_precision_cm"]), p(a["p_precision"]),
             "agrees" if not a["differs"] else "differs: " + ", ".join(a["differs"])] for a in agreement]


# -- rendering ------------------------------------------------------------------------------
def _pct(s: dict, key: str) -> str:
    lo, hi = s[key.replace("_rate", "_ci95")]
    return f"{s[key] * 100:.1f} [{lo * 100:.1f}, {hi * 100:.1f}]"


def _mean(s: dict, key: str, ci: str) -> str:
    if s.get(key) is None:
        return "–"
    lo, hi = s[ci]
    return f"{s[key]:.2f} [{lo:.2f}, {hi:.2f}]"


HEAD = ("method", "episode success %", "drone success %", "precision cm", "landing time s", "collision %",
        "drone–drone", "drone–obstacle", "drone–pedestrian", "paper: success / cm / s")


def table_rows(rows: list[Row], scenario: str) -> list[list[str]]:
    out = []
    for r in rows:
        if r.scenario != scenario:
            continue
        paper = PAPER.get((r.method.key, scenario))
        paper_cell = "–" if paper is None else f"{paper[0]:g} / {paper[1]:g} / {paper[2]:g}"
        if r.summary is None:
            out.append([r.method.label, r.note] + [""] * (len(HEAD) - 3) + [paper_cell])
            continue
        s, sig = r.summary, r.significant
        mark = lambda text, key, sig=sig: text + (" *" if sig.get(key) else "")
        c = s["collisions"]
        out.append([r.method.label, mark(_pct(s, "success_rate"), "success_ci95"), _pct(s, "drone_success_rate"),
                    mark(_mean(s, "precision_cm", "precision_ci95"), "precision_ci95"),
                    mark(_mean(s, "time_s", "time_ci95"), "time_ci95"),
                    mark(_pct(s, "collision_rate"), "collision_ci95"),
                    str(c["drone_drone"]), str(c["drone_obstacle"]), str(c["drone_pedestrian"]), paper_cell])
    return out


def _md_table(head, body) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cell.replace("|", "/") for cell in row) + " |" for row in body]
    return "\n".join(lines)


def _html_table(head, body) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    trs = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in body)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{trs}</tbody></table>"


def _data_uri(path: Path) -> str:
    mime = {".png": "image/png", ".gif": "image/gif"}[path.suffix]
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode()}"


def versions() -> dict:
    import crazyflow
    import jax

    from safeswarm import __version__

    return {"safeswarm": __version__, "crazyflow": crazyflow.__version__, "jax": jax.__version__,
            "python": platform.python_version(), "machine": platform.machine()}


def write_report(out: Path, rows: list[Row], images: list[tuple[str, Path]], command: str, episodes: int,
                 seed: int, wall_s: float, engines: list[dict] | None = None,
                 agreement: list[dict] | None = None) -> tuple[Path, Path]:
    """index.md, index.html (images embedded, nothing fetched), results.json; atomically each.
    `agreement` (`reproduce --train`): the retrained rows against the shipped ones."""
    out.mkdir(parents=True, exist_ok=True)
    info = versions()
    intro = (f"{episodes} episodes per row, evaluation seed {seed} (episodes never used in training), "
             f"95 % intervals: Wilson for rates, bootstrap for means. `*`: different from SafeSwarm "
             f"on the same episodes by a paired test, p < {LEVEL:g} (McNemar's exact test for success and "
             f"collision rates, a sign-flip permutation test for precision and landing time). The paper's "
             f"numbers come from 30 runs each.")
    md = ["# SafeSwarm: the paper's experiments, reproduced", "", intro, "",
          f"Command: `{command}` ({wall_s:.0f} s). Versions: "
          + ", ".join(f"{k} {v}" for k, v in info.items()) + ".", ""]
    body_html = [f"<h1>SafeSwarm: the paper's experiments, reproduced</h1><p>{html.escape(intro)}</p>",
                 f"<p>Command: <code>{html.escape(command)}</code> ({wall_s:.0f} s). Versions: "
                 + html.escape(", ".join(f"{k} {v}" for k, v in info.items())) + ".</p>"]
    for name in dict.fromkeys(r.scenario for r in rows):
        body = table_rows(rows, name)
        md += [f"## {name}", "", _md_table(HEAD, body), ""]
        body_html.append(f"<h2>{html.escape(name)}</h2>" + _html_table(HEAD, body))
    if engines:
        n = next((e["summary"]["episodes"] for e in engines if e["summary"]), 0)
        text = (f"The shipped SafeSwarm policy on the same first {n} held-out episodes in both engines: "
                f"PyBullet integrates the drones as rigid bodies under the same onboard controller's rotor "
                f"forces and reports contacts from its own collision detection.")
        body = engine_rows(engines)
        md += ["## Two engines: fast simulator and PyBullet", "", text, "", _md_table(ENGINE_HEAD, body), ""]
        body_html.append("<h2>Two engines: fast simulator and PyBullet</h2>"
                         f"<p>{html.escape(text)}</p>" + _html_table(ENGINE_HEAD, body))
    if agreement is not None:
        same = sum(not a["differs"] for a in agreement)
        text = (f"Every retrained policy against the shipped one on the same {episodes} episodes: a row "
                f"differs only where a paired test says so (p < {LEVEL:g}; McNemar's exact test on episode "
                f"success, a sign-flip permutation test on touchdown error). {same} of {len(agreement)} rows agree.")
        body = agreement_rows(agreement)
        md += ["## Retrained from nothing against the shipped policies", "", text, "",
               _md_table(AGREE_HEAD, body), ""]
        body_html.append("<h2>Retrained from nothing against the shipped policies</h2>"
                         f"<p>{html.escape(text)}</p>" + _html_table(AGREE_HEAD, body))
    if images:
        md += ["## Figures", ""]
        body_html.append("<h2>Figures</h2>")
    for caption, path in images:
        md += [f"![{caption}]({path.relative_to(out).as_posix()})", "", f"*{caption}*", ""]
        body_html.append(f'<figure><img alt="{html.escape(caption)}" src="{_data_uri(path)}">'
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0;font-size:14px}"
             "td,th{border:1px solid #bbb;padding:4px 8px;text-align:left}th{background:#eee}"
             "img{max-width:100%}figure{margin:1.5em 0}")
    page = (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>SafeSwarm report</title>"
            f"<style>{style}</style></head><body>{''.join(body_html)}</body></html>\n")
    results = {"command": command, "episodes": episodes, "seed": seed, "versions": info, "wall_s": wall_s,
               "rows": [{"method": r.method.key, "label": r.method.label, "scenario": r.scenario,
                         "policy": r.note, "summary": r.summary, "significant_vs_safeswarm": r.significant,
                         "p_values_vs_safeswarm": r.p_values,
                         "paper": PAPER.get((r.method.key, r.scenario))} for r in rows],
               "engines": engines or [], "retrained_vs_shipped": agreement}
    for name, text in (("index.md", "\n".join(md) + "\n"), ("index.html", page),
                       ("results.json", json.dumps(json_safe(results), indent=2) + "\n")):
        write_text_atomic(out / name, text)
    return out / "index.md", out / "index.html"


def command_line() -> str:
    return " ".join(["safeswarm"] + sys.argv[1:])


def _showcase(rows: list[Row], scenario: str) -> Row | None:
    """The row whose episodes the figures show: SafeSwarm where shipped, else the best other."""
    candidates = [r for r in rows if r.scenario == scenario and r.summary is not None]
    ours = [r for r in candidates if r.method.key == "safeswarm"]
    if ours:
        return ours[0]
    return max(candidates, key=lambda r: r.summary["success_rate"], default=None)


def _training_figures(img: Path, rows: list[Row]) -> list[tuple[str, Path]]:
    """The training curves of each shipped SafeSwarm policy whose run log is in its folder."""
    from safeswarm.policies.pretrained import policy_folder
    from safeswarm.report.training import training_figure

    images = []
    for r in rows:
        if r.method.key == "safeswarm" and r.summary is not None:
            run = policy_folder(r.note)
            if (run / "metrics.jsonl").is_file():
                path = training_figure(run, img / f"training-{r.scenario}.png")
                images.append((f"Training of the {r.scenario} policy ({r.note}): agent reward, value loss, "
                               f"episode success and collision rate", path))
    return images


def terminal_summary(rows: list[Row]) -> str:
    lines = [f"{'scenario':<8} {'method':<50} {'success %':>10} {'collision %':>12}"]
    for r in rows:
        if r.summary is None:
            lines.append(f"{r.scenario:<8} {r.method.label:<50} {r.note}")
        else:
            lines.append(f"{r.scenario:<8} {r.method.label:<50} {r.summary['success_rate'] * 100:>10.1f} "
                         f"{r.summary['collision_rate'] * 100:>12.1f}")
    return "\n".join(lines)
