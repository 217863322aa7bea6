"""Timing one jitted call, the one way every benchmark here does it."""

from __future__ import annotations

import time

import jax


def seconds_per_call(fn, args: tuple, seconds: float, thread: bool = False, sync_every: int = 1) -> float:
    """Wall seconds per call of fn(*args) over a window of `seconds`, after warm-up.

    With `thread`, each call's output is the next call's args (a step function's state).
    Warm-up runs three calls: the first compiles, the second compiles again if the first
    output's types differ from the input's. `sync_every` > 1 lets calls queue up between
    waits, as a training loop does.
    """
    out = None
    for _ in range(3):
        out = fn(*args)
        args = out if thread else args
    jax.block_until_ready(out)
    calls, start = 0, time.perf_counter()
    while True:
        out = fn(*args)
        args = out if thread else args
        calls += 1
        if calls % sync_every == 0:
            jax.block_until_ready(out)
            if time.perf_counter() - start >= seconds:
                break
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / calls
