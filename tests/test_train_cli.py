"""`safeswarm train` killed with SIGKILL mid-run resumes and ends exactly as an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest


def train_args(updates: int = 8) -> list[str]:
    return ["train", "--scenario", "single", "--worlds", "16", "--rollout", "8", "--updates", str(updates),
            "--checkpoint-every", "2", "--quiet"]


ARGS = train_args()


def _cli(*args, **kw):
    code = "import sys; from safeswarm.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, **kw)


def _metrics(folder):
    lines = (folder / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(l).items() if k != "wall_s"} for l in lines]


def kill_after_checkpoint(proc, folder, update: int):
    """SIGKILL `proc` (a training run into `folder`) once its checkpoint holds `update` updates."""
    deadline = time.time() + 600
    while time.time() < deadline:
        ck = folder / "checkpoint.json"
        if ck.exists() and json.loads(ck.read_text())["update"] >= update:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return proc


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The metrics of ARGS run without interruption: what every interrupted run must resume to."""
    a = tmp_path_factory.mktemp("uninterrupted")
    assert _cli(*ARGS, "--out", str(a)).wait(timeout=600) == 0
    return _metrics(a)


@pytest.mark.slow
def test_kill_9_then_the_same_command_resumes(tmp_path, uninterrupted):
    b = tmp_path / "b"
    victim = kill_after_checkpoint(_cli(*ARGS, "--out", str(b)), b, 2)
    assert victim.returncode == -signal.SIGKILL
    assert json.loads((b / "checkpoint.json").read_text())["update"] < 8, "killed too late to test a resume"
    assert _cli(*ARGS, "--out", str(b)).wait(timeout=600) == 0
    assert _metrics(b) == uninterrupted
    assert not list(b.glob("*.tmp*"))


@pytest.mark.slow
def test_a_corrupt_checkpoint_is_one_line_and_exit_2(tmp_path):
    out = tmp_path / "run"
    assert _cli(*train_args(2), "--out", str(out)).wait(timeout=600) == 0
    for f in out.glob("checkpoint-*.npz"):
        f.write_bytes(b"\x00" * 100)
    p = _cli(*ARGS, "--out", str(out))
    _, err = p.communicate(timeout=600)
    assert p.returncode == 2
    lines = [l for l in err.decode().splitlines() if l.startswith("safeswarm:")]
    assert len(lines) == 1 and "corrupt" in lines[0], err.decode()[-500:]


@pytest.mark.slow
def test_marlander_trains_without_the_safety_layer_at_its_own_speed(tmp_path):
    from safeswarm.scenario import load
    from safeswarm.train.config import MARLANDER_MAX_SPEED, train_variant

    sc, safety = train_variant(load("static"), "marlander", None)
    assert safety == "none" and sc.max_speed == MARLANDER_MAX_SPEED == 3.0
    assert train_variant(load("static"), "mappo", None) == (load("static"), "cbf")
    # Asked for the barrier, it refuses in one line rather than training something else.
    p = _cli("train", "--algo", "marlander", "--safety", "cbf", "--out", str(tmp_path / "m"))
    _, err = p.communicate(timeout=300)
    lines = [l for l in err.decode().splitlines() if l.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "no safety layer" in lines[0], lines
    assert not (tmp_path / "m").exists()
    # A short run: its policy and config say how it flies.
    out = tmp_path / "run"
    assert _cli("train", "--algo", "marlander", *train_args(2)[1:], "--out", str(out)).wait(timeout=600) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["safety"] is None and config["scenario"]["max_speed"] == 3.0
    # Its own defaults (train.config.ALGO_DEFAULTS), recorded with the run.
    assert (config["train"]["critic"], config["train"]["noise_correlation"], config["train"]["time_limit"]) == (
        "specific", 0.9, "end")
    assert json.loads((out / "policy.json").read_text())["max_speed"] == 3.0
    # Evaluated, it flies the speed limit it learned, not the scenario's 1 m/s, and says so.
    from safeswarm.policies import as_flown

    assert as_flown(load("single"), str(out)).max_speed == 3.0
    assert as_flown(load("single"), "pretrained:single") == load("single") == as_flown(load("single"), "apf")
    p = _cli("eval", "--policy", str(out), "--scenario", "single", "--safety", "none", "--episodes", "2", "--quiet")
    text, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    assert "at up to 3 m/s (the policy's limit; the scenario's is 1)" in text.decode().splitlines()[0]


@pytest.mark.slow
@pytest.mark.heavy
def test_bench_train_times_each_critic_and_the_rollout_and_learner_alone(tmp_path):
    out = tmp_path / "bench.json"
    p = _cli("bench", "train", "--scenario", "single", "--worlds", "16", "--seconds", "0.5", "--devices", "1",
             "--critic", "agent", "world", "--epochs", "2", "--init-actor", "pretrained:single", "--rounds", "2",
             "--json", str(out))
    stdout, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    result = json.loads(out.read_text())
    assert result["init_actor"] == "pretrained:single"
    rows = result["throughput"]
    assert [r["critic"] for r in rows] == ["agent", "world"] and [r["epochs"] for r in rows] == [2, 2]
    for r in rows:
        assert r["agent_steps_per_s"] == r["worlds"] * r["rollout"] * 1 / r["update_s"]
        # Two rounds, each configuration timed in each: the headline is their median, the best beside it.
        assert len(r["update_s_rounds"]) == 2 and r["update_s"] == sum(r["update_s_rounds"]) / 2
        assert r["best_agent_steps_per_s"] == r["worlds"] * r["rollout"] / min(r["update_s_rounds"])
        assert 0 < r["rollout_s"] and 0 < r["learn_s"] and 0 < r["update_s"]
    printed = stdout.decode()
    assert "actor from pretrained:single" in printed
    assert "agent critic, mlp actor, 1 device(s), 2 epochs" in printed and "world critic, mlp actor, 1 device(s), 2 epochs" in printed
    assert printed.count("rollout alone") == 2 and printed.count("learner alone") == 2


@pytest.mark.slow
@pytest.mark.heavy
def test_bench_learn_reports_each_scenario_and_seed_and_refuses_bad_input(tmp_path):
    out = tmp_path / "learn.json"
    p = _cli("bench", "learn", "--scenario", "single", "--seeds", "0", "1", "--max-updates", "2", "--target", "0.99",
             "--devices", "1", "--quiet", "--json", str(out))
    stdout, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    runs = json.loads(out.read_text())["runs"]
    assert [(r["scenario"], r["seed"], r["reached"], r["updates"]) for r in runs] == [("single", 0, False, 2),
                                                                                   ("single", 1, False, 2)]
    assert stdout.decode().count("NOT reached after 2 updates") == 2
    for bad, word in [(["--target", "1.5"], "--target"), (["--json", str(tmp_path)], "is a folder")]:
        p = _cli("bench", "learn", "--scenario", "single", "--devices", "1", *bad)
        _, err = p.communicate(timeout=300)
        lines = [l for l in err.decode().splitlines() if l.strip()]
        assert p.returncode == 2 and len(lines) == 1 and word in lines[0], lines


def test_a_wrong_curriculum_field_is_one_line_and_nothing_is_written(tmp_path):
    for bad, word in [(["--patience", "-1"], "patience")]:
        p = _cli("train", "--scenario", "single", *bad, "--out", str(tmp_path / "r"))
        _, err = p.communicate(timeout=300)
        lines = [l for l in err.decode().splitlines() if l.strip()]
        assert p.returncode == 2 and len(lines) == 1 and word in lines[0], lines
        assert not (tmp_path / "r").exists()


CRASH_IN_WRITE = """
import os, signal, sys
import safeswarm.files as files
real, calls = files.write_atomic, [0]
def crashing(path, write):
    calls[0] += 1
    if calls[0] == int(sys.argv[1]):  # this write: its temporary is written, then the process dies
        write(path.with_name(f"{path.stem}.tmp-{os.getpid()}{path.suffix}"))
        os.kill(os.getpid(), signal.SIGKILL)
    return real(path, write)
files.write_atomic = crashing
from safeswarm.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.slow
def test_killed_in_the_middle_of_writing_a_checkpoint_the_same_command_resumes_exactly(tmp_path, uninterrupted):
    b = tmp_path / "b"
    # Each checkpoint writes its arrays, then its JSON (`policies.checkpoint.save`): die between
    # the two halves of a later checkpoint — the new arrays on disk, the JSON still the old one.
    for nth in (7, 5):  # the second in the resumed run, which writes fewer
        victim = subprocess.run([sys.executable, "-c", CRASH_IN_WRITE, str(nth), *ARGS, "--out", str(b)],
                                capture_output=True, timeout=600)
        assert victim.returncode == -signal.SIGKILL, victim.stderr.decode()[-500:]
    assert _cli(*ARGS, "--out", str(b)).wait(timeout=600) == 0
    assert _metrics(b) == uninterrupted


def test_ctrl_c_stops_a_command_within_seconds_with_130_and_no_output(tmp_path):
    out = tmp_path / "result.json"
    p = subprocess.Popen([sys.executable, "-m", "safeswarm", "eval", "--policy", "pretrained:static", "--scenario",
                          "static", "--episodes", "100000", "--json", str(out)], stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), cwd=tmp_path)
    # Interrupted mid-flight: once the episodes' progress bar has started.
    seen = ""
    while "episodes:" not in seen:
        char = p.stderr.read(1)
        assert char, f"the evaluation ended before it started: {seen[-500:]}"
        seen += char
    p.send_signal(signal.SIGINT)
    start = time.monotonic()
    rest = p.communicate(timeout=120)[1]
    waited = time.monotonic() - start
    assert p.returncode == 130
    assert waited < 10, f"Ctrl-C took {waited:.1f} s"
    assert (seen + rest).strip().splitlines()[-1].endswith("safeswarm: interrupted")
    assert list(tmp_path.iterdir()) == []  # no result, no temporary


def test_an_interrupted_command_ends_its_worker_processes_too():
    """`reproduce --jobs` computes in a process pool; a SIGINT sent to the command alone (not a
    terminal's to the whole group) must not leave its workers running, orphaned."""
    import multiprocessing

    from safeswarm.cli.app import _end_children

    worker = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(120,))
    worker.start()
    _end_children()
    worker.join(timeout=10)
    assert not worker.is_alive() and worker.exitcode == -signal.SIGTERM


def test_td3_has_its_own_defaults_and_flags_still_win():
    """TD3 at one gradient step per transition unless told otherwise; other learners unchanged."""
    from safeswarm.cli.app import build_parser
    from safeswarm.cli.train import _train_setup

    parser = build_parser()
    _, _, td3, _ = _train_setup(parser.parse_args(["train", "--algo", "td3", "--scenario", "obstacles"]))
    assert (td3.worlds, td3.rollout, td3.epochs) == (64, 64, 64)
    _, _, told, _ = _train_setup(parser.parse_args(["train", "--algo", "td3", "--scenario", "obstacles",
                                                    "--worlds", "16", "--epochs", "16"]))
    assert (told.worlds, told.rollout, told.epochs) == (16, 64, 16)
    _, _, ppo, _ = _train_setup(parser.parse_args(["train", "--algo", "ppo", "--scenario", "obstacles"]))
    assert (ppo.worlds, ppo.rollout, ppo.epochs) == (1024, 16, 4)
    _, _, mar, _ = _train_setup(parser.parse_args(["train", "--algo", "marlander", "--scenario", "static"]))
    assert (mar.critic, mar.noise_correlation, mar.time_limit) == ("specific", 0.9, "end")
    _, _, told, _ = _train_setup(parser.parse_args(["train", "--algo", "marlander", "--scenario", "static", "--critic",
                                                    "agent", "--noise-correlation", "0", "--time-limit", "bootstrap"]))
    assert (told.critic, told.noise_correlation, told.time_limit) == ("agent", 0.0, "bootstrap")
    _, _, mappo, _ = _train_setup(parser.parse_args(["train", "--scenario", "static"]))
    assert (mappo.critic, mappo.noise_correlation, mappo.time_limit) == ("agent", 0.0, "bootstrap")
