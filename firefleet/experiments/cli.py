"""`firefleet experiment NAME [--quick] [--seeds N] [--out DIR] [--results-md FILE]`.

Writes OUT/NAME.csv (and NAME_*.csv), NAME_*.png and OUT/NAME.md; with --results-md the
section between `<!-- experiment:NAME -->` and `<!-- /experiment:NAME -->` of that file is
replaced in place (appended once when the markers are not there yet).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import shlex
import sys
from pathlib import Path

from firefleet.experiments import EXPERIMENTS, Missing
from firefleet.experiments.output import publish_images, replace_section


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Re-measure one result of the paper: CSV, PNG plots and a Markdown section. "
        "Experiments: " + ", ".join(f"{n}" + (" (not implemented yet)" if isinstance(m, Missing) else "")
                                    for n, m in EXPERIMENTS.items()) + "."))
    sub = p.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    for name, mod in EXPERIMENTS.items():
        sp = sub.add_parser(name, help=("not implemented yet: " + mod.needs) if isinstance(mod, Missing) else None)
        sp.add_argument("--quick", action="store_true", help="CI scale: minutes, checks only that results are well formed")
        sp.add_argument("--seeds", type=int, default=None, help="held-out seeds per scenario (default 10; quick: 1)")
        sp.add_argument("--out", type=Path, default=Path("runs/experiments"), help="output directory (default runs/experiments)")
        sp.add_argument("--results-md", type=Path, default=None, metavar="FILE",
                        help="replace this experiment's marked section of FILE (e.g. docs/results.md) in place")
        sp.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
        if not isinstance(mod, Missing):
            importlib.import_module(f"firefleet.experiments.{mod}").add_arguments(sp)
    return p


def main(argv: list[str] | None = None, prog: str = "firefleet experiment") -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    mod = EXPERIMENTS[args.experiment]
    if isinstance(mod, Missing):
        print(f"{prog} {args.experiment}: not implemented yet: it needs {mod.needs}", file=sys.stderr)
        return 2
    args.command_line = shlex.join(["firefleet", "experiment", *argv])
    import torch

    torch.set_num_threads(1)  # the evaluation is many small forward passes: threads only contend
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        section = importlib.import_module(f"firefleet.experiments.{mod}").run(args, args.out)
        md_path = args.out / f"{section.name}.md"
        md_path.write_text(section.markdown)
        if args.results_md is not None:
            replace_section(args.results_md, section.name, publish_images(args.results_md, section))
    except ValueError as e:  # bad arguments or inputs (records.RecordsError is one)
        print(f"{prog} {args.experiment}: {e}", file=sys.stderr)
        return 2
    print(section.markdown)
    print("wrote " + ", ".join(str(f) for f in [*section.files, md_path])
          + (f"; section `{section.name}` of {args.results_md}" if args.results_md else ""), file=sys.stderr)
    return 0
