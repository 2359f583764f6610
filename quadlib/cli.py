"""Command line: ``python -m quadlib reproduce [--quick] [--only 01 02 ...] [-p NAME VALUE ...]
[--jobs N | --serial]``, ``python -m quadlib bench``, ``python -m quadlib evidence``, ``python -m quadlib study
<name> [--quick] [--scheduler tcp://host:8786] [--output DIR]`` and ``python -m quadlib kernel`` (registers the
notebooks' Jupyter kernel)."""
from __future__ import annotations

import argparse
import ast
import logging
import sys
from pathlib import Path


def parameter_value(text: str):
    """A ``-p`` value: a Python literal (``3``, ``0.5``, ``True``, ``'ipopt'``) or else the text itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _reproduce(args) -> int:
    from quadlib.reproduction.pipeline import NotebookExecutionError, reproduce, resolve_folders
    from quadlib.reproduction.publish import OutputBusyError

    handler = _CurrentStream("stderr")
    handler.addFilter(_quiet_cluster)                     # the in-process scheduler's and nannies' INFO chatter
    logging.basicConfig(level=logging.WARNING, format="[reproduce] %(message)s", handlers=[handler])
    for name in ("quadlib.reproduction.pipeline", "quadlib.reproduction.publish", "quadlib.reproduction.jobs"):
        logging.getLogger(name).setLevel(logging.INFO)
    # nbconvert warns on every report that the notebooks' figures carry no alternative text (it supplies one)
    logging.getLogger("traitlets").setLevel(logging.ERROR)
    extra = {name: parameter_value(value) for name, value in (args.parameter or [])}
    try:
        index = reproduce(quick=args.quick, only=args.only, output_root=args.output_root,
                          reports_dir=args.reports_dir, extra_parameters=extra, workers=args.jobs,
                          serial=args.serial)
    except (NotebookExecutionError, OutputBusyError, RuntimeError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    output_root, _ = resolve_folders(args.quick, args.output_root, args.reports_dir)
    print(f"figures: {output_root / 'figures'}\nresults: {output_root / 'results'}\nreports: {index}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadlib", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="execute the notebooks, write figures, tables and HTML reports")
    rep.add_argument("--quick", action="store_true", help="quick (smoke) mode, outputs under reports/quick/")
    rep.add_argument("--only", nargs="+", metavar="NOTEBOOK", help="notebook names or number prefixes (01 ...)")
    rep.add_argument("--output-root", type=Path, default=None,
                     help="folder receiving figures/ and results/ (relative to the current directory)")
    rep.add_argument("--reports-dir", type=Path, default=None,
                     help="folder receiving executed notebooks and HTML (relative to the current directory)")
    how = rep.add_mutually_exclusive_group()
    how.add_argument("-j", "--jobs", "--workers", dest="jobs", type=int, default=None, metavar="N",
                     help="notebooks run at once: worker processes of the Dask LocalCluster (default: the cores)")
    how.add_argument("--serial", action="store_true",
                     help="one notebook after another in this process, no cluster (debugging)")
    rep.add_argument("-p", "--parameter", nargs=2, action="append", metavar=("NAME", "VALUE"),
                     help="a notebook parameter (as papermill's -p); a name the notebooks do not declare is an "
                          "error")
    bench = sub.add_parser("bench", help="NMPC backend, GA and formation-speed benchmark (writes results/bench.json); "
                                         "'bench ga': the PD tuners compared (results/ga_comparison.json)")
    bench.add_argument("what", nargs="?", choices=("all", "ga"), default="all", help="which benchmark")
    bench.add_argument("--quick", action="store_true", help="short benchmark for CI")
    bench.add_argument("--output", type=Path, default=None, help="JSON file (default results/bench.json)")
    bench.add_argument("--only", choices=("study", "formation", "solve"), default=None,
                       help="run only this section and update it in the JSON file (study: runs/s serial vs Dask; "
                            "formation: the formation engine's speed, 3 and 20 agents; solve: one NMPC solve "
                            "against its Riccati kernel call)")
    study = sub.add_parser("study", help="run a named parameter study on Dask (rows in a Parquet store)")
    study.add_argument("name", nargs="?", help="study name (--list shows them)")
    study.add_argument("--quick", action="store_true", help="the study's quick size (CI)")
    study.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="existing Dask scheduler, e.g. tcp://host:8786 (default: $QUADLIB_DASK_SCHEDULER, "
                            "else a LocalCluster with one worker per core)")
    study.add_argument("--output", type=Path, default=None, help="store folder (default results/studies/<study>)")
    study.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: cores)")
    study.add_argument("--connect-timeout", type=float, default=None, metavar="SECONDS",
                       help="how long to wait for an existing scheduler (default 5 s)")
    study.add_argument("--list", action="store_true", help="list the defined studies and exit")
    sub.add_parser("evidence", help="recompute the evidence of the as_run profile's switches and the metric "
                                    "candidates (results/profile_evidence.json; outside make reproduce)")
    sub.add_parser("kernel", help="register the notebooks' Jupyter kernel 'quadlib' inside this environment")
    args = parser.parse_args(argv)

    if args.command == "reproduce":
        return _reproduce(args)
    if args.command == "bench":
        _show_library_messages("stdout")               # the benchmark's report
        if args.only == "study":
            from quadlib.reproduction.bench import study_main

            return study_main(quick=args.quick, output=args.output)
        if args.only == "formation":
            from quadlib.reproduction.bench_formation import main as formation_main

            return formation_main(quick=args.quick, output=args.output)
        if args.only == "solve":
            from quadlib.reproduction.bench_solve import main as solve_main

            return solve_main(quick=args.quick, output=args.output)
        from quadlib.reproduction.bench import main as bench_main
        from quadlib.reproduction.bench import main_ga

        if args.what == "ga":
            return main_ga(quick=args.quick, output=args.output)
        return bench_main(quick=args.quick, output=args.output)
    if args.command == "study":
        return _study(args)
    if args.command == "evidence":
        from quadlib.reproduction.profile_evidence import write_evidence

        write_evidence()
        print("wrote results/profile_evidence.json")
        return 0
    if args.command == "kernel":
        from quadlib.reproduction.kernel import register_kernel

        print(f"kernel 'quadlib': {register_kernel()}")
        return 0
    return 2


def _quiet_cluster(record: logging.LogRecord) -> bool:
    """Let Dask's own messages through only from WARNING up (distributed sets its loggers' levels itself when
    a cluster starts, so a logger level set here does not hold)."""
    return record.levelno >= logging.WARNING or record.name.split(".")[0] not in ("distributed", "tornado", "bokeh")


class _CurrentStream(logging.StreamHandler):
    """A handler writing to whatever ``sys.stdout`` / ``sys.stderr`` is when a message is emitted (not the
    stream object of the moment it was made: a caller that swaps the streams, e.g. pytest's capture, may
    close the old one)."""

    def __init__(self, name: str) -> None:
        self.stream_name = name
        super().__init__()

    @property
    def stream(self):
        return getattr(sys, self.stream_name)

    @stream.setter
    def stream(self, value) -> None:              # logging.StreamHandler.__init__ sets it; always current
        pass


def _show_library_messages(stream_name: str) -> None:
    """Show the library's INFO messages (it logs, it does not print) on ``sys.<stream_name>``, once."""
    logger = logging.getLogger("quadlib")
    if not any(getattr(h, "quadlib_cli", False) for h in logger.handlers):
        handler = _CurrentStream(stream_name)
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler.quadlib_cli = True
        logger.addHandler(handler)
    logger.setLevel(logging.INFO)


def _study(args) -> int:
    """``quadlib study``: 0 when every run of the design is stored (failed runs are rows too), 1 otherwise."""

    from quadlib.simulation.studies import STUDIES, get_study, run_study
    from quadlib.simulation.studies.engine import CONNECT_TIMEOUT_S

    if args.list or not args.name:
        for name, named in STUDIES.items():
            print(f"{name:20s} {len(named.full.runs()):5d} runs ({len(named.quick.runs())} quick)  {named.description}")
        if not args.list:
            print("error: name a study (above), e.g. python -m quadlib study formation --quick", file=sys.stderr)
        return 0 if args.list else 2
    _show_library_messages("stderr")                   # the study's progress messages
    try:
        report = run_study(get_study(args.name, quick=args.quick), args.output, scheduler=args.scheduler,
                           n_workers=args.workers,
                           connect_timeout=CONNECT_TIMEOUT_S if args.connect_timeout is None else args.connect_timeout)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: the rows received are stored; run the same command again to continue", file=sys.stderr)
        return 130
    return 0 if report.complete else 1                  # the summary and the dashboard address are logged


if __name__ == "__main__":
    sys.exit(main())
