"""Timing one jitted call, the one way every benchmark here does it."""

from __future__ import annotations

import time

import jax


class StepTimer:
    """Times fn(*args) over windows. With `thread`, each call's output is the next call's args
    (a step function's state), and each window goes on from the state the last one left:
    windows of several timers can then be taken in turns, so that a noisy machine's slow
    minutes fall on all of them alike.

    The first window is preceded by three warm-up calls: the first compiles, the second
    compiles again if the first output's types differ from the input's. `sync_every` > 1 lets
    calls queue up between waits, as a training loop does.
    """

    def __init__(self, fn, args: tuple, thread: bool = False, sync_every: int = 1):
        self.fn, self.args, self.thread, self.sync_every = fn, tuple(args), thread, sync_every
        self.warm = False

    def _call(self):
        out = self.fn(*self.args)
        if self.thread:
            self.args = out
        return out

    def __call__(self, seconds: float) -> float:
        """Wall seconds per call over a window of at least `seconds` (one call at least)."""
        if not self.warm:
            for _ in range(3):
                out = self._call()
            jax.block_until_ready(out)
            self.warm = True
        calls, start = 0, time.perf_counter()
        while True:
            out = self._call()
            calls += 1
            if calls % self.sync_every == 0:
                jax.block_until_ready(out)
                if time.perf_counter() - start >= seconds:
                    break
        return (time.perf_counter() - start) / calls


def seconds_per_call(fn, args: tuple, seconds: float, thread: bool = False, sync_every: int = 1) -> float:
    """Wall seconds per call of fn(*args) over one window of `seconds`, after warm-up."""
    return StepTimer(fn, args, thread, sync_every)(seconds)


def in_turns(timers: dict, windows: dict, rounds: int) -> dict:
    """Seconds per call of every timer, `rounds` times, each round taking every timer's window
    (`windows[name]` seconds) in turn: {name: [seconds per call, one per round]}."""
    times = {name: [] for name in timers}
    for _ in range(rounds):
        for name, timer in timers.items():
            times[name].append(timer(windows[name]))
    return times


def ab_lines(times: dict, agent_steps: int, faster: str, slower: str) -> list[str]:
    """The report of an A/B timed with `in_turns`: each variant's seconds per call in every
    turn (with its best agent-steps/s, for `agent_steps` a call), then slower / faster per turn."""
    width = max(len(name) for name in times)
    lines = [f"  {name:>{width}}: " + ", ".join(f"{x:.2f}" for x in t) + f" s  (best {agent_steps / min(t):,.0f} "
             "agent-steps/s)" for name, t in times.items()]
    ratios = [b / a for a, b in zip(times[faster], times[slower])]
    return lines + [f"  {slower} / {faster}, each turn: " + ", ".join(f"{x:.2f}x" for x in ratios)]
