"""What the commands share: argument types, output paths checked up front, JSON results."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safeswarm.errors import SafeSwarmError
from safeswarm.files import write_text_atomic


def _write_json(path: str, data: dict) -> None:
    """Atomically: a crash never leaves half a file where a result should be."""
    target = Path(path)
    if target.parent and not target.parent.exists():
        raise SafeSwarmError(f"--json {path}: folder {target.parent} does not exist")
    write_text_atomic(target, json.dumps(data, indent=2, allow_nan=False) + "\n")


# Options several commands share, spelled once.
SCENARIO_ARG = dict(default="static", help="built-in name or YAML file (default: static)")
SAFETY_ARG = dict(choices=["cbf", "none"], default="cbf", help="(default: cbf)")


def _out_folder(path: str, make: bool = True) -> Path:
    """An output folder, checked up front: not a file, and the nearest folder that exists on its
    way accepts a file (probed with one, removed at once); made if missing unless `make` is
    False (a command that may still refuse its input makes it only once it writes)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise SafeSwarmError(f"--out {path}: is a file, not a folder")
    there = out
    while not there.exists():
        there = there.parent
    if not there.is_dir():
        raise SafeSwarmError(f"--out {path}: {there} is a file, not a folder")
    _probe(there, f"--out {path}: cannot write there")
    if make:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SafeSwarmError(f"--out {path}: cannot write there ({e.strerror})") from None
    return out


def _probe(folder: Path, refusal: str) -> None:
    """Refuse (`refusal`, with the system's reason) a folder that does not accept a file: one is
    made there and removed at once, which no permission bit or mount option can fool."""
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".safeswarm-probe-"):
            pass
    except OSError as e:
        raise SafeSwarmError(f"{refusal} ({e.strerror})") from None


def _devices_for(cores: int, worlds: int) -> int:
    """The most devices, at most `cores`, that share `worlds` evenly."""
    return max(d for d in range(1, max(cores, 1) + 1) if worlds % d == 0)


MEASURE_FROM = 2**20
"""Drone-worlds from which a batch's memory is measured before it is built (smaller batches fit
any machine this runs on, and measuring builds a world: seconds)."""


def _check_fits(sc, worlds: int, flag: str = "--worlds") -> None:
    """Refuse a batch whose states alone, in and out of one step, exceed this machine's memory:
    it would allocate and swap for minutes with no output before failing."""
    if worlds * sc.n_drones <= MEASURE_FROM:
        return
    import os

    from safeswarm.world.world import World

    need = 2 * worlds * World(sc, 1).bytes_per_world()
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have:
        raise SafeSwarmError(f"{flag} {worlds}: {sc.name}'s world states alone need {need / 2**30:,.1f} GiB "
                             f"(in and out of a step); this machine has {have / 2**30:.1f} GiB")


class _Parser(argparse.ArgumentParser):
    """argparse with bad input as one line naming the problem, exit status 2 (not the usage)."""

    def error(self, message: str):
        sys.stderr.write(f"{self.prog}: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)


SEED_MAX = 2**31 - 1
"""The largest seed: JAX's and numpy's generators take it (and it fits JAX's default int32)."""


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def _seed(text: str) -> int:
    value = _whole_number(text)
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be in 0..{SEED_MAX}, got {value}")
    return value


def _number(text: str, zero: bool = False) -> float:
    """A finite number > 0 (a time window, a learning rate, a duration), or >= 0 with `zero`:
    NaN, inf and negatives are refused here, before they can hang a loop or fly a drone forever."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and (value >= 0 if zero else value > 0)):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if zero else '>'} 0, got {text}")
    return value


def _positive_number(text: str) -> float:
    return _number(text)


def _non_negative_number(text: str) -> float:
    return _number(text, zero=True)


def _positive_int(text: str) -> int:
    value = _whole_number(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _layer_sizes(text: str) -> tuple[int, ...]:
    """A comma-separated list of positive whole numbers: hidden layer widths, e.g. 256,256."""
    parts = text.split(",")
    if not text.strip() or any(not p.strip() for p in parts):
        raise argparse.ArgumentTypeError(f"expected widths separated by commas, e.g. 256,256 (got {text!r})")
    return tuple(_positive_int(p.strip()) for p in parts)


def _as_flown(scenario, policy: str):
    """The scenario as `policy` flies it (`policies.as_flown`) and what the header adds where
    the policy's own speed limit replaced the scenario's."""
    from safeswarm.policies import as_flown

    flown = as_flown(scenario, policy)
    if flown.max_speed == scenario.max_speed:
        return flown, ""
    return flown, f" at up to {flown.max_speed:g} m/s (the policy's limit; the scenario's is {scenario.max_speed:g})"


def _safety(name: str):
    from safeswarm.safety import SafetyConfig

    return SafetyConfig() if name == "cbf" else None


def check_writable(path: str, flag: str = "--json") -> None:
    """Refuse an output file that cannot be written before any work is done."""
    import os

    target = Path(path)
    if target.is_dir():
        raise SafeSwarmError(f"{flag} {path}: is a folder")
    if not target.parent.is_dir():
        raise SafeSwarmError(f"{flag} {path}: folder {target.parent} does not exist")
    if target.exists() and not os.access(target, os.W_OK):
        raise SafeSwarmError(f"{flag} {path}: not writable")
    # The atomic write's temporary file goes beside the target: try making one there.
    _probe(target.parent, f"{flag} {path}: cannot write in {target.parent}")


