"""Command line: ``python -m quadlib reproduce [--quick] [--only 01 02 ...] [-p NAME VALUE ...]``,
``python -m quadlib bench`` and ``python -m quadlib kernel`` (registers the notebooks' Jupyter kernel)."""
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

    logging.basicConfig(level=logging.WARNING, format="[reproduce] %(message)s", stream=sys.stderr)
    for name in ("quadlib.reproduction.pipeline", "quadlib.reproduction.publish"):
        logging.getLogger(name).setLevel(logging.INFO)
    # nbconvert warns on every report that the notebooks' figures carry no alternative text (it supplies one)
    logging.getLogger("traitlets").setLevel(logging.ERROR)
    extra = {name: parameter_value(value) for name, value in (args.parameter or [])}
    try:
        index = reproduce(quick=args.quick, only=args.only, output_root=args.output_root,
                          reports_dir=args.reports_dir, extra_parameters=extra)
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
    rep.add_argument("-p", "--parameter", nargs=2, action="append", metavar=("NAME", "VALUE"),
                     help="a notebook parameter (as papermill's -p); a name the notebooks do not declare is an "
                          "error")
    bench = sub.add_parser("bench", help="NMPC backend and GA benchmark (writes results/bench.json)")
    bench.add_argument("--quick", action="store_true", help="short benchmark for CI")
    bench.add_argument("--output", type=Path, default=None, help="JSON file (default results/bench.json)")
    sub.add_parser("kernel", help="register the notebooks' Jupyter kernel 'quadlib' inside this environment")
    args = parser.parse_args(argv)

    if args.command == "reproduce":
        return _reproduce(args)
    if args.command == "bench":
        from quadlib.reproduction.bench import main as bench_main

        return bench_main(quick=args.quick, output=args.output)
    if args.command == "kernel":
        from quadlib.reproduction.kernel import register_kernel

        print(f"kernel 'quadlib': {register_kernel()}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
