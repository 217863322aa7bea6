"""Every hostile-input family named in issue 27 (both of its tries), each as one concrete case
through the installed `safeswarm` command in a fresh folder: it must exit 2 with one line on
stderr naming the problem and leave nothing behind (Ctrl-C: exit 130 and one line). Prints a
table and exits 1 if any case fails.

    python scripts/hostile_families.py [--only SUBSTRING] [--json FILE]

The fuzz suite (tests/test_fuzz.py) and each module's tests cover these families by property
or fixed case; this is the families' own roll-call, written from the issue's list.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
EXE = str(Path(sys.executable).with_name("safeswarm"))
LIMIT_S = 180


def _scenario(tmp: Path, change, text: str | None = None, name: str = "s.yaml") -> str:
    from safeswarm.scenario import load, to_dict

    doc = to_dict(load("static"))
    change(doc)
    (tmp / name).write_text(text if text is not None else yaml.safe_dump(doc))
    return name


def _swarm(tmp: Path, change) -> str:
    doc = yaml.safe_load((ROOT / "examples" / "lab4.yaml").read_text())
    change(doc)
    (tmp / "swarm.yaml").write_text(yaml.safe_dump(doc))
    return "swarm.yaml"


def _policy(tmp: Path, change_meta=None, nan=False) -> str:
    import numpy as np

    from safeswarm.policies.pretrained import policy_folder

    dst = tmp / "pol"
    shutil.copytree(policy_folder("pretrained:single"), dst)
    if change_meta is not None:
        meta = json.loads((dst / "policy.json").read_text())
        (dst / "policy.json").write_text(json.dumps(change_meta(meta)))
    if nan:
        npz = next(dst.glob("*.npz"))
        arrays = dict(np.load(npz, allow_pickle=False))
        first = next(iter(arrays))
        arrays[first] = np.full_like(arrays[first], np.nan)
        np.savez(npz, **arrays)
    return "pol"


def _set(path: str, value):
    def change(doc):
        node = doc
        *head, last = path.split(".")
        for k in head:
            node = node[k]
        node[last] = value
    return change


def _raw(tmp: Path, name: str, data: bytes) -> str:
    (tmp / name).write_bytes(data)
    return name


def _metrics(tmp: Path, text: bytes) -> str:
    run = tmp / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_bytes(text)
    return "run"


def _nested(depth: int) -> str:
    return "a: " + "[" * depth + "]" * depth + "\n"


# (family, first or second try, how to make the input in the folder -> argv)
CASES = [
    # first try: hangs
    ("a layout too crowded: 5000 drones", 1, lambda t: ["scenario", "check", _scenario(t, _set("drones.count", 5000))]),
    ("a layout too crowded: 5000 obstacles", 1, lambda t: ["scenario", "check", _scenario(t, _set("obstacles.cylinders", 5000))]),
    ("a layout too crowded: 5000 pedestrians", 1, lambda t: ["scenario", "check", _scenario(t, _set("pedestrians.count", 5000))]),
    # first try: non-finite and absurd values
    ("max_speed: .inf", 1, lambda t: ["scenario", "check", _scenario(t, _set("max_speed", float("inf")))]),
    ("time_limit: .inf, flown by eval", 1, lambda t: ["eval", "--scenario", _scenario(t, _set("time_limit", float("inf"))),
                                                      "--policy", "hover", "--episodes", "2"]),
    ("a NaN reward weight", 1, lambda t: ["scenario", "check", _scenario(t, _set("reward.lam", float("nan")))]),
    ("a NaN pad position", 1, lambda t: ["scenario", "check", _scenario(
        t, lambda d: (d["pads"].update(positions=[[float("nan"), 0.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0]]),))]),
    ("an action latency longer than the episode", 1,
     lambda t: ["scenario", "check", _scenario(t, _set("sensing.action_latency", 10_000))]),
    ("a duplicated YAML key", 1, lambda t: ["scenario", "check", _scenario(t, lambda d: None, text="name: a\nname: b\n")]),
    ("--devices beyond the machine", 1, lambda t: ["train", "--scenario", "single", "--devices", "64", "--out", "r"]),
    # first try: tracebacks
    ("a scenario file that is not UTF-8", 1, lambda t: ["scenario", "check", _raw(t, "s.yaml", b"name: \xff\xfe\n")]),
    ("YAML nested thousands deep", 1, lambda t: ["scenario", "check", _scenario(t, lambda d: None, text=_nested(5000))]),
    ("--seed -1", 1, lambda t: ["eval", "--policy", "hover", "--episodes", "1", "--seed", "-1"]),
    ("--seed beyond 64 bits", 1, lambda t: ["eval", "--policy", "hover", "--episodes", "1", "--seed", str(2**70)]),
    ("policy.json that is a list", 1,
     lambda t: ["eval", "--policy", _policy(t, lambda m: [m]), "--scenario", "single", "--episodes", "1"]),
    ("policy.json with a string for a number", 1, lambda t: ["eval", "--policy", _policy(t, lambda m: {**m, "max_speed": "fast"}),
                                                            "--scenario", "single", "--episodes", "1"]),
    # first try: late failure
    ("--json to an unwritable path", 1, lambda t: ["eval", "--policy", "hover", "--episodes", "1", "--json", "/proc/x/y.json"]),
    ("--json to a directory", 1, lambda t: (t / "adir").mkdir() or ["eval", "--policy", "hover", "--episodes", "1", "--json", "adir"]),
    ("a policy whose arrays hold NaN", 1,
     lambda t: ["eval", "--policy", _policy(t, nan=True), "--scenario", "single", "--episodes", "1"]),
    # second try: the station
    ("deploy --duration -5", 2, lambda t: ["deploy", "--sim", "--swarm", str(ROOT / "examples/lab4.yaml"), "--policy",
                                           "pretrained:static", "--duration", "-5", "--out", "fl"]),
    ("deploy --duration nan", 2, lambda t: ["deploy", "--sim", "--swarm", str(ROOT / "examples/lab4.yaml"), "--policy",
                                            "pretrained:static", "--duration", "nan", "--out", "fl"]),
    ("swarm takeoff_s: .nan", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, _set("takeoff_s", float("nan"))),
                                            "--policy", "pretrained:static", "--out", "fl"]),
    ("swarm takeoff_s negative", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, _set("takeoff_s", -1.0)),
                                               "--policy", "pretrained:static", "--out", "fl"]),
    ("swarm takeoff_s infinite", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, _set("takeoff_s", float("inf"))),
                                               "--policy", "pretrained:static", "--out", "fl"]),
    ("interlocks.low_battery_v: .nan", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, lambda d: d.update(
        interlocks={"low_battery_v": float("nan")})), "--policy", "pretrained:static", "--out", "fl"]),
    ("mocap.timeout_s: .nan", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, lambda d: d["mocap"].update(
        timeout_s=float("nan"))), "--policy", "pretrained:static", "--out", "fl"]),
    ("two drones sent to one pad", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, lambda d: d["drones"][1].update(
        pad="pad1")), "--policy", "pretrained:static", "--out", "fl"]),
    ("an obstacle tracked by a body", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, lambda d: d["obstacles"].append(
        {"kind": "cylinder", "body": "nothing", "radius": 0.2, "height": 2.0})), "--policy", "pretrained:static", "--out", "fl"]),
    ("policy_hz not dividing the physics rate", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, _set("policy_hz", 37)),
                                                              "--policy", "pretrained:static", "--out", "fl"]),
    ("an infinite geofence", 2, lambda t: ["deploy", "--sim", "--swarm", _swarm(t, lambda d: d["geofence"].update(
        high=[float("inf"), 4.0, 2.0])), "--policy", "pretrained:static", "--out", "fl"]),
    ("deploy --policy random", 2, lambda t: ["deploy", "--sim", "--swarm", str(ROOT / "examples/lab4.yaml"), "--policy",
                                             "random", "--out", "fl"]),
    ("--sim-link crtp without --sim", 2, lambda t: ["deploy", "--swarm", str(ROOT / "examples/lab4.yaml"), "--policy",
                                                    "pretrained:static", "--sim-link", "crtp", "--out", "fl"]),
    ("a swarm file that is not UTF-8", 2, lambda t: ["deploy", "--sim", "--swarm", _raw(t, "swarm.yaml", b"scenario: \xff\n"),
                                                     "--policy", "pretrained:static", "--out", "fl"]),
    # second try: output paths
    ("deploy --out /proc/x", 2, lambda t: ["deploy", "--sim", "--swarm", str(ROOT / "examples/lab4.yaml"), "--policy",
                                           "pretrained:static", "--duration", "1", "--out", "/proc/x"]),
    ("record --out /proc/x", 2, lambda t: ["record", "--policy", "hover", "--episodes", "1", "--out", "/proc/x"]),
    ("reproduce --out /proc/x", 2, lambda t: ["reproduce", "--quick", "--out", "/proc/x"]),
    ("report --out /proc/x", 2, lambda t: ["report", str(ROOT / "src/safeswarm/pretrained/static"), "--out", "/proc/x"]),
    ("record with a bad policy leaves no folder", 2, lambda t: ["record", "--policy", "nowhere", "--episodes", "1", "--out", "rec"]),
    ("bench --json to an unwritable place", 2, lambda t: ["bench", "env", "--seconds", "1", "--json", "/proc/x/y.json"]),
    # second try: bench
    ("bench --seconds nan", 2, lambda t: ["bench", "env", "--seconds", "nan"]),
    ("bench --seconds inf", 2, lambda t: ["bench", "env", "--seconds", "inf"]),
    ("bench --seconds negative", 2, lambda t: ["bench", "env", "--seconds", "-1"]),
    ("bench --worlds 1000000000", 2, lambda t: ["bench", "env", "--worlds", "1000000000"]),
    ("bench learn --target nan", 2, lambda t: ["bench", "learn", "--target", "nan"]),
    ("bench learn --target negative", 2, lambda t: ["bench", "learn", "--target", "-0.5"]),
    # second try: more tracebacks
    ("a metrics.jsonl that is not UTF-8", 2, lambda t: ["report", _metrics(t, b'{"update": 1}\n\xff\xfe\n'), "--out", "rep"]),
    ("a string in metrics.jsonl", 2, lambda t: ["report", _metrics(t, b'{"update": 1, "reward": "x", "agent_steps": 1}\n'),
                                                "--out", "rep"]),
    ("record --seed 2**70", 2, lambda t: ["record", "--policy", "hover", "--episodes", "1", "--seed", str(2**70), "--out", "rec"]),
    ("reproduce --seed 2**70", 2, lambda t: ["reproduce", "--quick", "--seed", str(2**70), "--out", "rep"]),
    ("record --episodes 10**12", 2, lambda t: ["record", "--policy", "hover", "--episodes", str(10**12), "--out", "rec"]),
]

INTERRUPTS = [
    ("Ctrl-C on eval --json", ["eval", "--policy", "pretrained:static", "--episodes", "5000", "--json", "e.json"]),
    ("Ctrl-C on reproduce", ["reproduce", "--quick", "--out", "rep"]),
]


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.strip() and "%|" not in ln]


def refused(name: str, make) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        argv = make(tmp)
        before = _files(tmp)
        t0 = time.monotonic()
        try:
            p = subprocess.run([EXE, *argv], cwd=tmp, capture_output=True, text=True, timeout=LIMIT_S)
            code, err = p.returncode, p.stderr
        except subprocess.TimeoutExpired:
            code, err = None, f"ran past {LIMIT_S} s"
        lines = _lines(err)
        left = sorted(_files(tmp) - before) + sorted(p for p in _files(tmp) if "MUJOCO_LOG" in p)
        ok = code == 2 and len(lines) == 1 and lines[0].startswith("safeswarm") and not left
        return dict(family=name, ok=ok, code=code, seconds=round(time.monotonic() - t0, 1),
                    message=lines[0] if len(lines) == 1 else " | ".join(lines)[-300:], left=left)


def interrupted(name: str, argv: list[str], after_s: float = 25.0) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        p = subprocess.Popen([EXE, *argv], cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        time.sleep(after_s)
        t0 = time.monotonic()
        os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to the whole process group
        try:
            _, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        took = time.monotonic() - t0
        lines = _lines(err)
        left = sorted(_files(tmp))
        ok = p.returncode == 130 and took < 3.0 and lines[-1:] == ["safeswarm: interrupted"] and not left
        return dict(family=name, ok=ok, code=p.returncode, seconds=round(took, 2),
                    message=lines[-1] if lines else "", left=left)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="run only the families whose name holds this")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    if args.json:
        from safeswarm.cli.common import check_writable
        from safeswarm.errors import SafeSwarmError

        try:  # refused before the roll-call's minutes, as the commands it calls refuse theirs
            check_writable(args.json)
        except SafeSwarmError as e:
            print(f"hostile_families: {e}", file=sys.stderr)
            return 2
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    rows = []
    jobs = [(refused, n, m) for n, _, m in CASES] + [(interrupted, n, a) for n, a in INTERRUPTS]
    jobs = [(fn, n, x) for fn, n, x in jobs if args.only in n]
    for fn, n, x in jobs:
        r = fn(n, x)
        rows.append(r)
        print(f"{'ok  ' if r['ok'] else 'FAIL'} {r['family']:<45} exit {r['code']} ({r['seconds']} s): {r['message'][:110]}"
              + (f"  left: {r['left']}" if r["left"] else ""), flush=True)
    bad = [r for r in rows if not r["ok"]]
    print(f"{len(rows) - len(bad)} of {len(rows)} families refused cleanly")
    if args.json:
        from safeswarm.files import write_text_atomic

        write_text_atomic(Path(args.json), json.dumps(rows, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
