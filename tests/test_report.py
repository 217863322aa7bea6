"""Training curves from a run folder's metrics log."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safeswarm.cli import main
from safeswarm.errors import SafeSwarmError
from safeswarm.report.training import read_metrics, training_figure


def _run(tmp_path, n=30):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"update": u + 1, "agent_steps": (u + 1) * 4096, "reward": 0.01 * u, "value_loss": 1.0 / (u + 1),
             "success_rate": min(1.0, u / 20), "collision_rate": max(0.0, 0.5 - u / 40)} for u in range(n)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run


def test_figure_is_written_as_png(tmp_path):
    out = training_figure(_run(tmp_path))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000


def test_bad_run_folders_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SafeSwarmError, match="no metrics.jsonl"):
        read_metrics(tmp_path)
    run = _run(tmp_path)
    (run / "metrics.jsonl").write_text('{"update": 1}\nnot json\n')
    with pytest.raises(SafeSwarmError, match=r"metrics.jsonl:2: not a JSON line"):
        read_metrics(run)
    (run / "metrics.jsonl").write_text('{"update": 1}\n{"update": 2, "success_rate": "lots"}\n')
    with pytest.raises(SafeSwarmError, match=r"metrics.jsonl:2: success_rate is 'lots', not a number"):
        read_metrics(run)
    (run / "metrics.jsonl").write_text('{"update": 1}\n[1, 2]\n')
    with pytest.raises(SafeSwarmError, match=r"metrics.jsonl:2: not a metrics line"):
        read_metrics(run)
    (run / "metrics.jsonl").write_bytes(b'\xff\xfe{"update": 1}\n')
    with pytest.raises(SafeSwarmError, match=r"metrics.jsonl: not UTF-8 text \(byte 0\)"):
        read_metrics(run)
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_the_shipped_policys_training_log_draws_all_panels(tmp_path):
    from safeswarm.policies.pretrained import folder
    from safeswarm.report.training import PANELS, stage_starts

    run = folder("moving")  # trained with the curriculum: its log has every metric
    rows = read_metrics(run)
    assert all(k in rows[0] for k, _ in PANELS)
    assert [name for _, name in stage_starts(rows)] == ["swarm", "moving"]
    out = training_figure(run, tmp_path / "moving.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_flight_log_with_a_drone_that_never_landed_draws_its_timeline(tmp_path):
    """`safeswarm report FLIGHT`: the tracks and the timeline (altitude, command, the interlocks'
    events) draw for a flight in which one drone was landed by an interlock and one stopped —
    their touchdown figures are null in flight.json — and the command says what it wrote."""
    import matplotlib.image as mpimg

    from safeswarm.deploy.flightlog import FlightLog
    from safeswarm.deploy.station import DroneState

    log = FlightLog(tmp_path / "flight", {"policy": "pretrained:static", "sim": True, "scenario": "static",
                                          "policy_hz": 25, "pad_radius": 0.15, "pad_height": 0.1,
                                          "geofence": [[-3, -3, 0], [3, 3, 2]], "obstacles": {"cyl": [], "box": []}})
    log.start(10.0)
    for k in range(60):
        pos = np.array([[0.1 * i, 0.0, 1.0 - 0.01 * k] for i in range(3)])
        log.tick(10.0 + k / 25, pos, pos * 0, np.full((3, 3), 0.2), np.full((3, 3), 0.1), np.zeros(3, bool), ["flying"] * 3,
                 np.zeros(3), np.zeros(3, bool))
    log.event(11.0, 1, "land", "stale mocap (160 ms old)")
    log.event(12.0, 2, "stop", "link lost (510 ms silent)")
    log.finish([DroneState(touchdown_t=2.3, touchdown_error=0.012, mode="down"), DroneState(mode="landing"),
                DroneState(mode="stopped")])
    assert main(["report", str(tmp_path / "flight")]) == 0
    for name in ("flight.png", "flight-3d.png"):
        assert mpimg.imread(tmp_path / "flight" / name).shape[0] > 300


def test_a_bad_results_folder_or_page_is_one_line_and_the_page_is_kept(tmp_path, capsys):
    page = tmp_path / "results.md"
    page.write_text("no markers here\n")
    (tmp_path / "a.json").write_text("{not json")
    assert main(["report", "--results", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["report", "--results", str(tmp_path)]) == 2
    assert "a.json: not a JSON file" in capsys.readouterr().err
    (tmp_path / "a.json").write_text('{"success_rate": "most", "episodes": 1, "policy": "p", "scenario": "s", '
                                     '"seed": 0}')
    assert main(["report", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a.json: not an evaluation" in err
    (tmp_path / "a.json").write_text("{}")  # not an evaluation: skipped
    assert main(["report", "--results", str(tmp_path), "--into", str(page)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs one line" in err and page.read_text() == "no markers here\n"
    assert main(["report", "--into", str(page)]) == 2
    assert "--into: only with --results" in capsys.readouterr().err
