"""`safeswarm report`: figures of a run folder or a flight log."""

from __future__ import annotations

import argparse
from pathlib import Path

from safeswarm.cli.common import _check_writable
from safeswarm.errors import SafeSwarmError

ABOUT = dict(
    help="training curves of a run folder, or a flight log drawn (PNG)",
    description="Agent reward, value loss, success and collision rate, drone landing "
                "rate and filter interventions over training; or, for a flight folder "
                "of `safeswarm deploy`, its tracks and timeline with the interlock events.",
)
"""The command's line in `safeswarm --help` and the opening of its own."""


def cmd_report(args: argparse.Namespace) -> int:
    from safeswarm.report.training import training_figure

    run = Path(args.run)
    if not run.is_dir():
        raise SafeSwarmError(f"report {args.run}: no such run folder")
    if args.out:
        _check_writable(args.out, "--out")
    if (run / "flight.json").is_file():
        from safeswarm.report.flight import flight_figure

        print("wrote " + " and ".join(str(p) for p in flight_figure(run, Path(args.out) if args.out else None)))
        return 0
    out = training_figure(run, Path(args.out) if args.out else None)
    print(f"wrote {out}")
    return 0


def add_parsers(sub) -> None:
    rp = sub.add_parser("report", **ABOUT)
    rp.add_argument("run", help="a folder written by `safeswarm train`, or by `safeswarm deploy`")
    rp.add_argument("--out", help="PNG file (default: RUN/training.png)")
    rp.set_defaults(func=cmd_report)
