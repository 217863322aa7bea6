"""What every flight writes: FLIGHT/flight.npz (every policy tick's poses, pads, the policy's
and the filter's commands, modes) and FLIGHT/flight.json (the interlock events, each drone's
landing error and time, the streamed rates), both atomically — once a second of flight in the
background, so a station killed mid-flight leaves a log that loads, and at the end; and reading
them back."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from safeswarm.errors import SafeSwarmError
from safeswarm.files import json_safe, read_npz, write_bytes_atomic, write_text_atomic

MODES = ("flying", "landing", "down", "stopped")
COLUMNS = ("t", "pos", "pads", "u_nominal", "u", "filter_changed", "mode", "filter_correction", "filter_slack_event")
"""flight.npz's arrays, one row a policy period (`FlightLog.tick`)."""


def columns(rows: list[tuple]) -> dict[str, np.ndarray]:
    """`FlightLog.rows` as flight.npz's arrays, by COLUMNS (empty arrays for no rows)."""
    cols = list(zip(*rows)) if rows else [[]] * len(COLUMNS)
    return {k: np.stack(v) if len(v) else np.zeros((0,)) for k, v in zip(COLUMNS, cols)}


def interval_stats(times: list[float], period: float) -> dict:
    """Rate and timing jitter of a stream of call times: p50/p99 of |interval − period|."""
    t = np.asarray(times, float)
    if len(t) < 3:
        return {"count": int(len(t)), "rate_hz": float("nan"), "jitter_p50_ms": float("nan"), "jitter_p99_ms": float("nan")}
    d = np.diff(t)
    j = np.abs(d - period) * 1e3
    return {"count": int(len(t)), "rate_hz": float(1.0 / d.mean()), "jitter_p50_ms": float(np.percentile(j, 50)),
            "jitter_p99_ms": float(np.percentile(j, 99))}


SNAPSHOT_S = 1.0
"""Seconds of flight between the flight log's interim writes: a station killed mid-flight leaves
its log as of the last one, readable, with `complete: false` in flight.json."""


class FlightLog:
    """`folder` None: nothing is written (a rehearsal read from memory)."""

    def __init__(self, folder: Path | None, meta: dict):
        self.folder = None if folder is None else Path(folder)
        self.meta = dict(meta)
        self.rows: list[tuple] = []
        self.events: list[dict] = []
        self.t0 = 0.0
        self._writer = None  # one thread, so the policy loop never waits on a disk
        self._pending = None
        self._last = -float("inf")

    def start(self, t0: float):
        self.t0 = t0

    def event(self, t: float, drone: int, action: str, cause: str):
        self.events.append({"t": t - self.t0 if self.t0 else 0.0, "drone": drone, "action": action, "cause": cause,
                            "monotonic": t})

    def tick(self, t, pos, pads, u_nom, u, changed, modes, correction, slack_event):
        """One policy period: where the drones and pads were, what the policy asked and what the
        filter sent (whether it changed the command, by how much against the asked command
        within the step's reach, and whether it gave up a barrier), each drone's mode."""
        self.rows.append((t - self.t0, np.array(pos), np.array(pads), np.array(u_nom), np.array(u),
                          np.array(changed), np.array([MODES.index(m) for m in modes]), np.array(correction),
                          np.array(slack_event)))

    def snapshot(self, now: float, states) -> None:
        """The log so far, written in the background once every SNAPSHOT_S (skipped while the
        last one is still being written)."""
        if self.folder is None or now - self._last < SNAPSHOT_S:
            return
        if self._pending is not None and not self._pending.done():
            return
        self._last = now
        if self._writer is None:
            from concurrent.futures import ThreadPoolExecutor

            self._writer = ThreadPoolExecutor(1, thread_name_prefix="flight-log")
        self._pending = self._writer.submit(self._write, list(self.rows), [dict(e) for e in self.events],
                                            _drones(states), {}, False)

    def _write(self, rows, events, drones, extra: dict, complete: bool) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **columns(rows))
        write_bytes_atomic(self.folder / "flight.npz", buf.getvalue())
        summary = {**self.meta, "complete": complete, "events": events, "drones": drones, **extra}
        write_text_atomic(self.folder / "flight.json", json.dumps(json_safe(summary), indent=2) + "\n")
        return self.folder

    def finish(self, states, calls=None, policy_hz: int = 25, extpos_hz: int = 100):
        if self._writer is not None:
            self._writer.shutdown(wait=True)  # an interim write never lands after the final one
        if self.folder is None:
            return None
        extra = {}
        if calls is not None:
            n = len(states)
            extra["setpoints"] = [interval_stats([t for t, _ in calls.of(i, "velocity")], 1.0 / policy_hz) for i in range(n)]
            extra["extpos"] = [interval_stats([t for t, _ in calls.of(i, "extpos")], 1.0 / extpos_hz) for i in range(n)]
        return self._write(self.rows, self.events, _drones(states), extra, True)


def _drones(states) -> list[dict]:
    return [{"touchdown_s": s.touchdown_t, "landing_error_cm": s.touchdown_error * 100, "mode": s.mode} for s in states]


def load_flight(folder: Path) -> tuple[dict, dict]:
    folder = Path(folder)
    try:
        arrays = read_npz(folder / "flight.npz", "flight log")
        summary = json.loads((folder / "flight.json").read_text())
    except FileNotFoundError as e:
        raise SafeSwarmError(f"{folder}: not a flight log ({Path(e.filename).name} missing)") from None
    except (ValueError, OSError, json.JSONDecodeError) as e:
        raise SafeSwarmError(f"{folder}: flight log unreadable ({e})") from None
    for k in ("t", "pos", "pads", "mode"):
        if k not in arrays:
            raise SafeSwarmError(f"{folder}/flight.npz: no {k!r} array")
    return arrays, summary
