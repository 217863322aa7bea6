"""The reproduce report: built from a tiny suite, rendered by a real headless Chromium."""

import json
import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from safeswarm.report import suite

BROWSER = shutil.which("chromium") or shutil.which("chromium-browser")


def _render(page, tmp_path) -> str:
    """The DOM after Chromium loaded the page, plus which images it decoded (a script added to
    a copy of the page writes them into the DOM on load)."""
    probe = tmp_path / "probe.html"
    script = ("<script>window.addEventListener('load', () => { document.body.dataset.decoded = "
              "Array.from(document.images).map(i => i.complete && i.naturalWidth > 0 ? 1 : 0).join(''); });"
              "</script></body>")
    probe.write_text(page.read_text().replace("</body>", script))
    out = subprocess.run([BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000",
                          "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.mark.slow
def test_report_builds_from_a_tiny_suite_and_renders_in_chromium(tmp_path):
    if BROWSER is None:
        if os.environ.get("SAFESWARM_BROWSER_TESTS"):
            pytest.fail("SAFESWARM_BROWSER_TESTS is set but no chromium is installed")
        pytest.skip("no chromium here (CI installs it)")
    methods = [m for m in suite.METHODS if m.key in ("apf", "apf_cbf", "safeswarm")]
    rows, _, images = suite.run_suite(suite.Plan(4, seed=3, batch=4), methods, ("static",), out=tmp_path,
                                      progress=False)
    md, page = suite.write_report(tmp_path, rows, images, "safeswarm reproduce --test", 4, 3, 1.0)
    results = json.loads((tmp_path / "results.json").read_text())
    assert {r["method"] for r in results["rows"]} == {"apf", "apf_cbf", "safeswarm"}
    assert all(r["summary"]["episodes"] == 4 for r in results["rows"] if r["summary"])
    text = md.read_text()
    assert "| PID + potential field |" in text and "paper: success / cm / s" in text
    dom = _render(page, tmp_path)
    assert dom.count("<table") == 1 and dom.count("<tr>") >= 3
    decoded = dom.split('data-decoded="', 1)[1].split('"', 1)[0]
    assert len(decoded) == len(images) >= 1 and set(decoded) == {"1"}, decoded


def test_a_difference_is_marked_by_a_paired_test_on_the_same_episodes():
    """Rows fly the same episodes: McNemar's exact test on success (only the episodes where
    the two differ count), a sign-flip test on touchdown error. Overlapping 95 % intervals can
    still differ when paired, and a tiny rate difference made of few discordant pairs does not."""
    import numpy as np

    from safeswarm.evaluation.stats import mcnemar, wilson

    base = suite.Method("safeswarm", "S", "x", "cbf")
    other = suite.Method("apf", "A", "apf", "none")
    n = 200
    ours = np.ones(n, bool)
    ours[:10] = False  # 95 %
    theirs = ours.copy()
    theirs[10:20] = False  # 90 %: 10 more failures, none fewer — intervals overlap, pairs do not agree
    lo_ours, _ = wilson(int(ours.sum()), n)
    _, hi_theirs = wilson(int(theirs.sum()), n)
    assert hi_theirs > lo_ours  # the old rule (disjoint intervals) would not mark it
    err = np.random.default_rng(0).uniform(1, 2, n)

    def outcomes(success, precision):
        return {"success": success, "collision": np.zeros(n, bool), "precision_cm": precision,
                "time_s": np.full(n, np.nan)}

    rows = [suite.Row(base, "static", {}, outcomes=outcomes(ours, err)),
            suite.Row(other, "static", {}, outcomes=outcomes(theirs, err + 0.5))]
    suite._mark_significance(rows)
    assert rows[1].significant["success_ci95"] is True and rows[1].p_values["success_ci95"] < 0.01
    assert rows[1].significant["precision_ci95"] is True
    assert rows[1].significant["collision_ci95"] is False  # no discordant pair
    assert rows[1].significant["time_ci95"] is False  # no landing time to compare: never marked
    close = ours.copy()
    close[10:13] = False  # 3 more failures, all one way: p = 0.25
    rows = [suite.Row(base, "static", {}, outcomes=outcomes(ours, err)),
            suite.Row(other, "static", {}, outcomes=outcomes(close, err))]
    suite._mark_significance(rows)
    assert rows[1].significant == {"success_ci95": False, "collision_ci95": False, "precision_ci95": False,
                                   "time_ci95": False}
    assert mcnemar(close, ours) == 0.25


def test_retrained_rows_agree_with_the_shipped_unless_a_paired_test_says_otherwise(tmp_path):
    """`reproduce --train`'s comparison: a retrained row that lands the same episodes agrees; one
    that fails 12 more of them differs; the table and results.json say which."""
    import numpy as np

    n = 200
    ok = np.ones(n, bool)
    worse = ok.copy()
    worse[:12] = False
    err = np.full(n, 1.5)

    def row(key, success):
        r = suite.Row(suite.Method(key, key.upper(), "x", "cbf"), "static",
                      {"success_rate": float(success.mean()), "precision_cm": 1.5})
        r.outcomes = {"success": success, "collision": np.zeros(n, bool), "precision_cm": err,
                      "time_s": np.full(n, 3.0)}
        return r

    shipped = [row("safeswarm", ok), row("apf", ok)]
    retrained = [row("safeswarm", ok.copy()), row("apf", worse)]
    agreement = suite.against_shipped(retrained, shipped)
    assert [(a["method"], a["differs"]) for a in agreement] == [("safeswarm", []), ("apf", ["success"])]
    md, _ = suite.write_report(tmp_path, [], [], "safeswarm reproduce --train", n, 0, 1.0, agreement=agreement)
    text = md.read_text()
    assert "1 of 2 rows agree" in text and "differs: success" in text and "| agrees |" in text
    saved = json.loads((tmp_path / "results.json").read_text())["retrained_vs_shipped"]
    assert [a["differs"] for a in saved] == [[], ["success"]]
    # Only the methods whose policies were retrained are flown again to compare.
    plan = suite.Plan(n, 0, n, trained=(("pretrained:static", "runs/static"), ("pretrained:ppo", "runs/ppo")))
    assert [m.key for m in suite.retrained_methods(plan)] == ["safeswarm", "ppo"]


def test_train_plan_retrains_each_shipped_policy_once_in_dependency_order(tmp_path):
    from safeswarm.report.recipes import plan

    names = suite.shipped_names()
    assert {"static", "moving", "crowd", "ppo", "ppo-cbf"} <= set(names)
    steps, folders = plan(names, tmp_path, max_updates=3)
    outs = [s.out for s in steps]
    assert len(outs) == len(set(outs))  # the PPO baselines' shared `single` run is trained once
    runs = tmp_path / "runs"
    assert all(o.parent == runs for o in outs) and set(folders.values()) <= set(outs)
    for step in steps:
        argv = list(step.argv)
        assert argv[0] == "train" and argv[argv.index("--out") + 1] == str(step.out)
        assert int(argv[argv.index("--updates") + 1]) <= 3
        if "--init-actor" in argv:  # starts from a run an earlier step trains
            start = Path(argv[argv.index("--init-actor") + 1])
            assert start in outs[: outs.index(step.out)]
    by_out = {s.out: list(s.argv) for s in steps}
    start = lambda argv: Path(argv[argv.index("--init-actor") + 1])
    # `static`, `moving`, `crowd`, `ppo-cbf` and `ppo` were trained from nothing by the one default command.
    def lineage(out):  # the run, the run it started from, and so on back to the first
        runs = [out]
        while "--init-actor" in by_out[runs[-1]]:
            runs.append(start(by_out[runs[-1]]))
        return runs

    scenario = lambda out: by_out[out][by_out[out].index("--scenario") + 1]
    for name in ("static", "moving", "crowd", "ppo-cbf", "ppo"):
        assert lineage(folders[name]) == [folders[name]]
        assert scenario(folders[name]) == {"ppo-cbf": "obstacles", "ppo": "obstacles"}.get(name, name)
    ppo = by_out[folders["ppo"]]
    assert ppo[ppo.index("--safety") + 1] == "none" and ppo[ppo.index("--algo") + 1] == "ppo"
    uncapped, _ = plan(["single"], tmp_path)
    argv = list(uncapped[0].argv)
    assert argv[argv.index("--updates") + 1] == "160"  # the recorded command, unchanged


@pytest.mark.parametrize("command, message", [
    ("", "records no training command"),
    ("safeswarm eval --policy apf", "is not `safeswarm train"),
    ("safeswarm train --scenario single --init-actor pretrained:b", "starts from itself"),
    ("safeswarm train --scenario single --init-actor runs/elsewhere", "which its command does not train"),
])
def test_train_plan_refuses_recipes_it_cannot_follow(tmp_path, command, message):
    from safeswarm.errors import SafeSwarmError
    from safeswarm.report.recipes import plan

    recipes = {"a": command, "b": "safeswarm train --scenario single --init-actor pretrained:a"}
    with pytest.raises(SafeSwarmError, match=message):
        plan(["a"], tmp_path, origin_of=lambda n: {"command": recipes[n]})


@pytest.mark.slow
def test_train_step_runs_as_a_training_run_whose_policy_flies(tmp_path):
    import jax

    from safeswarm.env import LandingEnv
    from safeswarm.policies import resolve
    from safeswarm.report.recipes import plan, run
    from safeswarm.scenario import load

    steps, folders = plan(["single"], tmp_path, max_updates=1)
    run(steps, progress=False)
    metrics = [json.loads(line) for line in (folders["single"] / "metrics.jsonl").read_text().splitlines()]
    assert [m["update"] for m in metrics] == [1]
    env = LandingEnv(load("single"), 2)
    _, obs = env.reset(jax.random.key(0))
    assert resolve(str(folders["single"]), env)(jax.random.key(1), obs.local).shape == (2, 1, 3)


@pytest.mark.slow
@pytest.mark.heavy
def test_the_suite_spread_over_worker_processes_gives_one_processs_results(tmp_path):
    # `reproduce --jobs 2`: rows, PyBullet runs and recordings go to two spawned processes, each
    # with its own JAX; every episode depends on its key only, so the report's numbers must be
    # exactly one process's. The engines' fast-simulator figures are the SafeSwarm row's first
    # episodes, which must equal flying those episodes on their own.
    methods = [m for m in suite.METHODS if m.key in ("apf", "safeswarm")]
    plan = suite.Plan(episodes=6, seed=2, batch=4)
    one = suite.run_suite(plan, methods, ("static",), pybullet_episodes=2, out=tmp_path / "one", jobs=1,
                          progress=False)
    two = suite.run_suite(plan, methods, ("static",), pybullet_episodes=2, out=tmp_path / "two", jobs=2,
                          progress=False)
    assert [r.summary for r in one[0]] == [r.summary for r in two[0]]
    assert all(r.summary["episodes"] == 6 for r in one[0])
    assert one[1] == two[1] and [e["engine"] for e in one[1]] == ["fast simulator (JAX, crazyflow)", "PyBullet"]
    alone = suite._rows_task("static", ((suite.METHODS[0], "pretrained:static"),), replace(plan, episodes=2))[0]
    assert one[1][0]["summary"] == alone[0] and alone[2] is None
    assert [c for c, _ in one[2]] == [c for c, _ in two[2]] and all(p.is_file() for _, p in two[2])
    assert any(p.suffix == ".gif" for _, p in two[2])


@pytest.mark.slow
def test_without_safeswarm_the_figures_show_the_best_row(tmp_path):
    methods = [m for m in suite.METHODS if m.key in ("apf", "apf_cbf")]
    rows, engines, images = suite.run_suite(suite.Plan(episodes=4, seed=1, batch=4), methods, ("static",),
                                            pybullet_episodes=2, out=tmp_path, animate=False, progress=False)
    best = max(rows, key=lambda r: r.summary["success_rate"])
    assert [c for c, _ in images] == [f"static: 3D trajectories of evaluation episode 0, {best.method.label}"]
    assert images[0][1].is_file()
    fast = next(e for e in engines if e["engine"].startswith("fast"))  # SafeSwarm not among the rows: flown apart
    assert fast["summary"]["episodes"] == 2


def test_the_suite_flies_each_policy_at_the_speed_limit_it_learned(tmp_path):
    # One source for the speed: the policy's own policy.json (MARLander-style: 3 m/s), as `eval`
    # flies it; a retrained copy of the policy (a run folder) is read the same way.
    assert suite._flown("static", "pretrained:marlander-static").max_speed == 3.0
    assert suite._flown("static", "pretrained:static").max_speed == 1.0
    assert suite._flown("static", "apf").max_speed == 1.0
    from safeswarm.policies.pretrained import policy_folder

    run = tmp_path / "run"
    shutil.copytree(policy_folder("pretrained:static"), run)
    meta = json.loads((run / "policy.json").read_text())
    (run / "policy.json").write_text(json.dumps({**meta, "max_speed": 2.0}))
    assert suite._flown("static", str(run)).max_speed == 2.0
    env = suite._method_env("none", suite._flown("static", str(run)), 4)
    assert env.scenario.max_speed == 2.0 and env.safety is None
