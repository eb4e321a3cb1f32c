"""The ``stiffspring`` command: ``stiffspring build``, ``study run|status|export|plot``, ``animate``, ``export-vtk``."""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys

from .executors import WorkerStartupError
from .spec import DEFAULT_TIMEOUT, SpecError
from .store import StudyMismatch


DB_HELP = "the study's results database (SQLite), as written by `stiffspring study run --db`"
#: Exit status of `study run` when every run of the call failed (2: refused before running, 130: interrupted).
ALL_RUNS_FAILED = 1

#: One example per study action, shown by ``stiffspring --help`` and ``stiffspring study --help``.
STUDY_EXAMPLES = """examples:
  stiffspring study run studies/eps_question.toml --db out/eps.sqlite   run or resume a study
  stiffspring study status --db out/eps.sqlite                         what it holds (JSON)
  stiffspring study export --db out/eps.sqlite --csv out/eps.csv       one CSV row per point
  stiffspring study plot --db out/eps.sqlite --x h --y k --value constraint_error_max --out out/eps.png
                                                                       heat map of a summary"""


#: The commands, each with an example, shown by ``stiffspring --help``.
COMMANDS = """commands:
  build       build the FMUs and the SSP, e.g. stiffspring build --out fmus
  study       parameter studies over an FMU
  animate     draw a recorded run (MassSpring's `record`) as a GIF or mp4, e.g.
              stiffspring animate run.npys --out run.gif
  export-vtk  write a recorded run as a VTK time series for ParaView, e.g.
              stiffspring export-vtk run.npys --out run_vtk
"""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stiffspring", description="stiffspring tools",
                                     epilog=COMMANDS + "\n" + STUDY_EXAMPLES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    # listed for --help only: main() hands `build ...` to stiffspring.build before parsing
    commands.add_parser("build", help="build the FMUs and the SSP (default folder: dist/)", add_help=False)
    commands.add_parser("animate", help="draw a recorded run as a GIF or mp4 (stiffspring animate --help)",
                        add_help=False)
    commands.add_parser("export-vtk", help="write a recorded run as a VTK time series for ParaView (stiffspring "
                                           "export-vtk --help)", add_help=False)
    study = commands.add_parser("study", help="parameter studies over an FMU", epilog=STUDY_EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = study.add_subparsers(dest="action", required=True)

    run = actions.add_parser("run", help="run (or resume) a study; results go into the SQLite database")
    run.add_argument("spec", help="the study spec (TOML)")
    run.add_argument("--db", required=True, help="the results database (SQLite; created if missing)")
    run.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    run.add_argument("--scheduler", default=None, help="address of a Dask distributed scheduler (tcp://host:port)")
    run.add_argument("--retry-failed", action="store_true", help="also re-run points that failed before")
    run.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                     help=f"seconds per run before it is stopped and stored as timeout (default: the spec's "
                          f"`timeout`, else {DEFAULT_TIMEOUT:g})")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")

    status = actions.add_parser("status", help="what a study database holds")
    status.add_argument("--db", required=True, help=DB_HELP)

    export = actions.add_parser("export", help="one row per parameter point, as CSV")
    export.add_argument("--db", required=True, help=DB_HELP)
    export.add_argument("--csv", required=True, help="the CSV file to write")

    plot = actions.add_parser("plot", help="heat map of a summary over two swept parameters (PNG)")
    plot.add_argument("--db", required=True, help=DB_HELP)
    plot.add_argument("--x", required=True, help="swept parameter on the x axis (e.g. h)")
    plot.add_argument("--y", required=True, help="swept parameter on the y axis (e.g. k)")
    plot.add_argument("--value", required=True, help="summary column (e.g. constraint_error_max)")
    plot.add_argument("--facet", default=None, help="one panel per value of this swept parameter (e.g. method)")
    plot.add_argument("--linear", action="store_true", help="linear colour scale (default: logarithmic)")
    plot.add_argument("--threshold", type=float, default=None, metavar="VALUE",
                      help="the question's bound (e.g. 1e-3): cells at or below it are outlined")
    plot.add_argument("--out", required=True, help="the PNG to write")
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["build"]:  # its own options (argparse's REMAINDER would not pass a leading --out on)
        from .build import main as build_main

        return build_main(argv[1:], prog="stiffspring build")
    if argv[:1] == ["animate"]:  # (its own options, as build's)
        from .animate import main as animate_main

        return animate_main(argv[1:])
    if argv[:1] == ["export-vtk"]:
        from .vtk_export import main as export_vtk_main

        return export_vtk_main(argv[1:])
    args = _parser().parse_args(argv)
    from . import study

    try:
        if args.action == "run":
            report = study.run_study(args.spec, args.db, workers=args.workers, scheduler=args.scheduler,
                                     progress=not args.no_progress, retry_failed=args.retry_failed,
                                     timeout=args.timeout)
            state = "interrupted" if report.interrupted else "finished"
            extended = f" (this spec added {report.added} points)" if report.added else ""
            print(f"study {state}: {report.computed} runs now ({report.failed} failed), {report.already_done} "
                  f"stored before{extended}, {report.remaining} remaining of {report.total}; {report.seconds:.1f} s")
            if report.failed:
                print(("stiffspring: every run failed: " if report.all_failed else "") + report.failure_summary(),
                      file=sys.stderr)
            if report.interrupted:
                print("run the same command again to resume: finished points are kept", file=sys.stderr)
                return 130
            return ALL_RUNS_FAILED if report.all_failed else 0
        if args.action == "status":
            print(json.dumps(study.study_status(args.db), indent=2))
            return 0
        if args.action == "export":
            rows = study.export_csv(args.db, args.csv)
            print(f"{rows} rows written to {args.csv}")
            return 0
        out = study.plot_heatmap(args.db, x=args.x, y=args.y, value=args.value, out=args.out, facet=args.facet,
                                 log=not args.linear, threshold=args.threshold)
        print(f"written: {out}")
        return 0
    except (SpecError, StudyMismatch, WorkerStartupError, FileNotFoundError, ValueError) as error:
        print(f"stiffspring: error: {error}", file=sys.stderr)
        return 2
    except sqlite3.DatabaseError as error:  # damage found past the header check
        print(f"stiffspring: error: the study database {args.db}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
