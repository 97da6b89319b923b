"""Paired % change of one arm's growth against another's, from `firefleet eval` CSVs.

    python experiments/paired.py BASELINE_ARM OTHER_ARM runs/eval_a/eval.csv [runs/eval_b/eval.csv ...]

`firefleet eval` is deterministic for a seed, so arms evaluated in separate runs on the same
held-out scenarios pair exactly as if they had been run together.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from firefleet.evaluate import paired_change


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    base_arm, other_arm, files = argv[0], argv[1], [Path(p) for p in argv[2:]]
    by: dict[str, dict[tuple[str, int], float]] = {}
    for f in files:
        for r in csv.DictReader(f.open()):
            by.setdefault(r["arm"], {})[(r["scenario"], int(r["seed"]))] = float(r["growth_km2"])
    for arm in (base_arm, other_arm):
        if arm not in by:
            print(f"paired: no arm {arm!r} in {[str(f) for f in files]} (arms: {sorted(by)})", file=sys.stderr)
            return 2
    base, other = by[base_arm], by[other_arm]
    common = sorted(set(base) & set(other))
    c = paired_change({k: base[k] for k in common}, {k: other[k] for k in common})
    better = sum(other[k] < base[k] for k in common)
    print(f"{other_arm} vs {base_arm}: {c.mean:+.1f} % [{c.lo:+.1f}, {c.hi:+.1f}] growth, paired over {len(common)} "
          f"scenario seeds; better on {better} of {len(common)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
