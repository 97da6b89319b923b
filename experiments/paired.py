"""Paired % change of one arm's growth against another's, from `firefleet eval` CSVs.

    python experiments/paired.py [--metric COLUMN] [--by-scenario] BASELINE_ARM OTHER_ARM runs/eval_a/eval.csv [...]

COLUMN is an eval.csv column (default growth_km2; burnt_km2 for the total burnt area);
--by-scenario also prints the change per scenario class.

`firefleet eval` is deterministic for a seed, so arms evaluated in separate runs on the same
held-out scenarios pair exactly as if they had been run together.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from firefleet.evaluate import paired_change


def main(argv: list[str]) -> int:
    argv = list(argv)
    metric, by_scenario = "growth_km2", False
    while argv and argv[0].startswith("--"):
        flag = argv.pop(0)
        if flag == "--metric" and argv:
            metric = argv.pop(0)
        elif flag == "--by-scenario":
            by_scenario = True
        else:
            print(f"paired: unknown flag {flag!r}\n{__doc__}", file=sys.stderr)
            return 2
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    base_arm, other_arm, files = argv[0], argv[1], [Path(p) for p in argv[2:]]
    by: dict[str, dict[tuple[str, int], float]] = {}
    for f in files:
        for r in csv.DictReader(f.open()):
            if metric not in r:
                print(f"paired: no column {metric!r} in {f}", file=sys.stderr)
                return 2
            by.setdefault(r["arm"], {})[(r["scenario"], int(r["seed"]))] = float(r[metric])
    for arm in (base_arm, other_arm):
        if arm not in by:
            print(f"paired: no arm {arm!r} in {[str(f) for f in files]} (arms: {sorted(by)})", file=sys.stderr)
            return 2
    base, other = by[base_arm], by[other_arm]
    common = sorted(set(base) & set(other))
    c = paired_change({k: base[k] for k in common}, {k: other[k] for k in common})
    better = sum(other[k] < base[k] for k in common)
    print(f"{other_arm} vs {base_arm}: {c.mean:+.1f} % [{c.lo:+.1f}, {c.hi:+.1f}] {metric}, paired over {len(common)} "
          f"scenario seeds; better on {better} of {len(common)}")
    if by_scenario:
        for sc in sorted({k[0] for k in common}):
            keys = [k for k in common if k[0] == sc]
            cs = paired_change({k: base[k] for k in keys}, {k: other[k] for k in keys})
            print(f"  {sc}: {cs.mean:+.1f} % [{cs.lo:+.1f}, {cs.hi:+.1f}], better on {sum(other[k] < base[k] for k in keys)} of {len(keys)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
