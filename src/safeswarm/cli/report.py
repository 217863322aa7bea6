"""`safeswarm report`: figures of a run folder or a flight log."""

from __future__ import annotations

import argparse
from pathlib import Path

from safeswarm.cli.common import check_writable
from safeswarm.errors import SafeSwarmError

ABOUT = dict(
    help="training curves of a run folder, a flight log drawn (PNG), or the table of evaluations on record",
    description="Agent reward, value loss, success and collision rate, drone landing "
                "rate and filter interventions over training; or, for a flight folder "
                "of `safeswarm deploy`, its tracks and timeline with the interlock events; "
                "or, with --results DIR, a markdown table of every `safeswarm eval --json` file in DIR "
                "with its command and date (printed, or written into --into PAGE between its markers).",
)
"""The command's line in `safeswarm --help` and the opening of its own."""


def cmd_results(args: argparse.Namespace) -> int:
    from safeswarm.report.results_table import table, write_into

    if args.run or args.out:
        raise SafeSwarmError("--results: not with a RUN folder or --out (use --into PAGE)")
    if args.into:
        print(f"wrote {write_into(Path(args.into), Path(args.results))}")
    else:
        print(table(Path(args.results)), end="")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from safeswarm.report.training import training_figure

    if args.results:
        return cmd_results(args)
    if args.into:
        raise SafeSwarmError("--into: only with --results DIR")
    if not args.run:
        raise SafeSwarmError("report: give a RUN folder, or --results DIR")
    run = Path(args.run)
    if not run.is_dir():
        raise SafeSwarmError(f"report {args.run}: no such run folder")
    if args.out:
        check_writable(args.out, "--out")
    if (run / "flight.json").is_file():
        from safeswarm.report.flight import flight_figure

        print("wrote " + " and ".join(str(p) for p in flight_figure(run, Path(args.out) if args.out else None)))
        return 0
    out = training_figure(run, Path(args.out) if args.out else None)
    print(f"wrote {out}")
    return 0


def add_parsers(sub) -> None:
    rp = sub.add_parser("report", **ABOUT)
    rp.add_argument("run", nargs="?", help="a folder written by `safeswarm train`, or by `safeswarm deploy`")
    rp.add_argument("--out", help="PNG file (default: RUN/training.png)")
    rp.add_argument("--results", metavar="DIR", help="tabulate the `safeswarm eval --json` files in DIR instead")
    rp.add_argument("--into", metavar="PAGE", help="with --results: write the table into this markdown page, "
                                                   "between its evaluation markers (docs/results.md has them)")
    rp.set_defaults(func=cmd_report)
