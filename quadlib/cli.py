"""Command line: ``python -m quadlib reproduce [--quick] [--only 01 02 ...]`` and ``python -m quadlib bench``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadlib", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="execute the notebooks, write figures, tables and HTML reports")
    rep.add_argument("--quick", action="store_true", help="quick (smoke) mode, outputs under reports/quick/")
    rep.add_argument("--only", nargs="+", metavar="NOTEBOOK", help="notebook names or number prefixes (01 ...)")
    rep.add_argument("--output-root", type=Path, default=None, help="folder receiving figures/ and results/")
    rep.add_argument("--reports-dir", type=Path, default=None, help="folder receiving executed notebooks and HTML")
    bench = sub.add_parser("bench", help="NMPC backend and GA benchmark (writes results/bench.json); "
                                         "'bench ga': the PD tuners compared (results/ga_comparison.json)")
    bench.add_argument("what", nargs="?", choices=("all", "ga"), default="all", help="which benchmark")
    bench.add_argument("--quick", action="store_true", help="short benchmark for CI")
    bench.add_argument("--output", type=Path, default=None, help="JSON file (default results/bench.json)")
    args = parser.parse_args(argv)

    if args.command == "reproduce":
        from quadlib.reproduction.pipeline import NotebookExecutionError, reproduce

        try:
            index = reproduce(quick=args.quick, only=args.only, output_root=args.output_root,
                              reports_dir=args.reports_dir)
        except (NotebookExecutionError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"reports: {index}")
        return 0
    if args.command == "bench":
        from quadlib.reproduction.bench import main as bench_main
        from quadlib.reproduction.bench import main_ga

        if args.what == "ga":
            return main_ga(quick=args.quick, output=args.output)
        return bench_main(quick=args.quick, output=args.output)
    return 2


if __name__ == "__main__":
    sys.exit(main())
