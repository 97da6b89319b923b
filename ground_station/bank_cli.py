"""`firefleet ground bank`: look at and steer what the policy bank serves.

    firefleet ground bank --bank DIR list
    firefleet ground bank --bank DIR promote small/edge 7
    firefleet ground bank --bank DIR rollback small/edge [--to 5]

A running station reads the served version from the bank for every query and status, so
a promotion or rollback takes effect at its next announcement (restart it to announce at once).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ground_station.phase2.bank import (
    BankWriteError,
    PolicyBank,
    PolicyNotFound,
    parse_bank_key,
)
from shared.activities import ActivityType
from shared.cliutil import OneLineParser, fail
from shared.groups import Group


def _key(text: str) -> tuple[Group, ActivityType]:
    try:
        return parse_bank_key(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv: list[str] | None = None, prog: str = "firefleet ground bank") -> int:
    p = OneLineParser(prog=prog, description="List, promote and roll back policy versions in a bank.")
    p.add_argument("--bank", type=Path, required=True, help="policy bank directory")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="every version with lineage, score and what is served")
    pr = sub.add_parser("promote", help="serve a version from now on")
    pr.add_argument("policy", type=_key, help="group/activity, e.g. small/edge")
    pr.add_argument("version", type=int)
    rb = sub.add_parser("rollback", help="serve the previously served version again (or --to V)")
    rb.add_argument("policy", type=_key, help="group/activity, e.g. small/edge")
    rb.add_argument("--to", type=int, default=None, help="version to serve instead of the previous one")
    args = p.parse_args(argv)
    if not args.bank.is_dir():
        return fail(prog, f"no policy bank at {args.bank}")
    bank = PolicyBank(args.bank)
    try:
        if args.cmd == "list":
            out = {}
            for g in Group:
                for a in ActivityType:
                    served = bank.served(g, a)
                    out[f"{g.key}/{a.key}"] = {
                        "served": served.manifest.version if served else None,
                        "versions": [{"version": e.manifest.version, "score": bank.eval_score(e), **bank.lineage(e)}
                                     for e in bank.all_versions(g, a)],
                    }
            print(json.dumps(out, indent=1))
        elif args.cmd == "promote":
            g, a = args.policy
            bank.promote(g, a, args.version, "operator")
            print(f"serving {g.key}/{a.key} v{args.version}")
        else:
            g, a = args.policy
            v = bank.rollback(g, a, args.to)
            print(f"serving {g.key}/{a.key} v{v}")
    except (PolicyNotFound, BankWriteError) as e:  # a full disk under promote/rollback: one line
        return fail(prog, str(e))
    return 0
