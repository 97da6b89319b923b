"""Station start-up benchmark: how long a `firefleet ground` on a fresh policy bank takes to
publish its first StationStatus, to serve its first (seed) policy, and to exit after a
SIGTERM sent while it is still seeding.

    python benchmarks/bench_station_start.py [--bank DIR] [--seed-cache DIR|off] [--sigterm-after-s S]
                                             [--timeout-s 600] [--out benchmarks/results/station_start.json]

The station runs as a subprocess (`python -m firefleet ground`) connecting to a listening
Zenoh session of this script on tcp/127.0.0.1; "first status" is the first StationStatus
sample received on `station/gs1/status`, "first policy" the first PolicyAnnouncement or,
for stations that seed before serving, the first status naming policy versions. With
`--sigterm-after-s S` it sends SIGTERM S seconds after the start (during seeding on a fresh
bank) and reports the seconds to exit, the exit status and whether the bank then loads.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", type=Path, default=None, help="bank directory (default: a fresh temporary one)")
    p.add_argument("--seed-cache", default=None, help="seed cache directory for the station, or 'off' "
                                                       "(default: the station's own default)")
    p.add_argument("--sigterm-after-s", type=float, default=None)
    p.add_argument("--timeout-s", type=float, default=600.0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "station_start.json")
    a = p.parse_args()

    from shared import codec, keys
    from shared.messages import PolicyAnnouncement, StationStatus
    from shared.transport import TransportConfig, ZenohTransport, free_tcp_port

    tmp = Path(tempfile.mkdtemp(prefix="bench-station-"))
    bank = a.bank or tmp / "bank"
    port, station_port = free_tcp_port(), free_tcp_port()
    cfg = tmp / "station.toml"
    lines = ["status_period_s = 0.2"]
    if a.seed_cache is not None:
        lines.append("seed_cache = false" if a.seed_cache == "off" else f"seed_cache_dir = {json.dumps(a.seed_cache)}")
    cfg.write_text("\n".join(lines) + "\n")
    events: dict[str, float] = {}
    lock = threading.Lock()
    t0 = [0.0]

    def mark(name: str) -> None:
        with lock:
            events.setdefault(name, time.monotonic() - t0[0])

    def on_status(_key: str, payload: bytes) -> None:
        st = codec.decode(payload)
        if not isinstance(st, StationStatus):
            return
        mark("first_status_s")
        if st.policy_versions:
            mark("first_policy_s")

    def on_announce(_key: str, payload: bytes) -> None:
        if isinstance(codec.decode(payload), PolicyAnnouncement):
            mark("first_policy_s")

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])) as t:
        t.subscribe(keys.station_status("gs1"), on_status)
        t.subscribe(keys.ALL_POLICY_LATEST, on_announce)
        log_path = tmp / "station.log"
        with open(log_path, "wb") as log:
            t0[0] = time.monotonic()
            proc = subprocess.Popen(
                [sys.executable, "-m", "firefleet", "ground", "--listen", f"tcp/127.0.0.1:{station_port}",
                 "--connect", f"tcp/127.0.0.1:{port}", "--bank", str(bank), "--config", str(cfg)],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp)
        result: dict = {"bank": str(bank), "seed_cache": a.seed_cache}
        try:
            deadline = t0[0] + a.timeout_s
            if a.sigterm_after_s is not None:
                while time.monotonic() < t0[0] + a.sigterm_after_s and proc.poll() is None:
                    time.sleep(0.05)
                sent = time.monotonic()
                proc.send_signal(signal.SIGTERM)
                result["sigterm_at_s"] = round(sent - t0[0], 2)
                result["exit_code"] = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
                result["exit_after_sigterm_s"] = round(time.monotonic() - sent, 2)
            else:
                while time.monotonic() < deadline and "first_policy_s" not in events and proc.poll() is None:
                    time.sleep(0.05)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    result.update({k: round(v, 2) for k, v in sorted(events.items())})
    from ground_station.phase2.bank import PolicyBank

    result["bank_versions_after"] = PolicyBank(bank).versions()
    result["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(json.dumps(result, indent=1))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"station log: {log_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
