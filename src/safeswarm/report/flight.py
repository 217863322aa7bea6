"""`safeswarm report FLIGHT`: a flight log's 3D trajectories (the paper's real-flight figure)
beside each drone's landing error and time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safeswarm.deploy.flightlog import load_flight
from safeswarm.evaluation.record import Recording
from safeswarm.world.world import CRASHED, FLYING, LANDED


def flight_recording(arrays: dict, summary: dict) -> Recording:
    """The flight as a one-episode `Recording`, so the simulator's 3D figure draws it."""
    pos, pads, mode = arrays["pos"], arrays["pads"], arrays["mode"]
    status = np.where(mode == 2, LANDED, np.where(mode == 3, CRASHED, FLYING))  # down / stopped
    obs = summary.get("obstacles", {})
    cyl = np.asarray(obs.get("cyl", []), float).reshape(-1, 4)
    box = np.asarray(obs.get("box", []), float).reshape(-1, 5)
    low, high = summary["geofence"]
    meta = {"scenario": summary.get("scenario", "flight"), "policy_hz": summary["policy_hz"],
            "pad_radius": summary["pad_radius"], "pad_height": summary["pad_height"],
            "arena": [2 * max(abs(low[0]), abs(high[0])), 2 * max(abs(low[1]), abs(high[1]))],
            "ceiling": high[2], "pedestrian_radius": 0.3, "pedestrian_height": 1.75, "seed": 0}
    err = np.array([d["landing_error_cm"] / 100 for d in summary["drones"]], float)
    return Recording(drone_pos=pos[None], status=status[None], pad_pos=pads[None], ped_pos=np.zeros((1, len(pos), 0, 2)),
                     cyl=cyl[None], box=box[None], steps=np.array([len(pos) - 1]), touchdown_error=err[None], meta=meta)


def flight_figure(folder: Path, out: Path | None = None) -> tuple[Path, Path]:
    """Draws FOLDER/flight-3d.png and the landing bars (`out`, default FOLDER/flight.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safeswarm.report.trajectories import plot_3d

    arrays, summary = load_flight(folder)
    out = out or Path(folder) / "flight.png"
    if len(arrays["t"]) == 0:
        from safeswarm.errors import SafeSwarmError

        raise SafeSwarmError(f"{folder}: the flight log holds no policy step")
    three_d = plot_3d(flight_recording(arrays, summary), 0, Path(folder) / "flight-3d.png",
                      title=("rehearsal (simulator)" if summary.get("sim") else "flight") + f": {summary.get('policy')}")
    drones = summary["drones"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    idx = np.arange(len(drones))
    a.bar(idx, [d["landing_error_cm"] for d in drones], color="tab:blue")
    a.set(xlabel="drone", ylabel="landing error (cm)", title="landing error", xticks=idx)
    b.bar(idx, [d["touchdown_s"] for d in drones], color="tab:green")
    b.set(xlabel="drone", ylabel="time to touch-down (s)", title="landing time", xticks=idx)
    for e in summary["events"]:
        if e["drone"] >= 0 and e["action"] == "stop":
            a.annotate("stop", (e["drone"], 0), ha="center", va="bottom", color="tab:red")
    fig.tight_layout()
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return three_d, out
