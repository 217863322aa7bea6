"""The `safeswarm` command: its parser (each command's from its own module), `main` and the console entry."""

from __future__ import annotations

import argparse
import sys

from safeswarm.cli import bench, deploy, evaluate, report, reproduce, scenario, train
from safeswarm.cli.common import _devices_for, _Parser, check_writable
from safeswarm.errors import SafeSwarmError


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="safeswarm",
        description="Safe decentralised landing of Crazyflie swarms among crowds (SafeSwarm).")
    sub = parser.add_subparsers(dest="command", required=True)
    evaluate.add_parsers(sub)
    reproduce.add_parsers(sub)
    train.add_parsers(sub)
    report.add_parsers(sub)
    bench.add_parsers(sub)
    deploy.add_parsers(sub)
    scenario.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import shlex

    args.command_line = "safeswarm " + shlex.join(sys.argv[1:] if argv is None else argv)
    from safeswarm.runtime import configure_jax, usable_cores

    cores = usable_cores()
    devices = getattr(args, "devices", None)
    if args.func is train.cmd_sweep and args.workers is None:
        args.workers = cores
    if args.func is train.cmd_sweep:
        devices = None  # each run sets up its own devices, in its own process
    if args.func in (train.cmd_train, bench.cmd_bench_learn) and devices is None:
        devices = args.devices = _devices_for(cores, getattr(args, "worlds", None) or 1024)
    most = max(devices) if isinstance(devices, list) else devices
    try:
        if most is not None and most > cores:
            raise SafeSwarmError(f"--devices {most}: this machine gives this process {cores} core(s); "
                                 "a host device per core is the most that helps")
        configure_jax(host_devices=most)
        if getattr(args, "json", None):  # every command's --json, checked before any work
            check_writable(args.json)
        return args.func(args)
    except SafeSwarmError as err:
        print(f"safeswarm: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("safeswarm: interrupted", file=sys.stderr)
        return 130


INTERRUPT_GRACE_S = 1.5
"""Seconds Ctrl-C waits for the command to stop by itself before the process ends anyway."""


def _end_children() -> None:
    """Stop this process's worker processes (`reproduce --jobs`' pool) before it ends with 130:
    a signal sent to this process alone (`kill -INT`, not a terminal's Ctrl-C, which reaches
    the whole group) would otherwise leave them computing, orphaned."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.terminate()


def _interrupts_act_promptly() -> None:
    """Ctrl-C stops the command within INTERRUPT_GRACE_S even while the main thread waits inside
    a long XLA computation, where Python's own handler cannot run until it returns (an
    evaluation chunk, a training update: tens of seconds on a busy machine). The signal is also
    written to a pipe (`signal.set_wakeup_fd`) that a watcher thread reads; if the command has
    not ended by itself in the grace time, the watcher ends the process with 130. Every result
    file is written atomically, so what is left is the old file or none."""
    import os
    import signal
    import threading
    import time

    read, write = os.pipe()
    os.set_blocking(write, False)
    signal.set_wakeup_fd(write)

    def watch():
        while True:
            if signal.SIGINT in os.read(read, 64):
                time.sleep(INTERRUPT_GRACE_S)
                os.write(2, b"safeswarm: interrupted\n")
                _end_children()
                os._exit(130)

    threading.Thread(target=watch, name="interrupt-watch", daemon=True).start()


def entry() -> None:
    """The `safeswarm` command (console script and `python -m safeswarm`): `main` with Ctrl-C
    made prompt. Tests call `main` itself."""
    import os

    _interrupts_act_promptly()
    code = main()
    if code == 130:  # interrupted: skip the interpreter's teardown, where JAX's threads could crash it
        _end_children()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


