"""`safeswarm sweep`: a grid of training runs (scenarios x algorithms x varied values x seeds) as
Ray tasks, each an ordinary resumable run folder, and a summary over seeds at the end.

Each task runs `safeswarm train` in a process of its own (its own JAX and XLA device set-up,
and a crash or kill of one run leaves the others alone). Rerunning the same sweep resumes every
unfinished run from its checkpoint and leaves finished ones as they are.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import subprocess
import sys
from dataclasses import dataclass
from itertools import product
from pathlib import Path

import yaml

from safeswarm.errors import SafeSwarmError
from safeswarm.files import json_safe, write_text_atomic

TRAIN_OPTIONS = ("lr", "epochs", "minibatches", "rollout", "worlds", "critic", "patience", "updates",
                 "action-frame", "safety", "time-limit", "entropy", "discount", "noise-correlation", "gae-lambda")
"""`--vary` names that are `safeswarm train` options; any other name is a scenario field (`--set`)."""


@dataclass(frozen=True)
class SweepRun:
    scenario: str
    algo: str
    values: tuple[tuple[str, str], ...]  # (name, value as given) of each varied name
    seed: int
    out: Path

    @property
    def cell(self) -> tuple:
        """What the seeds of one grid point share."""
        return (self.scenario, self.algo, self.values)

    def argv(self, common: list[str], devices: int) -> list[str]:
        args = ["train", "--scenario", self.scenario, "--algo", self.algo, "--seed", str(self.seed),
                "--out", str(self.out), "--devices", str(devices), "--quiet", *common]
        for name, value in self.values:
            args += [f"--{name}", value] if name in TRAIN_OPTIONS else ["--set", f"{name}={value}"]
        return args


def parse_vary(text: str) -> tuple[str, list[str]]:
    """`NAME=V1,V2,...` -> (NAME, [V1, V2, ...]); the values are read as a YAML flow list, so a
    value may itself be a list: `drones.start_distance=[1,2],[2,3]`."""
    name, sep, values = text.partition("=")
    if not sep or not name or not values:
        raise SafeSwarmError(f"--vary {text!r}: expected NAME=V1,V2,... (e.g. lr=1e-3,3e-4)")
    try:
        items = yaml.safe_load(f"[{values}]")
    except yaml.YAMLError as e:
        raise SafeSwarmError(f"--vary {name}: values {values!r} are not a YAML list ({e.problem})") from None
    if not items:
        raise SafeSwarmError(f"--vary {name}: no values")
    flow = [json.dumps(v) if isinstance(v, (list, dict)) else str(v) for v in items]
    if len(set(flow)) != len(flow):
        raise SafeSwarmError(f"--vary {name}: a value is given twice")
    return name.lstrip("-"), flow


def _label(values: tuple[tuple[str, str], ...]) -> str:
    text = "_".join(f"{n.split('.')[-1]}={v}" for n, v in values)
    return re.sub(r"[^A-Za-z0-9=._+-]", "", re.sub(r",\s*", "+", text))  # [1, 2] -> 1+2


def plan(scenarios: list[str], algos: list[str], vary: list[str], seeds: list[int], root: Path) -> list[SweepRun]:
    axes = [parse_vary(v) for v in vary]
    names = [n for n, _ in axes]
    if len(set(names)) != len(names):
        raise SafeSwarmError("--vary: a name is varied twice")
    runs = []
    for scenario, algo, combo, seed in product(scenarios, algos, product(*[vals for _, vals in axes]), seeds):
        values = tuple(zip(names, combo))
        stem = Path(scenario).stem if scenario.endswith((".yaml", ".yml")) else scenario
        label = _label(values)
        out = root / "-".join([stem, algo] + ([label] if label else []) + [f"s{seed}"])
        runs.append(SweepRun(scenario, algo, values, seed, out))
    if len({r.out for r in runs}) != len(runs):
        raise SafeSwarmError("sweep: two runs would share a folder (values that differ only in characters "
                             "a folder name drops)")
    return runs


def _run_train(argv: list[str]) -> dict:
    """One run's `safeswarm train`, in a process of its own."""
    proc = subprocess.run([sys.executable, "-m", "safeswarm", *argv], capture_output=True, text=True)
    return {"returncode": proc.returncode, "stderr": proc.stderr[-2000:]}


def execute(runs: list[SweepRun], common: list[str], workers: int, devices: int, address: str | None,
            progress: bool = True) -> list[dict]:
    """Every run as a Ray task (`devices` CPUs each) on a local cluster of `workers` CPUs, or the
    cluster at `address`; returns each run's outcome, in `runs` order."""
    from tqdm import tqdm

    from safeswarm.runtime import start_ray

    ray = start_ray(workers, address)
    task = ray.remote(num_cpus=devices)(_run_train)
    refs = {task.remote(r.argv(common, devices)): i for i, r in enumerate(runs)}
    outcomes: list[dict] = [{}] * len(runs)
    with tqdm(total=len(runs), unit="run", disable=not progress, desc="sweep") as bar:
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            outcomes[refs[done[0]]] = ray.get(done[0])
            bar.update(1)
    return outcomes


def run_summary(run: SweepRun, window: int = 5) -> dict:
    """A run's result from its metrics log: training success and touchdown error over its last
    `window` updates on the scenario itself (the curriculum's last stage), updates, agent-steps."""
    path = run.out / "metrics.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    final = [m for m in lines if m.get("stage_name", lines[-1].get("stage_name")) == lines[-1].get("stage_name")] \
        if lines else []
    tail = [m for m in final if "success_rate" in m][-window:]
    errors = [m["precision_cm"] for m in tail if m.get("precision_cm", math.nan) == m.get("precision_cm")]
    return {"out": str(run.out), "seed": run.seed, "updates": lines[-1]["update"] if lines else 0,
            "agent_steps": lines[-1].get("agent_steps", 0) if lines else 0,
            "wall_s": lines[-1].get("wall_s", math.nan) if lines else math.nan,
            "stage": lines[-1].get("stage_name") if lines else None,
            "success_rate": statistics.fmean(m["success_rate"] for m in tail) if tail else math.nan,
            "precision_cm": statistics.fmean(errors) if errors else math.nan}


def _spread(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if v == v]
    if not values:
        return math.nan, math.nan
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def summarize(runs: list[SweepRun], outcomes: list[dict]) -> list[dict]:
    """One row per grid point: mean and spread (sample standard deviation) over its seeds."""
    rows: dict[tuple, dict] = {}
    for run, outcome in zip(runs, outcomes):
        row = rows.setdefault(run.cell, {"scenario": run.scenario, "algo": run.algo,
                                         "values": dict(run.values), "runs": []})
        row["runs"].append({**run_summary(run), "returncode": outcome.get("returncode")})
    for row in rows.values():
        for key in ("success_rate", "precision_cm"):
            row[key], row[f"{key}_std"] = _spread([r[key] for r in row["runs"]])
        row["failed"] = sum(r["returncode"] != 0 for r in row["runs"])
    return list(rows.values())


def table(rows: list[dict]) -> str:
    lines = ["| scenario | algo | values | seeds | training success | touchdown error cm | failed |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        values = ", ".join(f"{k}={v}" for k, v in r["values"].items()) or "–"
        lines.append(f"| {r['scenario']} | {r['algo']} | {values} | {len(r['runs'])} | "
                     f"{r['success_rate']:.1%} ± {r['success_rate_std']:.1%} | "
                     f"{r['precision_cm']:.2f} ± {r['precision_cm_std']:.2f} | {r['failed']} |")
    return "\n".join(lines)


def write(root: Path, rows: list[dict]) -> None:
    write_text_atomic(root / "sweep.json", json.dumps(json_safe(rows), indent=2) + "\n")
    write_text_atomic(root / "sweep.md", table(rows) + "\n")
