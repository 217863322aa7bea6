"""The run folder, the same for every learner: its config, the start policy's checks, the
resume (the log cut back to the checkpoint, the course rebuilt), and the live record of each
update — a metrics.jsonl line, TensorBoard scalars, the progress bar."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from tensorboardX import SummaryWriter
from tqdm import tqdm

from safeswarm.errors import SafeSwarmError
from safeswarm.files import write_text_atomic
from safeswarm.policies import checkpoint
from safeswarm.safety.barriers import SafetyConfig
from safeswarm.scenario import to_dict
from safeswarm.scenario.spec import Scenario
from safeswarm.train import curriculum
from safeswarm.train.config import SINGLE_AGENT, TrainConfig


def _describe(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None) -> dict:
    from dataclasses import asdict

    return {"train": cfg.to_dict(), "scenario": to_dict(sc), "safety": None if safety is None else asdict(safety)}


def refuse_other_actor(folder, meta: dict, cfg: TrainConfig) -> None:
    from safeswarm.policies.learned import actor_kind

    if actor_kind(meta) != cfg.actor:
        raise SafeSwarmError(f"init_actor {folder}: its actor is {actor_kind(meta)!r}; this run's is {cfg.actor!r}")
    if tuple(meta.get("hidden", ())) != tuple(cfg.hidden) or bool(meta.get("barriernet")) != cfg.barriernet:
        raise SafeSwarmError(f"init_actor {folder}: its actor has hidden {meta.get('hidden')} and barriernet "
                             f"{meta.get('barriernet')}; this run needs {list(cfg.hidden)} and {cfg.barriernet}")


def check_init_actor(cfg: TrainConfig) -> None:
    """Refuse a start policy that is not there, or (MAPPO, IPPO, marlander: an actor of the
    config's sizes) whose actor has other sizes, before anything is built or written; its
    arrays are read, and checked against the scenario, once the environment is built. (rejax's
    learners check their own sizes: TD3's actor is 64 x 64 whatever the config says.)"""
    if not cfg.init_actor:
        return
    path = Path(cfg.init_actor) / "policy.json"
    if not path.is_file():
        raise SafeSwarmError(f"init_actor {cfg.init_actor}: no policy.json there (a run folder or pretrained:NAME)")
    if cfg.algo not in SINGLE_AGENT:
        refuse_other_actor(cfg.init_actor, checkpoint.read_meta(Path(cfg.init_actor), "policy"), cfg)


def prepare_folder(sc: Scenario, cfg: TrainConfig, safety: SafetyConfig | None, out: Path) -> None:
    """The run folder with its resolved config; refuses a folder that holds another run. Called
    once the start policy (if any) is accepted, so a refused start leaves no folder behind."""
    out.mkdir(parents=True, exist_ok=True)
    described = _describe(sc, cfg, safety)
    config_path = out / "config.json"
    if config_path.exists():
        try:
            previous = json.loads(config_path.read_text())
        except ValueError as e:
            raise SafeSwarmError(f"{config_path}: not readable ({e})") from None
        # The same run may be extended (more updates); anything else is another run. Runs from
        # before the pad-relative action flew in the world frame; runs from before the
        # per-world critic had MAPPO's agent critic.
        previous["train"].setdefault("action_frame", "world")
        previous["train"].setdefault("critic", "agent")
        previous["train"].setdefault("time_limit", "bootstrap")  # runs from before the option
        previous["train"].setdefault("actor", "mlp")
        previous["train"].setdefault("noise_correlation", 0.0)
        previous["scenario"].setdefault("aerodynamics", {"ground_effect": False, "downwash": False})
        # Runs from before the curriculum trained on the scenario alone, to the end of their budget.
        for k, v in {"curriculum": False, "gate": 0.9, "gate_window": 5, "patience": 0, "lr_drops": 2}.items():
            previous["train"].setdefault(k, v)
        strip = lambda d: {**d, "train": {k: v for k, v in d["train"].items() if k != "updates"}}
        if strip(previous) != strip(json.loads(json.dumps(described))):
            raise SafeSwarmError(f"{out}: holds a run with another configuration; use a new --out")
    write_text_atomic(config_path, json.dumps(described, indent=2) + "\n")


def resumed_history(log_path: Path, done: int) -> list[dict]:
    """The metrics lines of a run's first `done` updates, those of its checkpoint; lines written
    after it were logged by the interrupted process and are redone, so the log is cut back to
    them (atomically)."""
    if not log_path.exists():
        return []
    history = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()][:done]
    write_text_atomic(log_path, "".join(json.dumps(h) + "\n" for h in history))
    return history


def resumed_stage(out: Path, meta: dict, plan: list[curriculum.Stage]) -> int:
    """The stage a checkpointed run was on, in `plan`; a run whose checkpoint names another
    stage there (made by a version that planned other stages) is refused, not resumed astray."""
    index = int(meta.get("stage", 0))
    name = meta.get("stage_name")
    if index >= len(plan) or (name is not None and name != plan[index].name):
        raise SafeSwarmError(f"{out}: its checkpoint is on stage {meta.get('stage')} {name!r}, but this run's "
                             f"stages are {' -> '.join(st.name for st in plan)}: start it afresh in a new folder")
    return index


def resumed_course(out: Path, plan: list[curriculum.Stage], cfg: TrainConfig, meta: dict, history: list[dict],
                   every: int = 1) -> curriculum.Course:
    """Where the run in `out` stands on its stages, from its checkpoint's `meta`, its metrics
    lines and the score of the policy it kept on the last stage."""
    kept = checkpoint.read_meta(out, "policy") if (out / "policy.json").exists() else {}
    best = tuple(kept["score"]) if "score" in kept and kept.get("stage") == len(plan) - 1 else None
    return curriculum.Course(len(plan), cfg.gate, cfg.gate_window, cfg.patience, cfg.lr_drops, every=every,
                             history=history, index=int(meta.get("stage", 0)),
                             lr_scale=float(meta.get("lr_scale", 1.0)), best=best, finished=meta.get("finished"))


def ignoring_unseen_inputs(tree: dict, shared_rows: int | None = None) -> dict:
    """A policy tree ({"actor", "obs_stats"}) made to start a run on a scenario with inputs it
    never saw vary (e.g. obstacles, for a policy learned without any): their running variance
    is ~0, and normalised by it they would arrive as +-10. They start at unit scale, and the
    first layer starts ignoring them, so the policy flies as it did and learns to use them.
    An attention actor (`shared_rows`: its k_obstacles) ignores its own unseen inputs in its
    own-state layer, and a neighbour group it never saw present in the layer that reads the
    group's pooled embedding."""
    from safeswarm.env.observation import SOLID, ObsLayout
    from safeswarm.policies.networks import EMBED, groups

    stats = tree["obs_stats"]
    unseen = stats.var < 1e-6
    stats = stats.replace(mean=jnp.where(unseen, 0.0, stats.mean), var=jnp.where(unseen, 1.0, stats.var))
    actor = jax.tree_util.tree_map(lambda x: x, tree["actor"])
    first = actor["params"]["MLP_0"]["Dense_0"]
    if shared_rows is None:
        keep = jnp.concatenate([~unseen, jnp.ones(first["kernel"].shape[0] - unseen.shape[0], bool)])
    else:
        own = actor["params"]["NeighbourAttention_0"]["Dense_0"]
        own["kernel"] = own["kernel"] * jnp.concatenate([~unseen[:ObsLayout.own], jnp.ones(3, bool)])[:, None]
        never = [bool(unseen[start + SOLID - 1:start + SOLID * k:SOLID].all())  # no row's flag ever set
                 for start, k in groups(unseen.shape[0], shared_rows)]
        keep = jnp.repeat(jnp.array([True] + [not n for n in never]), EMBED)
    first["kernel"] = first["kernel"] * keep[:, None]
    return {**tree, "actor": actor, "obs_stats": stats}


def describe_plan(plan: list[curriculum.Stage], cfg: TrainConfig, every: int = 1) -> str:
    """What a run will do, printed before it starts: its stages, gate, budget and end rule
    (`every`: updates between the learner's scores, as `curriculum.Course` has it)."""
    names = " -> ".join(st.name for st in plan)
    if every > 1:
        names += f" (judged on an evaluation every {every} updates)"
    gate = (f"; a stage is done at {cfg.gate:.0%} training success over {cfg.gate_window} updates once it "
            f"stops improving for {curriculum.STAGE_PATIENCE} updates (at most {curriculum.STAGE_SETTLE} past "
            "the gate), or once it stalls below the gate for "
            f"{curriculum.STAGE_SETTLE} updates having reached {curriculum.STALL_FLOOR * cfg.gate:.0%}"
            if len(plan) > 1 else "")
    end = (f"; ends earlier once {plan[-1].name} has met the gate and its success, precision and landing time "
           f"stop improving for "
           f"{cfg.patience} updates after {cfg.lr_drops} learning-rate drop(s) (x1/3 each)" if cfg.patience else "")
    return f"stages: {names}{gate}; budget {cfg.updates} updates in all{end}"


class RunRecord:
    """The live record of a run from update `start` on: every update a line in metrics.jsonl
    (flushed), TensorBoard scalars and the progress bar. Events past the last checkpoint were
    written by an interrupted process and are redone, so they are purged (`steps_done`)."""

    def __init__(self, out: Path, name: str, cfg: TrainConfig, plan: list[curriculum.Stage], history: list[dict],
                 start: int, steps_done: int, unit: str, progress: bool):
        self.cfg, self.plan, self.history, self.progress = cfg, plan, history, progress
        self.t0 = time.perf_counter() - (history[-1]["wall_s"] if history else 0.0)
        self.bar = tqdm(total=cfg.updates, initial=start, unit=unit, disable=not progress, desc=name)
        self.board = SummaryWriter(str(out / "tb"), purge_step=steps_done + 1)
        self.log = open(out / "metrics.jsonl", "a")

    def __enter__(self) -> "RunRecord":
        return self

    def __exit__(self, *exc) -> None:
        self.log.close()
        self.board.close()
        self.bar.close()

    def stamp(self, update: int, agent_steps: int, course: curriculum.Course) -> dict:
        """The fields every metrics line has, whoever learns."""
        return {"update": update, "agent_steps": agent_steps, "wall_s": time.perf_counter() - self.t0,
                "stage": course.index, "stage_name": self.plan[course.index].name, "lr_scale": course.lr_scale}

    def write(self, m: dict, course: curriculum.Course, curves: tuple[str, ...] = ()) -> None:
        """Log the update's line; with `curves`, also those of its figures that are numbers
        (NaN: nothing landed to measure) as TensorBoard scalars, with the stage and learning rate,
        and the bar's figures."""
        self.history.append(m)
        self.log.write(json.dumps(m) + "\n")
        self.log.flush()
        if curves:
            steps = m["agent_steps"]
            for k in curves:
                if not math.isnan(m[k]):
                    self.board.add_scalar(f"train/{k}", m[k], steps)
            self.board.add_scalar("train/stage", course.index, steps)
            self.board.add_scalar("train/lr", self.cfg.lr * course.lr_scale, steps)
            figures = {"success": f"{m['success_rate']:.0%}", "collide": f"{m['collision_rate']:.0%}"}
            if "reward" in m:
                figures["reward"] = f"{m['reward']:.3f}"
            self.bar.set_postfix(stage=f"{course.index + 1}/{len(self.plan)} {self.plan[course.index].name}", **figures)
        self.bar.update(1)

    def advanced(self, update: int, course: curriculum.Course) -> None:
        if self.progress:
            tqdm.write(f"update {update}: stage {course.index + 1}/{len(self.plan)}, {self.plan[course.index].name}")

    def checkpoint_meta(self, update: int, sc: Scenario, course: curriculum.Course, **extra) -> dict:
        """What a checkpoint records beside its arrays; every event before it is on disk first."""
        self.board.flush()
        meta = {"update": update, "scenario": sc.name, **extra, "stage": course.index,
                "stage_name": self.plan[course.index].name, "lr_scale": course.lr_scale}
        if course.finished:
            meta["finished"] = course.finished
        return meta
