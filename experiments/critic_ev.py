"""The critic's explained variance of training runs, from their `updates.csv`, as a Markdown table.

    python experiments/critic_ev.py RUN_DIR [RUN_DIR ...] [--last K]

Per run: the median over every update, the median over the updates of the last K iterations
(default 10), the same weighted by each update's transitions (the lines that carry the
data count for it), and per (group, activity) line the median with its transitions per
update. The explained variance is `losses/explained_variance` (docs/metrics.md): the values
the advantages were computed with, from the critic as the previous update left it, against
the returns of the new batch.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path

EV = "losses/explained_variance"


def _weighted_median(values: list[float], weights: list[float]) -> float:
    pairs = sorted(zip(values, weights))
    half = sum(weights) / 2.0
    acc = 0.0
    for v, w in pairs:
        acc += w
        if acc >= half:
            return v
    return pairs[-1][0]


def summarise(run: Path, last: int) -> tuple[list[str], list[str]]:
    rows = [r for r in csv.DictReader((run / "updates.csv").open()) if r.get(EV) not in (None, "", "nan")]
    ev = [float(r[EV]) for r in rows]
    n = [float(r["data/transitions"]) for r in rows]
    top = max(int(r["iteration"]) for r in rows)
    late = [i for i, r in enumerate(rows) if int(r["iteration"]) > top - last]
    head = [f"`{run}`", str(len(rows)), f"{statistics.median(ev):.2f}", f"{statistics.median([ev[i] for i in late]):.2f}",
            f"{_weighted_median(ev, n):.2f}", f"{_weighted_median([ev[i] for i in late], [n[i] for i in late]):.2f}"]
    by: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(rows):
        by[r["policy"]].append(i)
    lines = [f"{k} {statistics.median([ev[i] for i in idx]):.2f} ({statistics.median([n[i] for i in idx]):.0f})"
             for k, idx in sorted(by.items())]
    return head, lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="critic_ev", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--last", type=int, default=10, help="iterations counted as 'late' (default 10)")
    a = p.parse_args(argv)
    print(f"| run | updates | EV median | last {a.last} it. | transition-weighted | last {a.last}, weighted | "
          "per line: median (transitions per update) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for run in a.runs:
        head, lines = summarise(run, a.last)
        print("| " + " | ".join(head) + " | " + "; ".join(lines) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
