"""Fault benchmark: every network decoder against >= 100 000 random and mutated payloads.

    python benchmarks/bench_faults.py [--quick] [--payloads 100000] [--seed 1] [--out benchmarks/results/faults.json]

The decoders and mutators are tests/faults/fuzzkit.py's (the same ones the CI-sized
hypothesis suite in tests/faults/test_fuzz_decoders.py draws from), driven here by a seeded
`random.Random` loop, which is much faster than hypothesis. Per decoder it prints and writes
(JSON, and CSV beside it): payloads, accepted, dropped by reason, crashes (any exception but
BadMessage: must be 0), undocumented reasons (must be 0), whether every reject was counted by
the DropCounter, and payloads per second. Exit status 1 if any decoder crashed.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import platform
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="2 000 payloads per decoder (CI)")
    p.add_argument("--payloads", type=int, default=100_000, help="payloads per decoder")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "faults.json")
    a = p.parse_args()
    n = 2_000 if a.quick else a.payloads
    logging.disable(logging.WARNING)  # first-drop warnings, thousands of kinds: counted, not printed

    from shared import codec
    from tests.faults.fuzzkit import (
        AGENT,
        Outcome,
        all_seeds,
        fuzz_key,
        mutate,
        run_one,
        targets,
    )

    pool = all_seeds()
    rows = []
    for t in targets():
        rng = random.Random(f"{a.seed}/{t.name}")
        out, drops = Outcome(), codec.DropCounter()
        t0 = time.perf_counter()
        for _ in range(n):
            payload = mutate(rng, t, pool)
            key = fuzz_key(rng, t) if rng.random() < 0.3 else t.key_for(AGENT)
            run_one(t, key, payload, out, drops)
        dt = time.perf_counter() - t0
        counted = {k.split("/")[-1]: v for k, v in drops.snapshot().items()}
        row = {
            "decoder": t.name, "payloads": out.payloads, "accepted": out.accepted,
            "dropped": sum(out.dropped.values()), "dropped_by_reason": dict(sorted(out.dropped.items())),
            "crashes": sum(out.crashes.values()), "crashes_by_type": out.crashes,
            "undocumented_reasons": out.bad_reasons, "all_drops_counted": counted == out.dropped,
            "payloads_per_s": round(out.payloads / dt), "seconds": round(dt, 2),
        }
        if out.first_crash is not None:
            row["first_crash"] = out.first_crash[0]
            row["first_crash_payload_hex"] = out.first_crash[1][:256].hex()
        rows.append(row)
        reasons = " ".join(f"{k}={v}" for k, v in row["dropped_by_reason"].items())
        print(f"{t.name:28s} {row['payloads']:>8d} payloads  {row['accepted']:>6d} accepted  {row['dropped']:>7d} dropped "
              f"({reasons})  {row['crashes']} crashes  {row['payloads_per_s']:>7d}/s", flush=True)
    res = {
        "quick": a.quick, "seed": a.seed, "payloads_per_decoder": n,
        "total_payloads": sum(r["payloads"] for r in rows), "total_crashes": sum(r["crashes"] for r in rows),
        "all_drops_counted": all(r["all_drops_counted"] for r in rows),
        "decoders": rows,
        "machine": f"{platform.machine()} {platform.processor() or ''} cores={os.cpu_count()}".strip(),
        "python": platform.python_version(),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    with open(a.out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["decoder", "payloads", "accepted", "dropped", "dropped_by_reason", "crashes", "all_drops_counted",
                    "payloads_per_s"])
        for r in rows:
            w.writerow([r["decoder"], r["payloads"], r["accepted"], r["dropped"], json.dumps(r["dropped_by_reason"]),
                        r["crashes"], r["all_drops_counted"], r["payloads_per_s"]])
    print(f"total {res['total_payloads']} payloads, {res['total_crashes']} crashes, every drop counted: "
          f"{res['all_drops_counted']}; wrote {a.out} and {a.out.with_suffix('.csv')}")
    return 1 if res["total_crashes"] or not res["all_drops_counted"] else 0


if __name__ == "__main__":
    sys.exit(main())
