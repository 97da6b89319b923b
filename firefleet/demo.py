"""`firefleet demo`: a ground station and a simulated swarm on loopback, nothing else to start.

Station and swarm are separate Zenoh sessions (peer mode, multicast scouting off, an explicit
tcp/127.0.0.1 endpoint on a free port, so parallel runs never cross-talk). The station runs
on a thread of this process; everything between the two crosses Zenoh. The summary that the
demo writes combines the simulator's ground truth with the station's status.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

from ground_station.cli import add_live_args
from ground_station.config import LiveConfig, RecordingConfig, StationConfig, check_live
from ground_station.station import Station
from shared import codec, keys
from shared.clock import WallClock
from shared.messages import StationStatus
from shared.cliutil import LOG_LEVELS, OneLineParser, fail
from shared.errors import ConfigError, TransportError
from shared.geo import SITL_HOME
from shared.signing import StationSigner
from shared.transport import ZenohTransport, loopback_pair_configs
from sim.cli import add_pacing_args, add_scenario_args, scenario_from_args, swarm_config_from_args
from sim.swarm import SwarmHost

log = logging.getLogger(__name__)

DEMO_PLAN_PERIOD_S = 0.1
"""The demo station's planning period (wall seconds): about a simulated second at the swarm's pace."""


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Run the whole two-phase loop at small scale: a ground station and a swarm of virtual "
        "drones over Zenoh on 127.0.0.1. Writes OUT/summary.json, OUT/report.html (charts over time against the "
        "same fire without drones, and the fire map), OUT/fire_final.png, the policy bank OUT/bank and the recording "
        "OUT/run.mcap; a later run with the same OUT continues learning from that bank."))
    add_scenario_args(p)
    add_pacing_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory (default runs/demo)")
    p.add_argument("--merge", default="weighted", choices=["best", "hybrid", "weighted"], help="trajectory merge strategy (default weighted)")
    p.add_argument("--record", type=Path, default=None, metavar="FILE",
                   help="MCAP recording of the run for Foxglove and `firefleet replay` (default OUT/run.mcap; "
                        "docs/recordings.md)")
    p.add_argument("--no-record", action="store_true", help="do not record the run")
    add_live_args(p)
    p.add_argument("--no-progress", action="store_true", help="do not draw a progress bar")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="logging level (default WARNING)")
    return p


class _Progress:
    def __init__(self, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=1000, unit="‰", file=sys.stderr, bar_format="{desc} |{bar}| {percentage:3.0f}% [{elapsed}<{remaining}]")

    def __call__(self, label: str, frac: float) -> None:
        if self.bar is not None:
            self.bar.set_description_str(label)
            self.bar.n = int(1000 * frac)
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_demo(args: argparse.Namespace, argv: list[str] | None = None) -> dict:
    """Run the demo of `args`; `argv` (the command line, if any) goes into the report's header."""
    started = time.time()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    scenario = scenario_from_args(args)
    station_cfg, swarm_cfg = loopback_pair_configs()
    # The demo records by default (each run replaces the last one's file); the scenario has no
    # real place, so the recording is drawn about the default origin (shared.geo.SITL_HOME).
    record = None if getattr(args, "no_record", False) else (getattr(args, "record", None) or out / "run.mcap")
    recording = RecordingConfig(path=str(record) if record else "", overwrite=True, origin_lat_deg=SITL_HOME.lat_deg,
                                origin_lon_deg=SITL_HOME.lon_deg, origin_amsl_m=SITL_HOME.amsl_m)
    live = _live_config(args)
    # The swarm runs faster than real time and waits for each round's plan: a short planning
    # period (wall clock) keeps that wait short; its rounds are planned whole, once each.
    scfg = StationConfig(bank_dir=str(out / "bank"), map_size_m=scenario.extent_m, map_cell_m=scenario.config.cell_m,
                         merge=args.merge, seed=args.seed, recording=recording, live=live, plan_period_s=DEMO_PLAN_PERIOD_S)
    initial_area = scenario.fire.burning_area_m2() / 1e6
    stop = threading.Event()
    progress = _Progress(not args.no_progress)
    # An ephemeral signing key: the demo's station signs, its swarm trusts only that key.
    signer = StationSigner.generate()
    sw_cfg = swarm_config_from_args(args)
    sw_cfg.station_public_key = signer.public_hex
    with ZenohTransport(station_cfg) as st_transport, ZenohTransport(swarm_cfg) as sw_transport:
        station = Station(scfg, st_transport, WallClock(), signer=signer)
        if station.recorder is not None and station.recorder.live is not None:
            print(f"live view: {station.recorder.live.url} (Foxglove: Open connection -> Foxglove WebSocket)",
                  file=sys.stderr, flush=True)
        thread = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
        thread.start()
        try:
            host = SwarmHost(scenario, sw_cfg, sw_transport, progress=progress)
            res = host.run()
            swarm_positions = host.vehicles.pos_en.copy()
            # the station's view, asked over Zenoh like any client would
            final_round_s = res.sim_seconds if res.agents else None
            status = _query_status(sw_transport, scfg.station_id, final_round_s, timeout_s=20.0)
        finally:
            progress.close()
            stop.set()
            thread.join(timeout=30)
    summary = {
        "agents": res.agents,
        "iterations": res.iterations,
        "seed": args.seed,
        "fire_area_initial": initial_area,
        "fire_area": res.fire_area,
        "fire_intensity": res.fire_intensity,
        "water_used_l": res.water_used_l,
        "policy_versions": status.policy_versions,
        "agents_on_latest_policy": status.agents_on_latest_policy,
        "assignments": status.assignments_sent,
        "assignment_violations": status.assignment_violations,
        "violations_by_kind": dict(station.stats.violations_by_kind),
        "messages_dropped": res.messages_dropped + sum(status.drops.values()),
        "drops": status.drops,
        "late_rounds": res.late_rounds,
        "late_trainings": res.late_trainings,
        "transitions": res.transitions,
        "updates": station.stats.updates,
        "sim_seconds": res.sim_seconds,
        "wall_seconds": res.wall_seconds,
        "recording": station.recorder.stats.as_dict() if station.recorder is not None else None,
        "timeline": res.timeline.as_dict(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _write_report(out, args, argv, started, summary, res, scenario, swarm_positions)
    return summary


def _live_config(args: argparse.Namespace) -> LiveConfig:
    """`--live`, `--live-host`, `--live-port` as the station's `[live]` (ConfigError if out of range)."""
    default = LiveConfig()
    live = LiveConfig(enabled=bool(getattr(args, "live", None)),
                      host=getattr(args, "live_host", None) or default.host,
                      port=default.port if getattr(args, "live_port", None) is None else args.live_port)
    check_live(live, "--live")
    return live


def _write_report(out: Path, args: argparse.Namespace, argv: list[str] | None, started: float, summary: dict,
                  res, scenario, drones_en_m) -> None:
    """OUT/report.html and OUT/fire_final.png (the report's fire map, legend, scale bar and time included).

    The no-drone baseline is the same scenario rebuilt from its config and stepped alone at the
    run's own sample times (sim.timeline.no_drone_timeline): the fire `--agents 0` would give,
    for about a millisecond per simulated second, so no second demo is needed."""
    from firefleet.report.firemap import fire_map
    from firefleet.report.html import RunInfo, figure_png
    from firefleet.report.runs import demo_report
    from sim.timeline import FireSnapshot, no_drone_timeline

    tl = res.timeline
    baseline = no_drone_timeline(scenario.config, tl.t_s) if res.agents > 0 else None
    snap = FireSnapshot.of(scenario.fire, res.sim_seconds, drones_en_m)
    (out / "fire_final.png").write_bytes(figure_png(fire_map(snap, title="fire at the end of the run")))
    config = {k: v for k, v in vars(args).items() if k not in ("no_progress", "log_level")}
    info = RunInfo.collect("demo", argv, config, args.seed, started, time.time() - started)
    demo_report(out / "report.html", info, summary, tl, baseline, snap)


def _query_status(t: ZenohTransport, station_id: str, final_round_s: float | None, timeout_s: float) -> StationStatus:
    """The station's status once it has planned the swarm's final report round."""
    deadline = time.monotonic() + timeout_s
    last: StationStatus | None = None
    while time.monotonic() < deadline:
        for _, payload in t.get(keys.station_status(station_id), timeout_s=2.0):
            last = codec.decode_ingress(payload, StationStatus)
        if last is not None and (final_round_s is None or last.round_s >= final_round_s - 1e-6):
            return last
        time.sleep(0.1)
    if last is None:
        raise TimeoutError("the station did not answer its status query")
    return last


def main(argv: list[str] | None = None, prog: str = "firefleet demo") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        if not os.access(args.out, os.W_OK):
            raise PermissionError(13, "not writable")
    except OSError as e:
        return fail(prog, f"--out {args.out}: {e.strerror or e}")
    try:
        summary = run_demo(args, argv=sys.argv[1:] if argv is None else argv)
    except (ConfigError, TransportError) as e:
        return fail(prog, e)
    keys_shown = ("agents", "iterations", "fire_area", "water_used_l", "policy_versions", "agents_on_latest_policy",
                  "assignments", "assignment_violations", "messages_dropped", "wall_seconds")
    print(json.dumps({k: summary[k] for k in keys_shown}, indent=2))
    print(f"summary written to {args.out / 'summary.json'}, report to {args.out / 'report.html'}", file=sys.stderr)
    return 0
