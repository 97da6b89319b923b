"""Merge the CSVs of several `firefleet experiment algorithms` output folders into one.

The comparison is run as several invocations side by side (one per core, different `--arms` and
`--first-seed`), each with its own `--out`, because two processes writing one folder's CSVs
would race. This folds them into one folder that `--part report` reads:

    python experiments/merge_algorithm_runs.py --into runs/alg_report docs/data/algorithms runs/s14a runs/s14b

Later folders win for the same (arm, seed, budget) row (or, for the validation, the same
(algorithm, batch, collection)); every folder's `algorithms_runs.txt` lines are kept in order,
with `--note DIR=TEXT` appended to the lines that folder adds (what ran beside it).
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from firefleet.experiments.algorithms import NAME, VALIDATION_KEY, _merge_keyed, _merge_rows, _read

ROW_FILES = (f"{NAME}.csv", f"{NAME}_curve.csv")
VALIDATION_FILES = (f"{NAME}_validation.csv", f"{NAME}_validation_curve.csv")
RUNS = f"{NAME}_runs.txt"


def merge(into: Path, sources: list[Path], notes: dict[str, str]) -> None:
    into.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    for src in sources:
        if not src.is_dir():
            raise SystemExit(f"not a folder: {src}")
        for name in ROW_FILES:
            if (src / name).exists():
                _merge_rows(into / name, _read(src / name))
        for name in VALIDATION_FILES:
            if (src / name).exists():
                _merge_keyed(into / name, _read(src / name), VALIDATION_KEY)
        if (src / RUNS).exists():
            note = notes.get(str(src), "")
            for line in (src / RUNS).read_text().strip().splitlines():
                line = line.rstrip()
                line = line + (f" ({note})" if note else "")
                if line not in lines:
                    lines.append(line)
    (into / RUNS).write_text("".join(f"{line}\n" for line in lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--into", type=Path, required=True, help="the folder to write (its old CSVs are replaced)")
    p.add_argument("--note", action="append", default=[], metavar="DIR=TEXT",
                   help="appended to the run lines DIR adds, e.g. what ran beside it")
    p.add_argument("sources", nargs="+", type=Path)
    a = p.parse_args()
    notes = dict(n.split("=", 1) for n in a.note)
    if a.into.exists():
        shutil.rmtree(a.into)
    merge(a.into, a.sources, notes)
    print(f"merged {len(a.sources)} folders into {a.into}")


if __name__ == "__main__":
    main()
