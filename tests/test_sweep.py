"""`safeswarm sweep`: the grid, its bad input, and two tiny runs on a local Ray cluster, one of
them killed and resumed."""

from __future__ import annotations

import json

import pytest

from safeswarm.errors import SafeSwarmError
from safeswarm.train import sweep
from test_train_cli import _cli, _metrics, kill_after_checkpoint


def test_the_grid_is_every_combination_with_a_folder_each(tmp_path):
    runs = sweep.plan(["static", "examples/six-obstacles.yaml"], ["mappo", "marlander"],
                      ["lr=1e-3,3e-4", "drones.start_distance=[1,2],[2,3]"], [0, 1], tmp_path)
    assert len(runs) == 2 * 2 * 2 * 2 * 2 and len({r.out for r in runs}) == len(runs)
    r = runs[0]
    assert r.out.parent == tmp_path and r.out.name == "static-mappo-lr=1e-3_start_distance=1+2-s0"
    argv = r.argv(["--updates", "5"], 1)
    assert argv[argv.index("--lr") + 1] == "1e-3" and "drones.start_distance=[1, 2]" in argv
    assert argv[argv.index("--devices") + 1] == "1" and argv[-2:] == ["--set", "drones.start_distance=[1, 2]"]
    assert runs[-1].out.name.startswith("six-obstacles-marlander-")
    for bad, word in [("lr", "expected NAME=V1"), ("lr=", "expected NAME=V1"), ("lr=[1,", "not a YAML list"),
                      ("lr=1e-3,1e-3", "twice")]:
        with pytest.raises(SafeSwarmError, match=word):
            sweep.plan(["static"], ["mappo"], [bad], [0], tmp_path)


def test_a_wrong_field_in_any_run_is_one_line_before_anything_is_written(tmp_path):
    for vary, word in [("reward.nope=1,2", "reward.nope"), ("lr=1e-3,-1", "lr"),
                       ("drones.count=4,0", "drones.count")]:
        p = _cli("sweep", "--scenario", "single", "--seeds", "0", "--vary", vary, "--out", str(tmp_path / "s"))
        _, err = p.communicate(timeout=300)
        lines = [l for l in err.decode().splitlines() if l.strip()]
        assert p.returncode == 2 and len(lines) == 1 and word in lines[0], lines
        assert not (tmp_path / "s").exists()


def test_a_dry_run_prints_every_runs_command_and_starts_nothing(tmp_path):
    p = _cli("sweep", "--scenario", "single", "--seeds", "0", "1", "--vary", "lr=1e-3,3e-4", "--out",
             str(tmp_path / "s"), "--dry-run")
    out, _ = p.communicate(timeout=300)
    commands = [line.strip() for line in out.decode().splitlines() if line.strip().startswith("safeswarm train")]
    assert p.returncode == 0 and len(commands) == 4 and not (tmp_path / "s").exists()
    assert all(f"--out {tmp_path / 's'}/single-mappo-lr=" in c for c in commands)


TINY = ["--worlds", "16", "--updates", "4", "--checkpoint-every", "1"]


@pytest.mark.slow
def test_two_runs_on_a_local_ray_cluster_and_a_killed_one_resumes(tmp_path):
    root = tmp_path / "sweep"
    victim = root / "single-mappo-s1"
    # Seed 1's run, killed with SIGKILL after its second checkpoint.
    argv = sweep.plan(["single"], ["mappo"], [], [1], root)[0].argv(TINY, 1)
    kill_after_checkpoint(_cli(*argv), victim, 2)
    assert json.loads((victim / "checkpoint.json").read_text())["update"] < 4, "killed too late to test a resume"
    # The sweep runs seed 0 afresh and resumes seed 1, on a local Ray cluster of two CPUs.
    p = _cli("sweep", "--scenario", "single", "--seeds", "0", "1", *TINY, "--workers", "2", "--out", str(root),
             "--quiet")
    out, err = p.communicate(timeout=900)
    assert p.returncode == 0, err.decode()[-3000:]
    rows = json.loads((root / "sweep.json").read_text())
    assert len(rows) == 1 and [r["seed"] for r in rows[0]["runs"]] == [0, 1]
    assert all(r["updates"] == 4 and r["returncode"] == 0 for r in rows[0]["runs"])
    assert "| single | mappo | – | 2 |" in (root / "sweep.md").read_text()
    assert "| single | mappo | – | 2 |" in out.decode()
    # The resumed run ends exactly as an uninterrupted one.
    straight = tmp_path / "straight"
    argv[argv.index("--out") + 1] = str(straight)
    assert _cli(*argv).wait(timeout=600) == 0
    assert _metrics(victim) == _metrics(straight)


def test_every_train_option_a_sweep_may_vary_is_a_flag_of_train():
    import argparse

    from safeswarm.cli import build_parser
    from safeswarm.train.sweep import TRAIN_OPTIONS

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    flags = {s for action in sub.choices["train"]._actions for s in action.option_strings}
    assert {f"--{name}" for name in TRAIN_OPTIONS} <= flags, {f"--{n}" for n in TRAIN_OPTIONS} - flags
