"""`safeswarm reproduce`: the paper's experiment suite — every method on the same held-out
episodes of `static`, `moving` (3 obstacles each) and `crowd` — written as a report folder:
index.md and a self-contained index.html (tables beside the paper's published numbers, training
curves, 3D trajectories, a top-down animation), results.json, and the command and versions.

A method without a shipped policy is listed as such, never filled in. A difference from
SafeSwarm is marked significant only when the two 95 % intervals do not overlap.
"""

from __future__ import annotations

import base64
import html
import json
import platform
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from safeswarm.files import json_safe, write_text_atomic

SCENARIOS = ("static", "moving", "crowd")
# The paper's Table (REFERENCE.md): 30 simulated runs each, 3 obstacles.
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
    max_speed: float | None = None  # the method's own speed limit (MARLander flies at up to 3 m/s)
    scenarios: tuple[str, ...] = SCENARIOS


METHODS = (
    Method("safeswarm", "SafeSwarm (MAPPO + safety layer)", "pretrained:{scenario}", "cbf"),
    Method("marlander", "MARLander-style MARL (no safety layer, 3 m/s)", "pretrained:marlander-{scenario}", "none",
           max_speed=3.0),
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
    significant: dict = field(default_factory=dict)


def _available(policy: str) -> bool:
    from safeswarm.policies.pretrained import PREFIX, available

    return not policy.startswith(PREFIX) or policy[len(PREFIX):] in available()


def shipped_names(methods=METHODS, scenarios=SCENARIOS) -> list[str]:
    """The shipped policies the suite flies (what `reproduce --train` retrains)."""
    from safeswarm.policies.pretrained import PREFIX

    specs = [m.policy.format(scenario=s) for s in scenarios for m in methods if s in m.scenarios]
    specs += [f"pretrained:{s}" for s in ENGINE_SCENARIOS]
    return list(dict.fromkeys(p[len(PREFIX):] for p in specs if p.startswith(PREFIX) and _available(p)))


def evaluate_suite(episodes: int, seed: int, batch: int, progress: bool = True, methods=METHODS,
                   scenarios=SCENARIOS, trained: dict[str, str] | None = None, devices: int = 1) -> list[Row]:
    """Every method on every scenario it is for. `trained`: `pretrained:NAME` -> a run folder
    to fly instead (`reproduce --train`). `devices`: XLA devices sharing each batch."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.evaluation.summary import summarize
    from safeswarm.policies import resolve
    from safeswarm.runtime import release_compiled_programs_if_crowded
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    rows = []
    for name in scenarios:
        base = load(name)
        for m in methods:
            if name not in m.scenarios:
                continue
            release_compiled_programs_if_crowded()
            policy = m.policy.format(scenario=name)
            policy = (trained or {}).get(policy, policy)
            if not _available(policy):
                rows.append(Row(m, name, note=f"not shipped ({policy})"))
                continue
            sc = base if m.max_speed is None else replace(base, max_speed=m.max_speed).validate()
            env = LandingEnv(sc, _per_device(min(batch, episodes), devices), SafetyConfig() if m.safety == "cbf" else None)
            if progress:
                print(f"  {name:<7} {m.label} ...", flush=True)
            summary = summarize(run_episodes(env, resolve(policy, env), episodes, seed, progress=progress,
                                             devices=devices), seed)
            rows.append(Row(m, name, summary, note=policy))
    _mark_significance(rows)
    return rows


def _per_device(worlds: int, devices: int) -> int:
    return -(-worlds // devices)


ENGINE_SCENARIOS = ("static", "moving")


def evaluate_engines(episodes: int, seed: int, batch: int, workers: int = 1, progress: bool = True,
                     scenarios=ENGINE_SCENARIOS, trained: dict[str, str] | None = None,
                     devices: int = 1) -> list[dict]:
    """SafeSwarm's shipped policy on the same first `episodes` held-out episodes in the fast
    simulator and in PyBullet: one entry per scenario and engine. `batch`: the fast simulator's
    worlds (pass the suite's, and its compiled program is reused; extra worlds are dropped)."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.evaluation.summary import summarize
    from safeswarm.policies import resolve
    from safeswarm.pybullet.parallel import run_pybullet
    from safeswarm.runtime import release_compiled_programs_if_crowded
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    out = []
    for name in scenarios:
        release_compiled_programs_if_crowded()
        policy = f"pretrained:{name}"
        policy = (trained or {}).get(policy, policy)
        if not _available(policy):
            out.append({"scenario": name, "engine": "–", "policy": policy, "summary": None,
                        "note": f"not shipped ({policy})"})
            continue
        sc = load(name)
        env = LandingEnv(sc, _per_device(batch, devices), SafetyConfig())
        if progress:
            print(f"  {name:<7} SafeSwarm, fast simulator and PyBullet ({episodes} episodes) ...", flush=True)
        fast = summarize(run_episodes(env, resolve(policy, env), episodes, seed, progress=progress,
                                      devices=devices), seed)
        bullet = summarize(run_pybullet(sc, policy, SafetyConfig(), episodes, seed, workers=workers,
                                        progress=progress), seed)
        out.append({"scenario": name, "engine": "fast simulator (JAX, crazyflow)", "policy": policy, "summary": fast})
        out.append({"scenario": name, "engine": "PyBullet", "policy": policy, "summary": bullet,
                    "workers": workers})
    return out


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


def _disjoint(a, b) -> bool:
    return a is not None and b is not None and (a[1] < b[0] or b[1] < a[0])


def _mark_significance(rows: list[Row]) -> None:
    """Against SafeSwarm on the same scenario: a difference counts only where the 95 %
    intervals are disjoint."""
    ref = {r.scenario: r.summary for r in rows if r.method.key == "safeswarm" and r.summary}
    for r in rows:
        base = ref.get(r.scenario)
        if r.summary is None or base is None or r.method.key == "safeswarm":
            continue
        for key in ("success_ci95", "precision_ci95", "time_ci95", "collision_ci95"):
            r.significant[key] = _disjoint(r.summary.get(key), base.get(key))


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
        mark = lambda text, key: text + (" *" if sig.get(key) else "")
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
                 seed: int, wall_s: float, engines: list[dict] | None = None) -> tuple[Path, Path]:
    """index.md, index.html (images embedded, nothing fetched), results.json; atomically each."""
    out.mkdir(parents=True, exist_ok=True)
    info = versions()
    intro = (f"{episodes} episodes per row, evaluation seed {seed} (episodes never used in training), "
             f"95 % intervals: Wilson for rates, bootstrap for means. `*`: different from SafeSwarm "
             f"on the same scenario with disjoint intervals. The paper's numbers come from 30 runs each.")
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
                         "paper": PAPER.get((r.method.key, r.scenario))} for r in rows],
               "engines": engines or []}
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


def figures(out: Path, rows: list[Row], seed: int, animate: bool = True, progress: bool = True
            ) -> list[tuple[str, Path]]:
    """Training curves of the shipped SafeSwarm policies, a 3D trajectory per scenario, and a
    top-down animation of `crowd` (or the first scenario) — each from evaluation episode 0."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.record import record
    from safeswarm.policies import resolve
    from safeswarm.policies.pretrained import policy_folder
    from safeswarm.report.training import training_figure
    from safeswarm.report.trajectories import animate_top_down, plot_3d
    from safeswarm.safety import SafetyConfig
    from safeswarm.scenario import load

    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    images: list[tuple[str, Path]] = []
    for r in rows:
        if r.method.key == "safeswarm" and r.summary is not None:
            run = policy_folder(r.note)
            if (run / "metrics.jsonl").is_file():
                path = training_figure(run, img / f"training-{r.scenario}.png")
                images.append((f"Training of the {r.scenario} policy ({r.note}): agent reward, value loss, "
                               f"episode success and collision rate", path))
    scenarios = list(dict.fromkeys(r.scenario for r in rows))
    animated = "crowd" if "crowd" in scenarios else (scenarios[0] if scenarios else None)
    for name in scenarios:
        r = _showcase(rows, name)
        if r is None:
            continue
        sc = load(name) if r.method.max_speed is None else replace(load(name), max_speed=r.method.max_speed)
        env = LandingEnv(sc, 1, SafetyConfig() if r.method.safety == "cbf" else None)
        if progress:
            print(f"  recording {name}: {r.method.label}", flush=True)
        rec = record(env, resolve(r.note, env), 1, seed, meta={"policy": r.note})
        images.append((f"{name}: 3D trajectories of evaluation episode 0, {r.method.label}",
                       plot_3d(rec, 0, img / f"trajectory-{name}.png")))
        if animate and name == animated:
            images.append((f"{name}: top-down animation of the same episode, {r.method.label}",
                           animate_top_down(rec, 0, img / f"landing-{name}.gif")))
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
