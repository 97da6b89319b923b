"""Merge strategies on the held-out set (appendix A.3.7, Figure 7): one `firefleet train` run
per strategy, each bank's served policies evaluated on the same held-out scenarios, a
one-way ANOVA over the per-episode growth (and the paired change against frozen v1).

    python experiments/merge_compare.py --runs best=runs/exp_best weighted=runs/exp3@15 hybrid=runs/exp_hybrid \
        --seeds 10 --out runs/merge

`NAME=RUN@K` evaluates the snapshot that run validated after K iterations (the newest
versions then, from their eval.json), so runs of different lengths compare at the same
budget; `NAME=RUN` evaluates what the bank serves.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from scipy import stats as sstats

from firefleet.evaluate import Arm, evaluate, held_out_set, markdown_table, store_from_bank, write_csv
from ground_station.phase2.bank import EVAL_FILE, PolicyBank
from shared.activities import ActivityType
from shared.groups import Group


def snapshot_at(bank: PolicyBank, iteration: int | None) -> dict[str, int] | None:
    """Per policy, the version that was validated after `iteration` iterations (from its eval.json)."""
    if iteration is None:
        return None
    out: dict[str, int] = {}
    for g in Group:
        for a in ActivityType:
            for e in bank.all_versions(g, a):
                try:
                    if json.loads((e.path / EVAL_FILE).read_text()).get("iteration") == iteration:
                        out[f"{g.key}/{a.key}"] = e.manifest.version
                except (OSError, ValueError):
                    continue
    if len(out) != len(Group) * len(ActivityType):
        raise SystemExit(f"{bank.root}: no complete snapshot validated at iteration {iteration}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", required=True, help="NAME=TRAIN_OUT[@ITERATION]")
    p.add_argument("--sizes", nargs="+", default=["medium"])
    p.add_argument("--hotspots", nargs="+", type=int, default=[10])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--agents", type=int, default=300)
    p.add_argument("--cap-s", type=float, default=900.0)
    p.add_argument("--out", type=Path, default=Path("runs/merge"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    arms, policies = [], {}
    first_bank = None
    for spec in args.runs:
        name, _, rest = spec.partition("=")
        path, _, it = rest.partition("@")
        run = Path(path)
        bank = PolicyBank(run / "bank")
        first_bank = first_bank or bank
        arms.append(Arm(name, "bank", str(run / "bank")))
        policies[name] = store_from_bank(bank, versions=snapshot_at(bank, int(it) if it else None))
    arms.insert(0, Arm("v1-frozen", "bank", str(first_bank.root), version=1))
    scenarios = held_out_set(args.sizes, args.hotspots, args.seeds)
    rows = evaluate(arms, scenarios, args.agents, args.cap_s, policies=policies,
                    progress=lambda label, f: print(f"\r{100 * f:5.1f} % {label:60s}", end="", file=sys.stderr))
    print(file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, args.out / "merge.csv")
    groups = [[r.growth_km2 for r in rows if r.arm == a.name] for a in arms[1:]]
    f, pval = sstats.f_oneway(*groups)
    text = markdown_table(rows, "v1-frozen") + f"\nOne-way ANOVA over the strategies' per-episode growth: F = {f:.3f}, p = {pval:.3g}\n"
    (args.out / "merge.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
