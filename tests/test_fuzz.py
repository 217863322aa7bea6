"""Property-based fuzzing of every door (Hypothesis): scenario files, policy folders, swarm files
and argument lists, valid and broken, through the real command (`cli.main`, in this process so
that JAX starts once). For each case: exit 0 with sane output, or exit 2 with one line and
nothing written; never a traceback (an exception out of `main` fails the test), never a hang
(each case has a hard time limit), never a partial file. The examples are derandomised: CI flies
the same cases every time, and a failure names the one that broke.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import signal
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from safeswarm.cli import main
from safeswarm.deploy.faults import KINDS
from safeswarm.policies.pretrained import policy_folder
from safeswarm.scenario import BUILTINS, load, to_dict

CASE_LIMIT_S = 240  # a case that runs longer is a hang (the slowest valid ones compile a program)
FUZZ = settings(derandomize=True, deadline=None, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang(f"a case ran past {CASE_LIMIT_S} s")


def run(argv: list[str]) -> tuple[int, list[str], str]:
    """`safeswarm ARGV` in this process: (exit code, stderr's non-empty lines, stdout)."""
    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_LIMIT_S)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as e:  # argparse's own exit (its errors: 2, --help: 0)
                code = e.code if isinstance(e.code, int) else 2
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip() and "%|" not in ln]  # progress bars aside
    return code, lines, out.getvalue()


def refused_cleanly(code: int, lines: list[str], folder: Path, before: set[str]) -> None:
    assert code == 2, (code, lines)
    if currently_in_test_context():  # the statistics CI prints (`--hypothesis-show-statistics`)
        event("refused: " + " ".join(lines[0].split()[2:4]) if lines else "refused")
    assert len(lines) == 1 and lines[0].startswith("safeswarm"), lines
    assert "Traceback" not in lines[0]
    assert _files(folder) == before, f"a refused command wrote {_files(folder) - before}"


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


# -- hostile values ---------------------------------------------------------------------------
HOSTILE = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, -1, 0, -1e-9, 1e300, 2**70, -2**63, True, None, "", "x",
                     "1e3", [], [1], [1, 2, 3], {}, {"a": 1}, [[0, 0]], [math.nan, 1]]),
    st.integers(-10, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
)


def _paths(tree, prefix=()):
    """Every (path, value) of a nested dict/list document."""
    yield prefix, tree
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _paths(v, prefix + (i,))


def _replaced(tree, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: _replaced(tree[head], rest, value)}
    return [(_replaced(v, rest, value) if i == head else v) for i, v in enumerate(tree)]


def _deleted(tree, path):
    head, rest = path[0], path[1:]
    if not rest:
        return {k: v for k, v in tree.items() if k != head} if isinstance(tree, dict) else \
            [v for i, v in enumerate(tree) if i != head]
    return _replaced(tree, (head,), _deleted(tree[head], rest))


@st.composite
def mutated_document(draw, doc):
    """`doc` with one hostile change, as the text a user's file would hold: a value replaced, a
    key removed or added, or the text itself cut short or spoiled."""
    paths = [p for p, _ in _paths(doc) if p]
    how = draw(st.sampled_from(["value", "value", "value", "delete", "unknown", "cut", "bytes", "as-is"]))
    if how == "value":
        doc = _replaced(doc, draw(st.sampled_from(paths)), draw(HOSTILE))
    elif how == "delete":
        doc = _deleted(doc, draw(st.sampled_from(paths)))
    elif how == "unknown":
        doc = {**doc, draw(st.sampled_from(["speed", "drone", "rewards", "x"])): 1}
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True).encode()
    if how == "cut":
        text = text[: draw(st.integers(0, len(text)))]
    elif how == "bytes":
        at = draw(st.integers(0, max(len(text) - 1, 0)))
        text = text[:at] + draw(st.binary(min_size=1, max_size=6)) + text[at + 1:]
    return text


# -- scenario files ---------------------------------------------------------------------------
@pytest.mark.slow
@settings(FUZZ, max_examples=40)
@given(data=st.data(), name=st.sampled_from(sorted(BUILTINS)))
def test_fuzzed_scenario_files_are_checked_or_refused_in_one_line(data, name):
    text = data.draw(mutated_document(to_dict(load(name))))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = folder / "lab.yaml"
        path.write_bytes(text)
        before = _files(folder)
        code, lines, out = run(["scenario", "check", str(path)])
        if code == 0:
            event("valid")
            assert "valid" in out and _files(folder) == before, (out, lines)
        else:
            refused_cleanly(code, lines, folder, before)


# -- policy folders ---------------------------------------------------------------------------
@st.composite
def mutated_policy(draw, folder: Path):
    """A copy of the shipped `single` policy spoiled one way, in `folder`."""
    shutil.copytree(policy_folder("pretrained:single"), folder)
    meta_path = folder / "policy.json"
    meta = json.loads(meta_path.read_text())
    arrays = folder / meta["arrays"]
    how = draw(st.sampled_from(["meta", "meta", "json-text", "cut-arrays", "flip-arrays", "nan-arrays",
                                "no-arrays", "no-meta", "as-is"]))
    if how == "meta":
        key = draw(st.sampled_from(sorted(meta)))
        meta[key] = draw(HOSTILE)
        meta_path.write_text(json.dumps(meta))
        how = f"meta {key}={meta[key]!r}"
    elif how == "json-text":
        text = meta_path.read_bytes()
        meta_path.write_bytes(text[: draw(st.integers(0, len(text) - 1))])
    elif how == "cut-arrays":
        data = arrays.read_bytes()
        arrays.write_bytes(data[: draw(st.integers(0, len(data) - 1))])
    elif how == "flip-arrays":
        data = bytearray(arrays.read_bytes())
        at = draw(st.integers(0, len(data) - 1))
        data[at] ^= draw(st.integers(1, 255))
        arrays.write_bytes(bytes(data))
    elif how == "nan-arrays":
        with np.load(arrays) as z:
            spoiled = {k: z[k] for k in z.files}
        key = draw(st.sampled_from(sorted(k for k, v in spoiled.items() if v.dtype.kind == "f")))
        spoiled[key] = np.full_like(spoiled[key], draw(st.sampled_from([math.nan, math.inf])))
        with open(arrays, "wb") as f:
            np.savez(f, **spoiled)
    elif how == "no-arrays":
        arrays.unlink()
    elif how == "no-meta":
        meta_path.unlink()
    return how


@pytest.mark.slow
@settings(FUZZ, max_examples=25)
@given(data=st.data())
def test_fuzzed_policy_folders_fly_or_are_refused_in_one_line(data):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        how = data.draw(mutated_policy(folder / "policy"))
        before = _files(folder)
        result = folder / "result.json"
        code, lines, _ = run(["eval", "--policy", str(folder / "policy"), "--scenario", "single",
                              "--episodes", "2", "--quiet", "--json", str(result)])
        if code == 0:
            event(f"flew ({how})")
            assert how.split()[0] in ("meta", "flip-arrays", "as-is"), f"a {how} policy flew"
            figures = json.loads(result.read_text())
            assert 0.0 <= figures["success_rate"] <= 1.0
            assert _files(folder) == before | {"result.json"}
        else:
            refused_cleanly(code, lines, folder, before)


# -- swarm files: every flight ends on the ground ----------------------------------------------
SWARM = {
    "scenario": "single",
    "mocap": {"system": "mock", "timeout_s": 2},
    "max_speed": 0.5,
    "takeoff_s": 1.0,
    "geofence": {"low": [-3.0, -3.0, 0.0], "high": [3.0, 3.0, 2.0]},
    "interlocks": {"low_battery_v": 3.0},
    "drones": [{"uri": "sim://1", "model": "cf2x_T350", "body": "cf1", "pad": "pad1"}],
}


@pytest.mark.slow
@settings(FUZZ, max_examples=12)
@given(data=st.data())
def test_fuzzed_swarm_files_are_refused_before_arming_or_end_with_every_drone_down(data):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "lab.yaml").write_bytes(data.draw(mutated_document(SWARM)))
        before = _files(folder)
        code, lines, _ = run(["deploy", "--swarm", str(folder / "lab.yaml"), "--policy", "apf", "--sim",
                              "--duration", "1", "--out", str(folder / "flight")])
        if code == 0:
            event("flown")
            flight = json.loads((folder / "flight" / "flight.json").read_text())
            modes = [d["mode"] for d in flight["drones"]]
            assert modes and all(m in ("down", "stopped") for m in modes), modes
        else:
            refused_cleanly(code, lines, folder, before)


# -- argument lists ---------------------------------------------------------------------------
VALUES = st.one_of(st.sampled_from(["-1", "0", "1", "2", "nan", "inf", "-inf", "1e999", "2e9", str(2**70), "",
                                    "x", "static", "single", "pretrained:single", "pretrained:nope", "apf",
                                    "/proc/x", "/dev/null", "--", "-h"]),
                   st.text(alphabet=st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=6))
COMMANDS = {
    "eval": ["--policy", "--scenario", "--safety", "--episodes", "--seed", "--json", "--backend"],
    "scenario check": [],
    "scenario show": [],
    "record": ["--policy", "--scenario", "--episodes", "--seed", "--out"],
    "report": ["--out"],
    "train": ["--scenario", "--algo", "--safety", "--seed", "--out", "--lr", "--entropy", "--discount", "--epochs",
              "--minibatches", "--patience", "--time-limit", "--action-frame", "--critic", "--set", "--init-actor",
              "--hidden", "--gae-lambda", "--noise-correlation"],
    "bench env": ["--scenario", "--worlds", "--drones", "--seconds", "--json"],
    "bench filter": ["--scenario", "--batch", "--worlds", "--seconds", "--json"],
    "bench pybullet": ["--scenario", "--drones", "--workers", "--episodes", "--lockstep", "--fast-worlds", "--json"],
    "bench train": ["--scenario", "--safety", "--worlds", "--devices", "--seconds", "--rounds", "--critic", "--epochs",
                    "--init-actor", "--target", "--max-updates", "--json"],
    "bench learn": ["--scenario", "--seeds", "--target", "--max-updates", "--devices", "--safety", "--json"],
    "sweep": ["--scenario", "--algo", "--seeds", "--vary", "--updates", "--worlds", "--checkpoint-every", "--out",
              "--workers", "--devices-per-run"],
}
DRY = ("bench", "sweep")
"""Commands fuzzed with --dry-run appended: a valid case is checked whole and says what it would
run — a benchmark times, a sweep trains, for minutes — and runs nothing."""
TRAIN_TINY = ["--updates", "1", "--worlds", "8", "--rollout", "4", "--no-curriculum", "--devices", "1", "--quiet"]
"""Appended to every fuzzed `train` (argparse keeps the last of a flag): a valid case trains one
small update, so that it is work of seconds, not a run."""


@st.composite
def argument_list(draw):
    command = draw(st.sampled_from(sorted(COMMANDS)))
    argv = command.split()
    if command.startswith("scenario"):
        return argv + [draw(VALUES)]
    for flag in draw(st.lists(st.sampled_from(COMMANDS[command]), unique=True, max_size=4)):
        argv += [flag, draw(VALUES)]
    if command in ("eval", "record"):
        # Never more than a couple of episodes: a valid case flies them, and a big count is work, not a hang.
        argv = [a for a in argv] + ["--episodes", draw(st.sampled_from(["1", "2", "0", "-3", "x"]))]
    if command == "train":
        argv += TRAIN_TINY
    if command == "sweep":
        argv[1:1] = ["--out", "sweep"]  # required; a drawn --out comes later and wins
    if command.startswith(DRY):
        argv += ["--dry-run"]
    return argv


@contextlib.contextmanager
def in_own_folder(argv: list[str]):
    """`run(argv)` in a fresh folder of the case's own (relative paths and default output folders
    land there); a refusal is checked clean at once. Yields (exit code, stderr lines, folder)."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with contextlib.chdir(folder):
            code, lines, _ = run(argv)
        if code != 0:
            refused_cleanly(code, lines, folder, set())
        yield code, lines, folder


@pytest.mark.slow
@settings(FUZZ, max_examples=60)
@given(argv=argument_list())
def test_fuzzed_argument_lists_run_or_are_refused_in_one_line(argv):
    with in_own_folder(argv) as (code, lines, folder):
        if code == 0:
            event(f"ran: {argv[0]}")
            assert not any("Traceback" in ln for ln in lines), lines
            for p in folder.rglob("*"):  # whatever a valid case wrote is whole
                assert ".tmp" not in p.name, p
                if p.suffix == ".json":
                    json.loads(p.read_text())


LAB = str(Path(__file__).resolve().parents[1] / "examples" / "lab4.yaml")
FAULT_KINDS = [*KINDS, "gremlin"]  # every kind, and one that is none


@st.composite
def fault_text(draw):
    """KIND[:DRONE][=VALUE]@T with each part sometimes hostile."""
    kind = draw(st.sampled_from(FAULT_KINDS))
    drone = draw(st.sampled_from(["", ":0", ":3", ":9", ":-1", ":x"]))
    value = draw(st.one_of(st.just(""), VALUES.map(lambda v: "=" + v)))
    at = draw(st.one_of(st.sampled_from(["0.5", "0", "-1", "nan", "inf", "x", ""]), VALUES))
    return draw(st.sampled_from([f"{kind}{drone}{value}@{at}", f"{kind}{drone}{value}", draw(VALUES)]))


@pytest.mark.slow
@settings(FUZZ, max_examples=12)
@given(faults=st.lists(fault_text(), min_size=1, max_size=2))
def test_fuzzed_faults_are_refused_in_one_line_or_flown_to_the_ground(faults):
    """`deploy --sim --fault ...`: a malformed fault is one line and exit 2, nothing written; a
    valid one is flown (1 s of policy flight on the simulated clock) and every drone ends down or
    stopped, the simulated firmware with its motors off."""
    argv = ["deploy", "--swarm", LAB, "--sim", "--clock", "sim", "--duration", "1", "--out", "flight"]
    for f in faults:
        argv += ["--fault", f]
    with in_own_folder(argv) as (code, lines, folder):
        if code != 0:
            return
        event("flown")
        summary = json.loads((folder / "flight" / "flight.json").read_text())
        assert {d["mode"] for d in summary["drones"]} <= {"down", "stopped"}, summary["events"]
        assert all(e["firmware"] in ("idle", "stopped") for e in summary["sim_end"]), summary["sim_end"]
        assert len(summary["faults"]) == len(faults)


@pytest.mark.parametrize("argv", [["eval", "--episodes", "1", "--json", "/proc/x/y.json"],
                                  ["eval", "--episodes", "1", "--seed", str(2**70)],
                                  # Ray's client would retry for minutes: refused within seconds.
                                  ["sweep", "--ray-address", "127.0.0.1:1", "--updates", "1", "--out", "sw"],
                                  ["sweep", "--ray-address", "head", "--updates", "1", "--out", "sw"],
                                  ["bench", "env", "--seconds", "nan"], ["bench", "learn", "--target", "-1"],
                                  ["bench", "filter", "--json", "/proc/x/y.json"]])
def test_fixed_hostile_arguments_are_refused_before_any_work(argv, tmp_path):
    with contextlib.chdir(tmp_path):
        code, lines, _ = run(argv)
    refused_cleanly(code, lines, tmp_path, set())
