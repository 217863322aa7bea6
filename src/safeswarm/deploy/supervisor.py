"""The interlocks: from what the station knows of each drone now, which must land or stop.

A pure function of the station's view, so every trigger is tested on its own. Landing is the
safe action wherever the drone can still be steered down (its estimator and link work); a stop
(motors off, latched until reboot) where it cannot, or where a person asks for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LAND, STOP = "land", "stop"


@dataclass(frozen=True)
class View:
    """The station's knowledge of its drones at one instant, (N,) or (N, 3) arrays."""

    now: float  # s, monotonic clock
    mocap_time: np.ndarray  # arrival time of each drone's latest mocap pose
    mocap_pos: np.ndarray  # (N, 3)
    estimate_pos: np.ndarray  # (N, 3) the drone's own estimate (logged by the drone); NaN unknown
    battery_v: np.ndarray  # NaN unknown
    link_time: np.ndarray  # arrival time of each drone's latest packet
    loop_late: float  # s the policy loop's last iteration ended past its deadline
    emergency: bool  # the operator's key


@dataclass(frozen=True)
class Trigger:
    drone: int
    action: str  # LAND or STOP
    cause: str


def check(view: View, interlocks, fence_low, fence_high) -> list[Trigger]:
    """Every (drone, action, cause) the interlocks ask for now; a drone may appear more than once
    (the station acts on the strongest)."""
    n = len(view.mocap_time)
    out: list[Trigger] = []
    if view.emergency:
        return [Trigger(i, STOP, "emergency key") for i in range(n)]
    if view.loop_late > interlocks.overrun_s:
        out += [Trigger(i, LAND, f"policy loop overrun ({view.loop_late * 1e3:.0f} ms late)") for i in range(n)]
    for i in range(n):
        link_age = view.now - view.link_time[i]
        if link_age > interlocks.link_timeout_s:
            out.append(Trigger(i, STOP, f"link lost ({link_age * 1e3:.0f} ms silent)"))
            continue  # nothing else can reach it
        age = view.now - view.mocap_time[i]
        if age > interlocks.stale_mocap_s:
            out.append(Trigger(i, LAND, f"stale mocap ({age * 1e3:.0f} ms old)"))
            continue  # its position below is old: the other checks would judge a stale pose
        p = view.mocap_pos[i]
        if np.any(p < np.asarray(fence_low)) or np.any(p > np.asarray(fence_high)):
            out.append(Trigger(i, LAND, f"geofence exit at {np.round(p, 2).tolist()}"))
        gap = float(np.linalg.norm(view.estimate_pos[i] - p))
        if np.isfinite(gap) and gap > interlocks.disagreement_m:
            out.append(Trigger(i, LAND, f"estimate {gap * 100:.0f} cm from mocap"))
        if np.isfinite(view.battery_v[i]) and view.battery_v[i] < interlocks.low_battery_v:
            out.append(Trigger(i, LAND, f"low battery ({view.battery_v[i]:.2f} V)"))
    return out
