"""The automatic curriculum: stages derived from the scenario, the success gate, the plateau end,
and learning from a fresh initialisation on a small swarm with an obstacle."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from safeswarm.errors import SafeSwarmError
from safeswarm.scenario import load
from safeswarm.scenario.io import from_dict, to_dict
from safeswarm.scenario.spec import Scenario
from safeswarm.train import curriculum
from safeswarm.train.config import TrainConfig
from safeswarm.train.run import train
from test_train import TINY, _scalars


def _never_harder(stage: Scenario, goal: Scenario) -> None:
    assert stage.n_drones <= goal.n_drones
    assert stage.obstacles.count <= goal.obstacles.count
    assert stage.pedestrians.count <= goal.pedestrians.count
    assert stage.drones.start_distance[1] <= goal.drones.start_distance[1]
    assert stage.pads.speed[1] <= goal.pads.speed[1]
    assert (stage.sensing, stage.reward, stage.max_speed) == (goal.sensing, goal.reward, goal.max_speed)


@pytest.mark.parametrize("name", ["single", "static", "moving", "crowd", "obstacles"])
def test_stages_grow_toward_the_scenario_and_end_on_it(name):
    sc = load(name)
    plan = curriculum.stages(sc, feasible=lambda s: True)
    assert plan[-1].scenario == sc and plan[-1].name == sc.name
    for st in plan:
        _never_harder(st.scenario, sc)
    assert len({st.name for st in plan}) == len(plan)
    if name == "single":  # already the easiest flight: nothing to add
        assert len(plan) == 1
    else:
        first = plan[0].scenario
        assert (first.n_drones, first.obstacles.count, first.pedestrians.count, first.pads.moving) == (1, 0, 0, False)
        assert first.drones.start_distance[1] <= curriculum.SOLO_START[1]
    # Each feature arrives no earlier than the stage that adds it: pad motion, then people.
    if name == "moving":
        assert [st.name for st in plan] == ["solo", "swarm", "moving"]
    if name == "crowd":
        assert [st.name for st in plan] == ["solo", "swarm", "crowd"]


def test_a_users_file_gets_stages_from_its_own_fields(tmp_path):
    data = to_dict(load("static"))
    data.update(name="mine")
    data["drones"].update(count=3, start_distance=[0.5, 1.5], start_height=[0.5, 0.9])
    data["obstacles"].update(cylinders=5, boxes=0, placement="uniform")
    sc = from_dict(Scenario, data).validate()
    plan = curriculum.stages(sc)
    solo = plan[0].scenario
    # Its own starts are already nearer than the solo stage's: they are kept, not widened.
    assert solo.drones.start_distance == (0.5, 1.5) and solo.drones.start_height == (0.5, 0.9)
    assert [st.name for st in plan] == ["solo", "mine"]


def test_an_earlier_stage_stalled_below_its_gate_moves_on_above_the_floor():
    settle = curriculum.STAGE_SETTLE
    below = 0.6  # under the gate, over its floor
    assert not curriculum.stalled([0.1 * i / settle for i in range(settle * 2)], 1, settle)  # still rising
    assert curriculum.stalled([0.3] * 5 + [below] * (settle + 5), 1, settle)
    course = curriculum.Course(stages=2, gate=0.9, window=5, patience=20, lr_drops=0)
    events = [course.observe({"success_rate": below, "stage": course.index})[1] for _ in range(settle + 1)]
    assert events[-1] == "advance" and events.count("advance") == 1 and course.index == 1
    # At the floor's other side it waits: a stage that has learnt nothing teaches nothing onward.
    course = curriculum.Course(stages=2, gate=0.9, window=5, patience=20, lr_drops=0)
    low = curriculum.STALL_FLOOR * 0.9 - 0.05
    assert {course.observe({"success_rate": low, "stage": 0})[1] for _ in range(3 * settle)} == {""}
    # The last stage never moves on; there the plateau rule (after the gate) ends the run.
    last = curriculum.Course(stages=1, gate=0.9, window=5, patience=20, lr_drops=0)
    assert {last.observe({"success_rate": below, "stage": 0})[1] for _ in range(3 * settle)} == {""}


def test_an_infeasible_easy_stage_is_skipped():
    sc = load("moving")
    plan = curriculum.stages(sc, feasible=lambda s: s.n_drones > 1)
    assert [st.name for st in plan] == ["swarm", "moving"]


def test_gate_and_plateau_rules():
    assert not curriculum.gate_met([1.0] * 4, 0.9, 5)  # too few updates of this stage yet
    assert curriculum.gate_met([0.0, 0.95, 0.9, 0.9, 0.95, 0.95], 0.9, 5)
    assert not curriculum.gate_met([0.5, 0.95, 0.9, 0.9, 0.95, 0.7], 0.9, 5)
    p = curriculum.Plateau(patience=3, window=1)
    seq = [(0.5, 3.0, 9.0), (0.6, 2.0, 9.0), (0.6, 2.0, 8.0), (0.6, 2.0, 8.0), (0.6, 2.0, 8.0)]
    assert [p.update([s], [e], [t]) for s, e, t in seq] == [False] * 5
    assert p.update([0.6], [2.0], [8.0]) is True  # three updates without anything new
    p.reset()
    nan = float("nan")
    assert p.update([0.6], [nan], [nan]) is False  # nothing landed: no error or time to compare
    # Replayed from metrics lines, a tracker ends as the live one did.
    lines = [dict(success_rate=s, precision_cm=e, time_s=t) for s, e, t in seq + [(0.6, 2.0, 8.0)]]
    q = curriculum.Plateau(patience=3, window=1)
    assert curriculum.replay(q, lines) is True and q.since == 3


@pytest.mark.slow
def test_the_stage_advances_at_its_gate_shows_everywhere_and_resumes(tmp_path, monkeypatch):
    """The gate is met (a stand-in rule: two updates of a stage) -> the next stage starts with the
    actor carried over; the run never goes past the scenario; stage and learning rate are in
    metrics.jsonl, TensorBoard and the checkpoint, and a resume continues in the stage it was in."""
    monkeypatch.setattr(curriculum, "gate_met", lambda success, gate, window: len(success) >= 2)
    monkeypatch.setattr(curriculum, "STAGE_SETTLE", 0)  # done as soon as the gate is met
    sc = load("obstacles")
    cfg = replace(TINY, updates=6, checkpoint_every=3, patience=0)
    straight = train(sc, cfg, None, tmp_path / "a", progress=False)
    assert [m["stage_name"] for m in straight] == ["solo", "solo", "obstacles", "obstacles", "obstacles", "obstacles"]
    assert [m["stage"] for m in straight] == [0, 0, 1, 1, 1, 1]
    board = _scalars(tmp_path / "a" / "tb", "train/stage")
    assert [board[m["agent_steps"]] for m in straight] == [m["stage"] for m in straight]
    meta = json.loads((tmp_path / "a" / "checkpoint.json").read_text())
    assert (meta["stage"], meta["stage_name"]) == (1, "obstacles")
    assert json.loads((tmp_path / "a" / "policy.json").read_text())["scenario"] == "obstacles"
    train(sc, cfg, None, tmp_path / "b", progress=False, stop_after=4)
    resumed = train(sc, cfg, None, tmp_path / "b", progress=False)
    keys = ("reward", "value_loss", "success_rate", "stage")
    assert [[m[k] for k in keys] for m in straight] == [[m[k] for k in keys] for m in resumed]
    # A checkpoint on a stage this version plans otherwise is refused, with nothing written.
    before = (tmp_path / "b" / "metrics.jsonl").read_bytes()
    monkeypatch.setattr(curriculum, "stages", lambda sc: [curriculum.Stage(n, sc) for n in ("solo", "swarm", sc.name)])
    with pytest.raises(SafeSwarmError, match="'obstacles', but this run's stages are solo -> swarm -> obstacles"):
        train(sc, replace(cfg, updates=8), None, tmp_path / "b", progress=False)
    assert (tmp_path / "b" / "metrics.jsonl").read_bytes() == before


def test_the_last_stage_drops_the_learning_rate_then_ends_on_a_plateau(tmp_path, monkeypatch):
    sc = load("single")  # no landings in these tiny updates: nothing ever improves after the first
    cfg = replace(TINY, updates=8, patience=2, lr_drops=1, checkpoint_every=50)
    # Before the gate is met the plateau neither lowers the learning rate nor ends the run.
    unmet = train(sc, cfg, None, tmp_path / "unmet", progress=False)
    assert len(unmet) == 8 and {m["lr_scale"] for m in unmet} == {1.0}
    assert "finished" not in json.loads((tmp_path / "unmet" / "checkpoint.json").read_text())
    monkeypatch.setattr(curriculum, "gate_met", lambda success, gate, window: True)  # a stand-in: met at once
    cfg = replace(cfg, updates=50)
    history = train(sc, cfg, None, tmp_path / "run", progress=False)
    scales = [m["lr_scale"] for m in history]
    assert len(history) < 50 and scales[0] == 1.0 and scales[-1] == pytest.approx(1 / 3)
    meta = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert meta["finished"] == "plateau" and meta["update"] == len(history)
    # Run again: it is finished, nothing more is done.
    assert len(train(sc, cfg, None, tmp_path / "run", progress=False)) == len(history)


@pytest.mark.slow
def test_from_nothing_a_small_swarm_with_an_obstacle_lands_more_than_at_the_start(tmp_path):
    """Two drones, one obstacle, a fresh actor, the default curriculum: held-out drone landings
    of the deterministic policy before training and after a few minutes of it."""
    from safeswarm.env.landing_env import LandingEnv
    from safeswarm.evaluation.runner import run_episodes
    from safeswarm.policies import resolve
    from safeswarm.safety import SafetyConfig

    base = load("static")
    sc = replace(base, name="pair", arena=replace(base.arena, size=(6.0, 6.0)),
                 drones=replace(base.drones, count=2, start_distance=(1.5, 2.5)),
                 obstacles=replace(base.obstacles, cylinders=1, boxes=0), time_limit=20.0).validate()
    cfg = TrainConfig(updates=330, devices=2, patience=0, checkpoint_every=400)
    train(sc, replace(cfg, updates=1), SafetyConfig(), tmp_path / "before", progress=False)
    history = train(sc, cfg, SafetyConfig(), tmp_path / "run", progress=False)
    env = LandingEnv(sc, 100, SafetyConfig())
    before = run_episodes(env, resolve(str(tmp_path / "before"), env), 100, seed=7, progress=False)
    after = run_episodes(env, resolve(str(tmp_path / "run"), env), 100, seed=7, progress=False)
    assert history[-1]["stage_name"] == "pair", [(m["update"], m["stage_name"]) for m in history[::10]]
    assert before["landed"].mean() <= 0.1
    assert after["landed"].mean() >= 0.5, (after["landed"].mean(), history[-1])


@pytest.mark.slow
def test_a_users_yaml_trains_with_the_one_command(tmp_path):
    """examples/six-obstacles.yaml, a file the trainer was never tuned on, through the CLI with
    no curriculum flag: the plan is printed up front and the run starts on its solo stage."""
    from pathlib import Path

    from test_train_cli import _cli

    example = Path(__file__).parent.parent / "examples" / "six-obstacles.yaml"
    out = tmp_path / "run"
    p = _cli("train", "--scenario", str(example), "--worlds", "16", "--updates", "2", "--quiet", "--out", str(out))
    stdout, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    assert "stages: solo -> six-obstacles" in stdout.decode()
    log = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["stage_name"] for m in log] == ["solo", "solo"]
    assert json.loads((out / "config.json").read_text())["train"]["curriculum"] is True
