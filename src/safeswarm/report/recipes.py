"""`reproduce --train`: every shipped policy retrained from the command recorded beside it.

A shipped policy's origin.json holds the exact command that trained it: one or more
`safeswarm train ...` joined by ` && `. A plan rewrites those commands into a folder of its own:
every run goes under ROOT/runs/, an `--init-actor pretrained:NAME` becomes NAME's retrained run
(planned first), and an `--init-actor` naming an earlier run of the same command follows that
run. The steps run as subprocesses — each its own JAX, so `--devices` takes effect — and each is
an ordinary training run, so an interrupted `--train` resumes where it stopped.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from safeswarm.errors import SafeSwarmError
from safeswarm.policies.pretrained import PREFIX, origin


@dataclass(frozen=True)
class Step:
    argv: tuple[str, ...]  # the arguments after `safeswarm`
    out: Path


def _options(argv: list[str]) -> dict[str, int]:
    """Where each `--flag value` option's value sits in argv."""
    return {a: i + 1 for i, a in enumerate(argv) if a.startswith("--") and i + 1 < len(argv)
            and not argv[i + 1].startswith("--")}


def _set(argv: list[str], flag: str, value: str) -> None:
    at = _options(argv).get(flag)
    if at is None:
        argv += [flag, value]
    else:
        argv[at] = value


def plan(names: list[str], root: Path, max_updates: int | None = None, origin_of=origin
         ) -> tuple[list[Step], dict[str, Path]]:
    """The training steps for the shipped policies `names`, in the order they must run, and the
    run folder that will hold each one's retrained policy. `max_updates` caps every step's
    updates (a smoke run of the whole pipeline; its policies are undertrained). `origin_of(name)`
    reads a policy's origin.json."""
    runs = root / "runs"
    steps: dict[Path, Step] = {}
    policy: dict[str, Path] = {}

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if name in policy:
            return
        if name in chain:
            raise SafeSwarmError(f"--train: {PREFIX}{name} starts from itself ({' -> '.join(chain + (name,))})")
        command = origin_of(name).get("command", "")
        if not command.strip():
            raise SafeSwarmError(f"--train: {PREFIX}{name}'s origin.json records no training command")
        renamed: dict[str, Path] = {}  # an --out of this command -> its folder under ROOT/runs
        out = None
        for segment in command.split(" && "):
            argv = shlex.split(segment)
            if argv[:2] != ["safeswarm", "train"]:
                raise SafeSwarmError(f"--train: {PREFIX}{name}'s command is not `safeswarm train ...`: {segment!r}")
            argv = argv[1:]
            opts = _options(argv)
            given_out = argv[opts["--out"]] if "--out" in opts else None
            out = runs / (Path(given_out).name if given_out else name)
            _set(argv, "--out", str(out))
            if given_out:
                renamed[given_out] = out
            if "--init-actor" in opts:
                start = argv[opts["--init-actor"]]
                if start.startswith(PREFIX):
                    visit(start[len(PREFIX):], chain + (name,))
                    argv[opts["--init-actor"]] = str(policy[start[len(PREFIX):]])
                elif start in renamed:
                    argv[opts["--init-actor"]] = str(renamed[start])
                else:
                    raise SafeSwarmError(f"--train: {PREFIX}{name} starts from {start}, which its command "
                                         "does not train")
            if max_updates is not None:
                recorded = int(argv[opts["--updates"]]) if "--updates" in opts else max_updates
                _set(argv, "--updates", str(min(recorded, max_updates)))
            step = Step(tuple(argv), out)
            if steps.get(out, step) != step:
                raise SafeSwarmError(f"--train: two recipes train {out} differently")
            steps[out] = step
        policy[name] = out

    for n in names:
        visit(n, ())
    return list(steps.values()), policy


def run(steps: list[Step], progress: bool = True) -> None:
    """Each step as `python -m safeswarm ...`; a failing step stops the plan with its command."""
    for i, step in enumerate(steps, 1):
        argv = list(step.argv) + ([] if progress else ["--quiet"])
        if progress:
            print(f"  train {i}/{len(steps)}: safeswarm {shlex.join(step.argv)}", flush=True)
        done = subprocess.run([sys.executable, "-m", "safeswarm", *argv], check=False,
                              stdout=None if progress else subprocess.DEVNULL)
        if done.returncode != 0:
            raise SafeSwarmError(f"--train: step {i} failed (exit {done.returncode}): safeswarm {shlex.join(step.argv)}")
